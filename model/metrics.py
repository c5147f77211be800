"""The field's evaluation: relative-pose error, AUC@5/10/20 (trapezoid), OANet's histogram "mAP"
(labelled as such), precision / recall / F1 of a kept set against GT labels, and the per-pair
average precision of a ranking of the putatives (the ablation's default endpoint: a continuous,
per-pair score with far less variance than pose AUC at a few hundred pairs)."""
from __future__ import annotations

import numpy as np

from . import pose

THRESHOLDS = (5.0, 10.0, 20.0)


def pose_error(R_gt: np.ndarray, t_gt: np.ndarray, est) -> float:
    """max(rotation error, translation-direction error) in degrees of a `pose.PoseEstimate`; a
    failure → inf (and its reason is counted by `summarise`)."""
    return max(pose.errors(R_gt, t_gt, est))


def pose_auc(errors, thresholds=THRESHOLDS) -> list[float]:
    """Area under the recall-vs-error curve up to each threshold, divided by it (trapezoid rule,
    the CLNet / SuperGlue definition). Infinite errors count as misses."""
    errors = np.sort(np.asarray(errors, dtype=np.float64))
    n = len(errors)
    if n == 0:
        return [0.0 for _ in thresholds]
    recall = np.arange(1, n + 1) / n
    errors = np.r_[0.0, errors]
    recall = np.r_[0.0, recall]
    out = []
    for t in thresholds:
        last = np.searchsorted(errors, t)
        r = np.r_[recall[:last], recall[last - 1]]
        e = np.r_[errors[:last], t]
        out.append(float(np.trapezoid(r, x=e) / t))
    return out


def oanet_map(errs, thresholds=THRESHOLDS) -> list[float]:
    """OANet's "mAP" (core/test.py): accuracy in 5° bins, cumulated, averaged over the bins up to t.
    Always ≥ AUC and *not* the same metric: reported under its own name. The bins are OANet's
    half-open [0, 5), [5, 10), …: an error of exactly t lands in the bin after t and does not
    count at t (numpy closes only the last bin, so the edges run one bin past the largest t)."""
    errs = np.asarray(errs, dtype=np.float64)
    if len(errs) == 0:
        return [0.0 for _ in thresholds]
    edges = 5.0 * np.arange(int(max(thresholds) // 5) + 2)
    hist, _ = np.histogram(errs[np.isfinite(errs)], edges)
    acc = np.cumsum(hist) / len(errs)
    return [float(np.mean(acc[: int(t // 5)])) for t in thresholds]


def precision_recall_f1(pred: np.ndarray, label: np.ndarray) -> tuple[float, float, float]:
    """One pair: precision / recall / F1 of predicted inliers against GT inliers (bool arrays).
    Empty prediction → precision 0; no GT inlier → recall 0."""
    pred, label = np.asarray(pred, bool), np.asarray(label, bool)
    tp = float((pred & label).sum())
    p = tp / pred.sum() if pred.sum() else 0.0
    r = tp / label.sum() if label.sum() else 0.0
    f = 2 * p * r / (p + r) if p + r > 0 else 0.0
    return p, r, f


def average_precision(score: np.ndarray, label: np.ndarray) -> float:
    """Average precision of ranking by `score` (higher = more likely inlier) against bool `label`:
    Σ over thresholds (recall step × precision at it), tied scores forming one threshold (as
    scikit-learn's average_precision_score). NaN when the pair has no positive."""
    score, label = np.asarray(score, np.float64), np.asarray(label, bool)
    n_pos = int(label.sum())
    if n_pos == 0:
        return float("nan")
    order = np.argsort(-score, kind="stable")
    s, y = score[order], label[order]
    last = np.r_[np.flatnonzero(np.diff(s) != 0), len(s) - 1]  # the last index of each tie group
    tp = np.cumsum(y)[last]
    precision = tp / (last + 1)
    recall_step = np.diff(np.r_[0, tp]) / n_pos
    return float(np.sum(recall_step * precision))


def _mean(vals) -> float | None:
    vals = [v for v in vals if v is not None and np.isfinite(v)]
    return float(np.mean(vals)) if vals else None


def summarise(pairs: list[dict]) -> dict:
    """The eval report over per-pair records (err_dlt, err_ransac, fail_dlt, fail_ransac, p, r, f,
    f_logit, ap): AUC (DLT and robust estimator), failures counted with their reasons, OANet mAP
    (labelled), P/R/F1 averaged per pair (`f1`) and F1 of the mean P and R
    (`f1_of_means`, how the paper's tables combine them), F1 at logit > 0, mean per-pair AP (pairs
    without a GT inlier have none; `n_ap` counts those that do)."""
    dlt, ran = [p["err_dlt"] for p in pairs], [p["err_ransac"] for p in pairs]
    fails = {k: _reasons(p.get(f"fail_{k}") for p in pairs) for k in ("dlt", "ransac")}
    auc_d, auc_r, map_d, map_r = pose_auc(dlt), pose_auc(ran), oanet_map(dlt), oanet_map(ran)
    P, R = _mean(p["p"] for p in pairs) or 0.0, _mean(p["r"] for p in pairs) or 0.0
    aps = [p["ap"] for p in pairs if p.get("ap") is not None and np.isfinite(p["ap"])]
    return {
        "n_pairs": len(pairs), "n_ap": len(aps),
        "auc5": auc_d[0], "auc10": auc_d[1], "auc20": auc_d[2],
        "auc5_ransac": auc_r[0], "auc10_ransac": auc_r[1], "auc20_ransac": auc_r[2],
        "map5": map_d[0], "map10": map_d[1], "map20": map_d[2],  # on the DLT pose (Ê of the network)
        "map5_ransac": map_r[0], "map10_ransac": map_r[1], "map20_ransac": map_r[2],  # OANet's test: RANSAC
        "precision": P, "recall": R, "f1": _mean(p["f"] for p in pairs) or 0.0,
        "f1_of_means": 2 * P * R / (P + R) if P + R > 0 else 0.0,
        "f1_logit": _mean(p.get("f_logit") for p in pairs) or 0.0,
        "ap": float(np.mean(aps)) if aps else None,
        "failures_dlt": sum(fails["dlt"].values()), "failures_ransac": sum(fails["ransac"].values()),
        "failure_reasons": fails,
    }


def _reasons(reasons) -> dict[str, int]:
    """Failure reasons → counts (most frequent first)."""
    out: dict[str, int] = {}
    for r in reasons:
        if r:
            out[r] = out.get(r, 0) + 1
    return dict(sorted(out.items(), key=lambda kv: -kv[1]))
