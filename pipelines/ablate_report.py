"""The ablation's numbers: input outlier levels, tail losses, seed means, paired bootstrap intervals,
and the outputs (ablation.md / .json / .parquet, ablation_auc5.png).

Interval: for a row A against a reference row B (no pre-training; the GT-inlier row), the 95 %
percentile interval of AUC@5(A) − AUC@5(B) over B_BOOT paired resamples; each resample draws
evaluation pairs and seeds with replacement and evaluates both rows on the same draw (same pairs,
same seeds), so the interval reflects the evaluation set's and the seeds' variability, not the rows'
shared difficulty. An interval that excludes 0 is a difference the data resolves.
"""
from __future__ import annotations

import json
from collections import defaultdict
from pathlib import Path

import numpy as np

from dcorr.model.metrics import pose_auc

from .ablate import BASELINE, GT_REFERENCE

B_BOOT = 2000


def _mean(vals):
    vals = [v for v in vals if v is not None]
    return float(np.mean(vals)) if vals else None


def _gt_inlier_epi(root: Path) -> float | None:
    """Outlier share of the GT-true putatives under the paper's epipolar label (read from the shards)."""
    from dcorr.manifests.geometry import EPI_TH, primary_inliers
    from dcorr.manifests.reader import Dataset, read_tar
    from dcorr.manifests.codec import decode_sample

    vals = []
    for shard in Dataset(root).shards():
        for raw in read_tar(shard):
            s = decode_sample(raw)
            sel = primary_inliers(s)
            if sel is not None and sel.any() and "gt_err" in s:
                vals.append(float(np.mean(s["gt_err"][sel] >= EPI_TH)))
    return _mean(vals)


def data_outliers(root: Path, filt: str) -> dict:
    """The pre-training input's outlier level, over the set CorrMAE reads: all putatives (filter
    none), the kept set (ransac), the GT-true putatives (gt); primary label and epipolar label."""
    import pyarrow.dataset as pads

    from dcorr.manifests.reader import Dataset

    t = Dataset(root).manifests(filter=pads.field("status") == "ok").to_pylist()
    if not t:
        raise RuntimeError(f"{root}: no ok pairs to pre-train on")
    put, put_epi = _mean(r["outlier_ratio_gt"] for r in t), _mean(r["outlier_ratio_epi"] for r in t)
    if filt == "ransac":
        inp = _mean(None if r["kept_precision_gt"] is None else 1 - r["kept_precision_gt"] for r in t)
        inp_epi = _mean(None if r["kept_precision_epi"] is None else 1 - r["kept_precision_epi"] for r in t)
        n = _mean(r["n_kept"] for r in t)
    elif filt == "gt":
        inp, inp_epi, n = (0.0 if put is not None else None), _gt_inlier_epi(root), _mean(r["n_gt_inliers"] for r in t)
    else:
        inp, inp_epi, n = put, put_epi, _mean(r["n_putative"] for r in t)
    return {"pairs": len(t), "putative_outlier_gt": put, "putative_outlier_epi": put_epi, "input_outlier_gt": inp,
            "input_outlier_epi": inp_epi, "putative_outlier_est": _mean(r["outlier_ratio_est"] for r in t),
            "mean_input_matches": n}


def tail_loss(run: Path, frac: float = 0.1) -> dict:
    rows = [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]
    tail = rows[-max(1, int(len(rows) * frac)):]
    rec = [r["rec_a"] + r["rec_b"] for r in tail if "rec_a" in r]
    return {"pretrain_loss": float(np.mean([r["loss"] for r in tail])),
            "pretrain_rec": float(np.mean(rec)) if rec else None}


def _errors(cells: list[dict], key: str = "err_dlt") -> tuple[list[str], np.ndarray]:
    """(pair keys, errors (seeds, pairs)) of one setting's cells, seeds in order."""
    cells = sorted(cells, key=lambda c: c["seed"])
    keys = [p["key"] for p in cells[0]["pairs"]]
    return keys, np.array([[p[key] for p in c["pairs"]] for c in cells], np.float64)


def paired_interval(a: np.ndarray, b: np.ndarray, seed: int = 0, n_boot: int = B_BOOT) -> tuple[float, float, float]:
    """AUC@5(a) − AUC@5(b) and its 95 % paired bootstrap interval; a, b: errors (seeds, pairs) on the
    same pairs and seeds."""
    rng = np.random.default_rng(seed)
    S, N = a.shape
    diff = pose_auc(a.ravel(), (5.0,))[0] - pose_auc(b.ravel(), (5.0,))[0]
    boot = np.empty(n_boot)
    for k in range(n_boot):
        s, i = rng.integers(0, S, S), rng.integers(0, N, N)
        boot[k] = pose_auc(a[s][:, i].ravel(), (5.0,))[0] - pose_auc(b[s][:, i].ravel(), (5.0,))[0]
    lo, hi = np.percentile(boot, [2.5, 97.5])
    return float(diff), float(lo), float(hi)


def summarise_rows(cells: list[dict], seed: int = 0) -> list[dict]:
    """One row per setting: means over seeds (AUC pooled over seeds × pairs) and intervals."""
    by = defaultdict(list)
    for c in cells:
        by[c["setting"]].append(c)
    errs = {s: _errors(cs) for s, cs in by.items()}
    rows = []
    for setting, cs in by.items():
        keys, e = errs[setting]
        row = {k: v for k, v in cs[0].items() if k not in ("pairs", "seed", "auc5", "auc10", "auc20", "auc5_ransac",
                                                          "auc10_ransac", "auc20_ransac", "precision", "recall", "f1",
                                                          "pretrain_loss", "pretrain_rec")}
        row["seeds"] = len(cs)
        for k in ("auc5", "auc10", "auc20", "auc5_ransac", "auc10_ransac", "auc20_ransac", "precision", "recall", "f1",
                  "pretrain_loss", "pretrain_rec"):
            row[k] = _mean(c.get(k) for c in cs)
        row["auc5_pooled"] = pose_auc(e.ravel(), (5.0,))[0]
        for ref, name in ((BASELINE, "vs_none"), (GT_REFERENCE, "vs_gt")):
            if ref in errs and ref != setting and errs[ref][0] == keys and errs[ref][1].shape == e.shape:
                d, lo, hi = paired_interval(e, errs[ref][1], seed)
                row[f"{name}_auc5"], row[f"{name}_lo"], row[f"{name}_hi"] = d, lo, hi
        rows.append(row)
    return rows


def _pct(v) -> str:
    return "–" if v is None else f"{100 * v:.2f}"


def _interval(r: dict, name: str) -> str:
    if r.get(f"{name}_auc5") is None:
        return "–"
    return f"{100 * r[f'{name}_auc5']:+.2f} [{100 * r[f'{name}_lo']:+.2f}, {100 * r[f'{name}_hi']:+.2f}]"


def markdown(rows: list[dict]) -> str:
    head = ("| pre-training input | input outlier % (GT / epipolar) | putative outlier % (GT / epipolar) | seeds "
            "| AUC@5° | AUC@10° | AUC@20° | AUC@5° (RANSAC) | F1 | Δ AUC@5° vs none [95 %] "
            "| Δ AUC@5° vs GT inliers [95 %] |")
    lines = [head, "|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|"]
    for r in rows:
        name = {BASELINE: "no pre-training", GT_REFERENCE: "GT inliers (sift-nn putatives)"}.get(r["setting"],
                                                                                                 r["setting"])
        lines.append(f"| {name} | {_pct(r.get('input_outlier_gt'))} / {_pct(r.get('input_outlier_epi'))} "
                     f"| {_pct(r.get('putative_outlier_gt'))} / {_pct(r.get('putative_outlier_epi'))} | {r['seeds']} "
                     f"| {_pct(r['auc5'])} | {_pct(r['auc10'])} | {_pct(r['auc20'])} | {_pct(r['auc5_ransac'])} "
                     f"| {r['f1']:.3f} | {_interval(r, 'vs_none')} | {_interval(r, 'vs_gt')} |")
    if all((r["auc5"] or 0) == 0 and (r["auc5_ransac"] or 0) == 0 for r in rows):
        lines.append("\nEvery AUC@5° is 0: the run was too short to separate the settings (a tiny preset only checks "
                     "that the path works).")
    return "\n".join(lines) + "\n"


def write_outputs(out: Path, cells: list[dict], seed: int = 0) -> Path:
    import pyarrow as pa
    import pyarrow.parquet as pq

    rows = summarise_rows(cells, seed)
    flat = [{k: v for k, v in r.items()} for r in rows]
    pq.write_table(pa.Table.from_pylist(flat), out / "ablation.parquet")
    (out / "ablation.json").write_text(json.dumps(rows, indent=2))
    md = out / "ablation.md"
    md.write_text(markdown(rows))
    plot(out / "ablation_auc5.png", rows)
    return md


def plot(path: Path, rows: list[dict]) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7.5, 4.8), dpi=100)
    pts = sorted((r for r in rows if r.get("input_outlier_gt") is not None), key=lambda r: r["input_outlier_gt"])
    xs = np.array([100 * r["input_outlier_gt"] for r in pts])
    base = next((r for r in rows if r["setting"] == BASELINE), None)
    for key, style, label in (("auc5", "o-", "weighted 8-point"), ("auc5_ransac", "s--", "RANSAC on kept")):
        ys = np.array([100 * r[key] for r in pts])
        line, = ax.plot(xs, ys, style, label=label)
        if key == "auc5" and base is not None:  # paired intervals of Δ vs no pre-training, drawn around the row
            lo = [100 * (base[key] + r.get("vs_none_lo", np.nan)) for r in pts]
            hi = [100 * (base[key] + r.get("vs_none_hi", np.nan)) for r in pts]
            ax.fill_between(xs, lo, hi, color=line.get_color(), alpha=0.15, label="95 % interval (paired, vs none)")
        if base is not None:
            ax.axhline(100 * base[key], ls=":", c=line.get_color(), label=f"no pre-training ({label})")
        for x, y in zip(xs, ys, strict=False):
            ax.annotate(f"{y:.1f}", (x, y), textcoords="offset points", xytext=(0, 6), fontsize=7, ha="center")
    for k, r in enumerate(pts):  # alternate label heights: nearby outlier levels would overlap
        ax.annotate(r["setting"], (xs[k], 100 * r["auc5_ransac"]), textcoords="offset points",
                    xytext=(3, 14 if k % 2 else -14), fontsize=7)
    ax.set_xlim(left=0)
    ax.set_ylim(bottom=0, top=max(1.0, ax.get_ylim()[1]))
    ax.legend(fontsize=7)
    ax.set_xlabel("pre-training input outlier ratio (GT) %")
    ax.set_ylabel("AUC@5° %")
    ax.set_title("CorrMAE pre-training input vs downstream pose AUC")
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
