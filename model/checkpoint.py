"""Checkpoints: atomic saves, `weights_only` loads with a one-line refusal, and the pruner a
fine-tuned checkpoint describes (its architecture is read from the recorded config)."""
from __future__ import annotations

import os
import pickle
from pathlib import Path

import torch

from .pruner import Pruner, PrunerConf


class CheckpointError(ValueError):
    """A file that is not a dcorr checkpoint, or one that does not fit the model asked for."""


def save_checkpoint(path: Path, **payload) -> None:
    """Atomic: write beside, fsync, rename."""
    path = Path(path)
    tmp = path.with_suffix(path.suffix + ".tmp")
    with open(tmp, "wb") as f:
        torch.save(payload, f)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


def load_checkpoint(path: str | Path) -> dict:
    """torch.load(weights_only=True): tensors and plain containers only, nothing executes."""
    try:
        ck = torch.load(path, map_location="cpu", weights_only=True)
    except FileNotFoundError:
        raise CheckpointError(f"{path}: no such checkpoint") from None
    except (pickle.UnpicklingError, RuntimeError, EOFError, ValueError, AttributeError, TypeError) as e:
        first = str(e).strip().splitlines()[0][:160] if str(e).strip() else type(e).__name__
        raise CheckpointError(f"refusing to load {path}: not a plain tensor checkpoint ({first})") from None
    if not isinstance(ck, dict) or "model" not in ck:
        raise CheckpointError(f"{path}: not a dcorr checkpoint (no 'model' entry)")
    return ck


def pruner_conf(ck: dict) -> PrunerConf:
    raw = (ck.get("config") or {}).get("pruner") or {}
    known = set(PrunerConf.__dataclass_fields__)
    return PrunerConf(**{k: tuple(v) if isinstance(v, list) else v for k, v in raw.items() if k in known})


def load_pruner(path: str | Path, device: torch.device | str | None = None) -> Pruner:
    """A fine-tuned pruner, architecture from its recorded config, in eval mode on `device`."""
    ck = load_checkpoint(path)
    if ck.get("kind") != "finetune":
        raise CheckpointError(f"{path} is a {ck.get('kind')!r} checkpoint, not a fine-tuned pruner")
    model = Pruner(pruner_conf(ck))
    model.load_state_dict(ck["model"])
    return model.to(device or "cpu").eval()


ARCH = ("encoder", "channels", "interaction")  # what a pre-trained encoder fixes for the pruner built on it


def arch_of(ck: dict) -> dict:
    """The encoder architecture a checkpoint was trained with (from its recorded config)."""
    cfg = ck.get("config") or {}
    part = cfg.get("mae") if ck.get("kind") == "pretrain" else cfg.get("pruner")
    part = part or {}
    return {k: part[k] for k in ARCH if k in part} | ({} if "interaction" in part else {"interaction": "cross"})


def init_pruner(model: Pruner, ck: dict, path: str, partial: bool) -> str:
    """Load a CorrMAE (or pruner) checkpoint into `model`. A CorrMAE encoder must fill every stage-1
    projection + encoder tensor (names and shapes); stage 2 (other k, more inputs) takes what fits.
    Returns the report line; CheckpointError below 100 % unless `partial`."""
    from .pruner import load_encoder_weights

    if ck.get("kind") == "finetune":
        model.load_state_dict(ck["model"])
        return f"--init {path}: all {len(ck['model'])} pruner tensors loaded"
    loaded, _ = load_encoder_weights(model, ck["model"])
    want = [k for k in model.state_dict() if k.startswith(("stages.0.proj.", "stages.0.encoder."))]
    got = [k for k in loaded if k.startswith("stages.0.")]
    line = (f"--init {path}: loaded {len(got)}/{len(want)} encoder tensors "
            f"(+ {len(loaded) - len(got)} that fit stage 2)")
    if len(got) < len(want) and not partial:
        raise CheckpointError(f"{line}: the checkpoint does not fit the pruner (another encoder, channels or "
                              "interaction?); pass --partial-init to accept a partial load")
    return line
