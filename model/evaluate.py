"""`dcorr eval`: a pruner checkpoint on GT shards → AUC@5/10/20 (DLT and RANSAC), OANet mAP
(labelled), precision / recall / F1, per source and overall."""
from __future__ import annotations

from collections import defaultdict
from dataclasses import replace

import numpy as np
import torch

from .data import LoaderConf, make_pipeline
from .metrics import pose_error, pose_from_essential, pose_ransac, precision_recall_f1, summarise
from .pruner import Pruner, PrunerConf
from .train import load_checkpoint, pick_device


def load_pruner(path: str, device: torch.device | None = None) -> Pruner:
    ck = load_checkpoint(path)
    if ck.get("kind") != "finetune":
        raise ValueError(f"{path} is a {ck.get('kind')!r} checkpoint, not a fine-tuned pruner")
    pconf = PrunerConf(**{k: tuple(v) if isinstance(v, list) else v for k, v in ck["config"]["pruner"].items()})
    model = Pruner(pconf)
    model.load_state_dict(ck["model"])
    return model.to(device or "cpu").eval()


@torch.no_grad()
def evaluate_model(model: Pruner, loader_conf: LoaderConf, device: torch.device) -> dict:
    conf = replace(loader_conf, mode="eval", resampled=False, shuffle=0, batch=1, n=0, workers=0)
    pipe = make_pipeline(conf)
    per_source = defaultdict(lambda: ([], [], []))
    for batch in pipe:
        x = batch["corr"].to(device)
        out = model(x)
        E = out["e_hat"][0].double().cpu().numpy()
        pred = out["inlier"][0].cpu().numpy()
        xn = batch["corr"][0].numpy().astype(np.float64)
        label = batch["gt_err"][0].numpy() < model.conf.verify_th
        R, t = batch["R"][0].double().numpy(), batch["t"][0].double().numpy()
        e_dlt = pose_error(R, t, *pose_from_essential(E, xn[pred, :2], xn[pred, 2:]))
        e_rsc = pose_error(R, t, *pose_ransac(xn[pred, :2], xn[pred, 2:]))
        d, r, f = per_source[batch["source"][0]]
        d.append(e_dlt)
        r.append(e_rsc)
        f.append(precision_recall_f1(pred, label))
    if not per_source:
        raise RuntimeError(f"no samples with ground truth in {list(loader_conf.shards)} "
                           f"(skips: {pipe.dcorr_transform.skips}, unreadable: {len(pipe.dcorr_handler.skipped)})")
    alld, allr, allf = [], [], []
    report = {"per_source": {}}
    for src, (d, r, f) in sorted(per_source.items()):
        report["per_source"][src] = summarise(d, r, f)
        alld += d
        allr += r
        allf += f
    report["overall"] = summarise(alld, allr, allf)
    report["skipped"] = dict(pipe.dcorr_transform.skips)
    report["unreadable"] = len(pipe.dcorr_handler.skipped)
    return report


def evaluate(checkpoint: str, shards: tuple[str, ...], device: str = "auto", strict: bool = False,
             subset: str | None = None) -> dict:
    dev = pick_device(device)
    model = load_pruner(checkpoint, dev)
    return evaluate_model(model, LoaderConf(shards=shards, strict=strict, subset=subset), dev)
