"""`dcorr eval`: a pruner checkpoint on GT shards → per-pair average precision of its ranking, F1
(full-size verification, and at logit > 0), pose AUC@5/10/20 (DLT and RANSAC), OANet mAP, per
source and overall, plus per-pair records (for the ablation's intervals).

Evaluated as trained: at the checkpoint's training N by default (`--num-corr` overrides; 0 = every
stored putative), each pair's N drawn by a generator seeded with (seed, pair key), so every model,
arm and seed sees the same N of each pair. Evaluation data must be disjoint from the checkpoint's
training data (its fine-tuning shards and, through --init, its pre-training shards, as recorded in
the checkpoints): shared frames are refused (unless allow_overlap), shared scenes are reported.
"""
from __future__ import annotations

from collections import defaultdict
from dataclasses import asdict, fields, replace
from pathlib import Path

import numpy as np
import torch

from dcorr.manifests.disjoint import Overlap, check
from dcorr.manifests.errors import DcorrError
from dcorr.manifests.reader import is_dataset

from .checkpoint import load_checkpoint, load_pruner
from .conf import EvalConf, LoaderConf
from .data import make_pipeline
from . import pose
from .conf import PoseConf
from .metrics import average_precision, precision_recall_f1, summarise
from .pruner import Pruner
from .runtime import pick_device

EVAL_BATCH = 16  # pairs per forward at a fixed N (eval-mode BatchNorm: per pair, the batch changes nothing)


def training_roots(checkpoint: str, depth: int = 3) -> list[str]:
    """Dataset folders a checkpoint was trained on, following --init back `depth` steps."""
    roots: list[str] = []
    path = checkpoint
    for _ in range(depth):
        if not path or not Path(path).is_file():
            break
        cfg = load_checkpoint(path).get("config") or {}
        loader = cfg.get("loader") or {}
        roots += [s for s in loader.get(fields(LoaderConf)[0].name) or [] if is_dataset(s)]  # LoaderConf.shards
        path = cfg.get("init")
    return roots


def trained_n(checkpoint: str) -> int:
    """The N a fine-tuned checkpoint was trained at (its recorded loader config)."""
    cfg = load_checkpoint(checkpoint).get("config") or {}
    n = (cfg.get("loader") or {}).get("num_corr")
    if not isinstance(n, int):
        raise DcorrError(f"{checkpoint}: no training N recorded; give --num-corr")
    return n


def pair_record(out: dict, batch: dict, i: int, stages: int, th: float, pconf: PoseConf | None = None) -> dict:
    """The per-pair metrics of pair i of a forward pass: the DLT pose (Ê decomposed on the predicted
    inliers) and the robust estimator's on them (OANet's test protocol), each with its failure."""
    E = out["e_hat"][i].double().cpu().numpy()
    pred = out["inlier"][i].cpu().numpy()
    score = out["score"][i].cpu().numpy()
    xn = batch["corr"][i].numpy().astype(np.float64)
    label = batch["gt_err"][i].numpy() < th
    R, t = batch["gt_R"][i], batch["gt_t"][i]
    p, r, f = precision_recall_f1(pred, label)
    f_logit = precision_recall_f1(score > stages - 0.5, label)[2]
    pconf = pconf or PoseConf()
    dlt = pose.from_essential(E, xn[pred, :2], xn[pred, 2:], pconf.distance)
    rob = pose.estimate_pixels(batch["px"][i][pred], batch["K"][i], pconf, batch["scales"][i], batch["sizes"][i])
    err_R, err_t = pose.errors(R, t, rob, pconf.error_rule)
    dlt_R, dlt_t = pose.errors(R, t, dlt, pconf.error_rule)
    return {"key": batch["key"][i], "source": batch["source"][i], "ap": average_precision(score, label),
            "err_dlt": max(dlt_R, dlt_t), "err_dlt_R": dlt_R, "err_dlt_t": dlt_t, "fail_dlt": dlt.failure,
            "n_putative": len(pred),
            "err_ransac": max(err_R, err_t), "fail_ransac": rob.failure, "err_R": err_R, "err_t": err_t,
            "n_pred": int(pred.sum()), "n_pose_inliers": rob.inliers, "p": p, "r": r, "f": f,
            "f_logit": f_logit, "n_gt_inliers": int(label.sum())}


@torch.no_grad()
def evaluate_model(model: Pruner, lconf: LoaderConf, device: torch.device, pconf: PoseConf | None = None) -> dict:
    """Evaluate `model` on lconf's shards (mode eval, the N and seed lconf gives); poses by pconf."""
    pconf = pconf or PoseConf()
    was_training = model.training
    model.eval()
    pipe = make_pipeline(replace(lconf, mode="eval", resampled=False, shuffle=0, workers=0,
                                 batch=EVAL_BATCH if lconf.num_corr else 1))
    pairs = []
    for batch in pipe:
        out = model(batch["corr"].to(device))
        pairs += [pair_record(out, batch, i, len(model.stages), model.conf.verify_th, pconf)
                  for i in range(len(batch["key"]))]
    model.train(was_training)
    by_source = defaultdict(list)
    for p in pairs:
        by_source[p["source"]].append(p)
    reader = pipe.reader
    return {"per_source": {s: summarise(ps) for s, ps in sorted(by_source.items())}, "overall": summarise(pairs),
            "pairs": sorted(pairs, key=lambda p: p["key"]), "num_corr": lconf.num_corr, "seed": lconf.seed,
            "pose": asdict(pconf),
            "skipped": dict(reader.transform.skips) if reader else {},
            "refused": {r: len(k) for r, k in reader.refused.items()} if reader else {},
            "unreadable": len(pipe.handler.skipped)}


def evaluate(conf: EvalConf) -> dict:
    ov = check(training_roots(conf.checkpoint), conf.shards)
    if ov.shared_frames and not conf.allow_overlap:
        raise DcorrError(f"refusing to evaluate: {ov.problem()}; use held-out data (or --allow-overlap)")
    n = trained_n(conf.checkpoint) if conf.num_corr is None else _capped(conf.num_corr, conf.shards)
    dev = pick_device(conf.device)
    model = load_pruner(conf.checkpoint, dev)
    lconf = LoaderConf(shards=tuple(conf.shards), mode="eval", strict=conf.strict, subset=conf.subset, num_corr=n,
                       seed=conf.seed)
    rep = evaluate_model(model, lconf, dev, conf.pose)
    if not rep["pairs"]:
        raise DcorrError(f"no evaluation pairs in {list(conf.shards)} ({rep['skipped'] or rep['refused']})")
    rep["overlap"] = _overlap_note(ov)
    for r in (rep["overall"], *rep["per_source"].values()):
        r["num_corr"] = n
    return rep


def _capped(n: int, shards) -> int:
    """A --num-corr above every stored putative set would only pad every pair with random points (and
    a huge one never finishes): capped at the largest set the evaluation datasets hold."""
    from dcorr.manifests.reader import Dataset

    if n == 0 or not all(is_dataset(s) for s in shards):
        return n
    most = max((v or 0 for s in shards for v in Dataset(s).manifests(["n_putative"])["n_putative"].to_pylist()),
               default=0)
    if most and n > most:
        import sys

        print(f"note: --num-corr {n} is more than the {most} putatives of the largest pair: using {most}",
              file=sys.stderr)
        return most
    return n


def _overlap_note(ov: Overlap) -> str | None:
    if not ov.checked:
        return "not checked (training or evaluation shards are not dcorr dataset folders)"
    return ov.problem()
