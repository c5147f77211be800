"""A training run folder: RUN/config.json, RUN/metrics.jsonl, RUN/last.ckpt, RUN/.lock.

  - one run at a time: RUN/.lock is held (fcntl, never followed through a symlink) by the run
    writing there; a second run into the same folder is one line naming the holder;
  - a run folder is never a dataset folder, nor inside one (and `dcorr build` refuses an --out
    inside a run folder): `pretrain --out ds/` would mix checkpoints into shards;
  - a resumed run must be the same run: every recorded option except how it runs (device, loader
    workers, logging and saving cadence, the stop point) must match, or one line lists what differs;
  - checkpoints are written beside and renamed (`checkpoint.save_checkpoint`); a full disk is one
    line and leaves the last good checkpoint as it was.
"""
from __future__ import annotations

import json
from pathlib import Path

from dcorr.manifests.errors import DcorrError
from dcorr.manifests.layout import RUN_CONFIG, RUN_METRICS, Layout, is_run
from dcorr.manifests.lease import flock_file

CONFIG, METRICS, LAST, LOCK = RUN_CONFIG, RUN_METRICS, "last.ckpt", ".lock"
# recorded, not compared on --resume: how a run executes, not what it computes
EXECUTION = {"resume", "device", "max_steps_this_run", "log_every", "save_every", "deterministic", "preset",
             "loader.workers", "eval_every", "eval_shards"}


class RunError(DcorrError):
    """A run folder that cannot be used as asked (locked, a dataset, another run's config)."""


def check_out(out: Path, shards) -> None:
    """The run folder is a local path (never a URL, nor a path like `s3:/b/x`), not a dataset (nor
    inside one)."""
    from dcorr.manifests.output import check_output, local_out
    from dcorr.manifests.store import is_url

    here = local_out(out, "--out", "dcorr build, select --out, stats --plot and show --out").resolve()
    for p in (here, *here.parents):
        if p.is_dir() and Layout(p).is_dataset():
            raise RunError(f"--out {out} is {'inside ' if p != here else ''}the dcorr dataset {p}: a run folder "
                           "stays apart from datasets (use e.g. runs/NAME)")
    if is_run(here):  # the run's own folder (a resume, or a finished run's evaluation): its nesting was checked
        return
    check_output(out, "--out", [s for s in shards if not is_url(str(s)) and Path(s).exists()], folder=True)


def _flat(d: dict, prefix: str = "") -> dict:
    out = {}
    for k, v in d.items():
        if isinstance(v, dict):
            out.update(_flat(v, f"{prefix}{k}."))
        else:
            out[f"{prefix}{k}"] = v
    return out


def differences(old: dict, new: dict) -> list[str]:
    """'key: old → new' for every compared option that differs."""
    a, b = _flat(old), _flat(new)
    keys = sorted((set(a) | set(b)) - EXECUTION)
    return [f"{k}: {a.get(k)!r} → {b.get(k)!r}" for k in keys if a.get(k) != b.get(k)]


def check_resume(out: Path, new: dict) -> None:
    """--resume with another config is refused, listing what differs."""
    cfg = out / CONFIG
    if not cfg.is_file():
        return
    try:
        old = json.loads(cfg.read_text()).get("train") or {}
    except (ValueError, OSError) as e:
        raise RunError(f"{cfg}: not readable ({e}); use a new --out") from None
    diff = differences(old, new)
    if diff:
        more = f" (+{len(diff) - 4} more)" if len(diff) > 4 else ""
        raise RunError(f"--resume {out}: the run was started with other options ({'; '.join(diff[:4])}{more}); "
                       "resume with the same ones, or use a new --out")


def hold(out: Path):
    """The run lock (fcntl; released by the kernel when the holder dies)."""
    return flock_file(out / LOCK, RunError, "the run lock",
                      f"{out} is in use by a running training ({{holder}}); wait for it or use another --out")
