"""Checkpoints: atomic saves, `weights_only` loads with a one-line refusal, and the pruner a
fine-tuned checkpoint describes (its architecture is read from the recorded config)."""
from __future__ import annotations

import os
import pickle
import shutil
import warnings
from pathlib import Path

import torch

from dcorr.manifests.errors import DcorrError

from .conf import ARCH, PrunerConf
from .pruner import Pruner


class CheckpointError(DcorrError):
    """A file that is not a dcorr checkpoint, or one that does not fit the model asked for."""


def save_checkpoint(path: Path, **payload) -> None:
    """Atomic: write beside, fsync, rename. A full disk is one line; the file it would replace is
    untouched and no temp file stays behind."""
    path = Path(path)
    tmp = path.with_suffix(path.suffix + ".tmp")
    try:
        with open(tmp, "wb") as f:
            torch.save(payload, f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except (OSError, RuntimeError) as e:  # torch's zip writer reports a full disk as a RuntimeError
        tmp.unlink(missing_ok=True)
        why = e.strerror if isinstance(e, OSError) and e.strerror else str(e).strip().splitlines()[0][:120]
        if isinstance(e, RuntimeError) and shutil.disk_usage(path.parent).free < (16 << 20):
            why = "No space left on device"
        raise CheckpointError(f"{path}: cannot write the checkpoint ({why}); the previous one is kept") from None


def load_checkpoint(path: str | Path) -> dict:
    """torch.load(weights_only=True): tensors and plain containers only, nothing executes."""
    p = Path(path)
    if p.is_dir():
        raise CheckpointError(f"{path} is a folder, not a checkpoint (e.g. {p / 'last.ckpt'})")
    if not p.is_file():
        raise CheckpointError(f"{path}: no such checkpoint" if not p.exists() else
                              f"{path}: not a regular file")
    try:
        with warnings.catch_warnings():  # torch warns about weights_only before refusing a pickle
            warnings.simplefilter("ignore")
            ck = torch.load(p, map_location="cpu", weights_only=True)
    except (pickle.UnpicklingError, RuntimeError, EOFError, ValueError, AttributeError, TypeError, OSError,
            RecursionError) as e:
        first = str(e).strip().splitlines()[0][:160] if str(e).strip() else type(e).__name__
        raise CheckpointError(f"refusing to load {path}: not a plain tensor checkpoint ({first})") from None
    if not isinstance(ck, dict) or "model" not in ck or not isinstance(ck["model"], dict):
        raise CheckpointError(f"{path}: not a dcorr checkpoint (no 'model' entry)")
    bad = next((k for k, v in ck["model"].items() if not isinstance(v, torch.Tensor)
                or (v.is_floating_point() and not bool(torch.isfinite(v).all()))), None)
    if bad is not None:  # dcorr never saves such a state (saves check first): a foreign or damaged file
        what = "not a tensor" if not isinstance(ck["model"][bad], torch.Tensor) else "non-finite values"
        raise CheckpointError(f"{path}: weight {bad!r} holds {what}: refusing to load it")
    return ck


def pruner_conf(ck: dict) -> PrunerConf:
    raw = (ck.get("config") or {}).get("pruner") or {}
    known = set(PrunerConf.__dataclass_fields__)
    return PrunerConf(**{k: tuple(v) if isinstance(v, list) else v for k, v in raw.items() if k in known})


def load_pruner(path: str | Path, device: torch.device | str | None = None) -> Pruner:
    """A fine-tuned pruner, architecture from its recorded config, in eval mode on `device`; a file
    that does not fit (another architecture, a truncated state) is one line naming it."""
    ck = load_checkpoint(path)
    if ck.get("kind") != "finetune":
        raise CheckpointError(f"{path} is a {ck.get('kind')!r} checkpoint, not a fine-tuned pruner")
    try:
        model = Pruner(pruner_conf(ck))
        model.load_state_dict(ck["model"])
    except (RuntimeError, TypeError, ValueError, DcorrError) as e:
        first = str(e).strip().splitlines()[0][:200]
        raise CheckpointError(f"{path}: the weights do not fit the pruner its config describes ({first})") from None
    return model.to(device or "cpu").eval()




def arch_of(ck: dict) -> dict:
    """The encoder architecture a checkpoint was trained with (from its recorded config)."""
    cfg = ck.get("config") or {}
    part = cfg.get("mae") if ck.get("kind") == "pretrain" else cfg.get("pruner")
    part = part or {}
    return {k: part[k] for k in ARCH if k in part} | ({} if "interaction" in part else {"interaction": "cross"})


def init_pruner(model: Pruner, ck: dict, path: str, partial: bool) -> str:
    """Load a CorrMAE (or pruner) checkpoint into `model`. A CorrMAE encoder must fill every stage-1
    projection + encoder tensor (names and shapes) unless `partial`. Returns the report: per stage,
    what was loaded and what was not (`load_encoder_weights` states the stage mapping)."""
    from .pruner import load_encoder_weights

    if ck.get("kind") == "finetune":
        try:
            model.load_state_dict(ck["model"])
        except (RuntimeError, KeyError) as e:
            first = str(e).strip().splitlines()[0][:200]
            raise CheckpointError(f"--init {path}: the weights do not fit this pruner ({first})") from None
        return f"--init {path}: all {len(ck['model'])} pruner tensors loaded"
    report = load_encoder_weights(model, ck["model"])
    lines = []
    for s, r in enumerate(report, start=1):
        n = len(r["loaded"]) + len(r["partial"]) + len(r["missing"])
        line = f"stage {s}: {len(r['loaded'])}/{n} projection + encoder tensors loaded"
        if r["partial"]:
            line += f"; in part: {', '.join(k.split('.', 2)[2] for k in r['partial'])} (the coordinate channels; " \
                    "the previous stage's weight channels keep their initialisation)"
        if r["missing"]:
            line += f"; not loaded: {', '.join(k.split('.', 2)[2] for k in r['missing'][:4])}" + \
                    (" …" if len(r["missing"]) > 4 else "")
        lines.append(line)
    text = f"--init {path}: " + " | ".join(lines)
    if report[0]["missing"] and not partial:
        raise CheckpointError(f"{text}: the checkpoint does not fit the pruner (another encoder, channels or "
                              "interaction?); pass --partial-init to accept a partial load")
    return text
