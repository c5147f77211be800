"""`dcorr eval`: a pruner checkpoint on GT shards → AUC@5/10/20 (DLT and RANSAC), OANet mAP
(labelled), precision / recall / F1, per source and overall, plus per-pair errors (for paired
bootstrap intervals).

Evaluation data must be disjoint from the checkpoint's training data (its fine-tuning shards and,
through --init, its pre-training shards, as recorded in the checkpoints): shared frames are refused
(unless allow_overlap), shared scenes are reported as a warning in the report.
"""
from __future__ import annotations

from collections import defaultdict
from dataclasses import fields, replace
from pathlib import Path

import numpy as np
import torch

from dcorr.manifests.disjoint import Overlap, check

from .checkpoint import load_checkpoint, load_pruner
from .data import LoaderConf, make_pipeline
from .metrics import pose_error, pose_from_essential, pose_ransac, precision_recall_f1, summarise
from .pruner import Pruner
from .runtime import pick_device


def training_roots(checkpoint: str, depth: int = 3) -> list[str]:
    """Dataset folders a checkpoint was trained on, following --init back `depth` steps."""
    roots: list[str] = []
    path = checkpoint
    for _ in range(depth):
        if not path or not Path(path).is_file():
            break
        cfg = load_checkpoint(path).get("config") or {}
        loader = cfg.get("loader") or {}
        roots += [s for s in loader.get(fields(LoaderConf)[0].name) or [] if Path(s).is_dir()]  # LoaderConf.shards
        path = cfg.get("init")
    return roots


def _pair_errors(model: Pruner, batch: dict, device) -> dict:
    x = batch["corr"].to(device)
    out = model(x)
    E = out["e_hat"][0].double().cpu().numpy()
    pred = out["inlier"][0].cpu().numpy()
    xn = batch["corr"][0].numpy().astype(np.float64)
    label = batch["gt_err"][0].numpy() < model.conf.verify_th
    R, t = batch["R"][0].double().numpy(), batch["t"][0].double().numpy()
    p, r, f = precision_recall_f1(pred, label)
    return {"key": batch["key"][0], "source": batch["source"][0],
            "err_dlt": pose_error(R, t, *pose_from_essential(E, xn[pred, :2], xn[pred, 2:])),
            "err_ransac": pose_error(R, t, *pose_ransac(xn[pred, :2], xn[pred, 2:])), "p": p, "r": r, "f": f}


@torch.no_grad()
def evaluate_model(model: Pruner, loader_conf: LoaderConf, device: torch.device) -> dict:
    conf = replace(loader_conf, mode="eval", resampled=False, shuffle=0, batch=1, num_corr=0, workers=0)
    pipe = make_pipeline(conf)
    pairs = [_pair_errors(model, batch, device) for batch in pipe]
    by_source = defaultdict(list)
    for p in pairs:
        by_source[p["source"]].append(p)

    def summary(ps):
        return summarise([p["err_dlt"] for p in ps], [p["err_ransac"] for p in ps], [(p["p"], p["r"],
                                                                                      p["f"]) for p in ps])

    return {"per_source": {s: summary(ps) for s, ps in sorted(by_source.items())}, "overall": summary(pairs),
            "pairs": sorted(pairs, key=lambda p: p["key"]), "skipped": dict(pipe.dcorr_transform.skips),
            "unreadable": len(pipe.dcorr_handler.skipped)}


def evaluate(checkpoint: str, shards: tuple[str, ...], device: str = "auto", strict: bool = False,
             subset: str | None = None, allow_overlap: bool = False) -> dict:
    ov = check(training_roots(checkpoint), shards)
    if ov.shared_frames and not allow_overlap:
        raise ValueError(f"refusing to evaluate: {ov.problem()}; use held-out data (or --allow-overlap)")
    dev = pick_device(device)
    model = load_pruner(checkpoint, dev)
    rep = evaluate_model(model, LoaderConf(shards=shards, strict=strict, subset=subset), dev)
    rep["overlap"] = _overlap_note(ov)
    return rep


def _overlap_note(ov: Overlap) -> str | None:
    if not ov.checked:
        return "not checked (training or evaluation shards are not dcorr dataset folders)"
    return ov.problem()


COLUMNS = ["n_pairs", "auc5", "auc10", "auc20", "auc5_ransac", "auc10_ransac", "auc20_ransac", "precision", "recall",
           "f1"]


def render(rep: dict, checkpoint) -> None:
    """The eval table on the terminal (rich)."""
    from rich.console import Console
    from rich.table import Table

    tab = Table(title=f"eval {checkpoint}", caption=f"overlap with training data: {rep.get('overlap') or 'none'}")
    tab.add_column("source")
    for c in COLUMNS:
        tab.add_column(c, justify="right")
    for src, r in [*rep["per_source"].items(), ("overall", rep["overall"])]:
        tab.add_row(src, *[f"{r[c]:.3f}" if isinstance(r[c], float) else str(r[c]) for c in COLUMNS])
    Console().print(tab)
