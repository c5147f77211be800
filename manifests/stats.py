"""`dcorr stats`: what datasets hold, from their Parquet manifests only (never the shards).

Everything is computed with pyarrow.compute group-bys over a pyarrow.dataset scan: no Python loop
over rows, so a million-row manifest takes seconds. JSON keys are stable (STATS_KEYS documents them).
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.dataset as ds

COLUMNS = ["pair_key", "source", "source_kind", "domain", "matcher", "filter", "status", "n_putative", "n_kept",
           "outlier_ratio_est", "outlier_ratio_gt", "kept_precision_gt", "kept_recall_gt", "label_kind"]
QUANTILES = (0.1, 0.25, 0.5, 0.75, 0.9)
HIST_BINS = 10  # outlier-ratio histogram over [0, 1]

# JSON layout: {"datasets": [...], "by": [...], "overall": GROUP, "groups": [GROUP, ...]} with GROUP =
STATS_KEYS = {
    "key": "dict of the --by columns → value (empty for overall)",
    "pairs_attempted": "rows in the manifests",
    "pairs_ok": "rows with status ok (samples in shards)",
    "skipped": "status → count, for every status other than ok",
    "correspondences": "sum of n_putative over ok pairs",
    "n_putative": "DIST over ok pairs", "n_kept": "DIST over ok pairs",
    "outlier_ratio_est": "DIST + hist over ok pairs with an estimate",
    "outlier_ratio_gt": "DIST + hist over ok pairs with ground truth",
    "kept_precision_gt": "mean over ok pairs with GT", "kept_recall_gt": "mean over ok pairs with GT",
    "share_over_90": "share of ok pairs with outlier ratio > 0.9 (GT where known, else estimated)",
    "DIST": "{count, mean, min, max, q10, q25, median, q75, q90}; hist: counts in 10 bins over [0, 1]",
}


def load(roots: list[Path]) -> pa.Table:
    """All manifests of the given dataset folders, with a `dataset` column."""
    tabs = []
    for r in roots:
        mdir = Path(r) / "manifests"
        if not mdir.is_dir():
            raise FileNotFoundError(f"{r}: no manifests/ folder (not a dcorr dataset)")
        d = ds.dataset(str(mdir), format="parquet")
        t = d.to_table(columns=[c for c in COLUMNS if c in d.schema.names])
        tabs.append(t.append_column("dataset", pa.array([str(r)] * len(t), pa.string())))
    return pa.concat_tables(tabs, promote_options="default")


def _dist(t: pa.Table, col: str, keys: list[str], hist: bool) -> dict[tuple, dict]:
    valid = t.filter(pc.is_valid(t[col]))
    if len(valid) == 0:
        return {}
    aggs = [(col, "count"), (col, "mean"), (col, "min"), (col, "max"),
            (col, "tdigest", pc.TDigestOptions(q=list(QUANTILES)))]
    g = valid.group_by(keys, use_threads=True).aggregate(aggs) if keys else None
    rows = g.to_pylist() if g is not None else [{
        f"{col}_count": len(valid), f"{col}_mean": pc.mean(valid[col]).as_py(), f"{col}_min": pc.min(valid[col]).as_py(),
        f"{col}_max": pc.max(valid[col]).as_py(), f"{col}_tdigest": pc.tdigest(valid[col], q=list(QUANTILES)).to_pylist()}]
    out = {}
    for r in rows:
        q = r[f"{col}_tdigest"]
        out[tuple(r[k] for k in keys)] = {
            "count": r[f"{col}_count"], "mean": r[f"{col}_mean"], "min": r[f"{col}_min"], "max": r[f"{col}_max"],
            "q10": q[0], "q25": q[1], "median": q[2], "q75": q[3], "q90": q[4]}
    if hist:
        b = pc.cast(pc.floor(pc.multiply(valid[col], HIST_BINS)), pa.int32())
        b = pc.min_element_wise(pc.max_element_wise(b, 0), HIST_BINS - 1)
        hb = valid.select(keys).append_column("_bin", b).group_by(keys + ["_bin"]).aggregate([("_bin", "count")])
        for r in hb.to_pylist():
            d = out[tuple(r[k] for k in keys)]
            d.setdefault("hist", [0] * HIST_BINS)[r["_bin"]] = r["_bin_count"]
    return out


def _means(t: pa.Table, cols: list[str], keys: list[str]) -> dict[tuple, dict]:
    if keys:
        rows = t.group_by(keys).aggregate([(c, "mean") for c in cols]).to_pylist()
    else:
        rows = [{f"{c}_mean": pc.mean(t[c]).as_py() for c in cols}]
    return {tuple(r[k] for k in keys): {c: r[f"{c}_mean"] for c in cols} for r in rows}


def compute(tab: pa.Table, by: list[str]) -> dict:
    for k in by:
        if k not in tab.schema.names:
            raise ValueError(f"--by {k!r}: not a manifest column ({', '.join(tab.schema.names)})")
    groups = [by] if by else []
    report = {"datasets": sorted(set(tab["dataset"].to_pylist())), "by": by}
    for name, keys in [("overall", [])] + [("groups", g) for g in groups]:
        res = _group_stats(tab, keys)
        report[name] = res[()] if name == "overall" else [res[k] for k in sorted(res, key=lambda k: [str(x) for x in k])]
    if not by:
        report["groups"] = []
    return report


def _group_stats(tab: pa.Table, keys: list[str]) -> dict[tuple, dict]:
    ok = tab.filter(pc.equal(tab["status"], "ok"))
    att = (tab.group_by(keys).aggregate([("status", "count")]).to_pylist() if keys
           else [{"status_count": len(tab)}])
    status = tab.group_by(keys + ["status"]).aggregate([("pair_key", "count")]).to_pylist()
    out: dict[tuple, dict] = {}
    for r in att:
        k = tuple(r[c] for c in keys)
        out[k] = {"key": dict(zip(keys, k)), "pairs_attempted": r["status_count"], "pairs_ok": 0, "skipped": {},
                  "correspondences": 0, "n_putative": None, "n_kept": None, "outlier_ratio_est": None,
                  "outlier_ratio_gt": None, "kept_precision_gt": None, "kept_recall_gt": None, "share_over_90": None}
    for r in status:
        k = tuple(r[c] for c in keys)
        if r["status"] == "ok":
            out[k]["pairs_ok"] = r["pair_key_count"]
        else:
            out[k]["skipped"][r["status"]] = r["pair_key_count"]
    if len(ok) == 0:
        return out
    sums = (ok.group_by(keys).aggregate([("n_putative", "sum")]).to_pylist() if keys
            else [{"n_putative_sum": pc.sum(ok["n_putative"]).as_py()}])
    for r in sums:
        out[tuple(r[c] for c in keys)]["correspondences"] = r["n_putative_sum"]
    for col, hist in (("n_putative", False), ("n_kept", False), ("outlier_ratio_est", True), ("outlier_ratio_gt", True)):
        for k, d in _dist(ok, col, keys, hist).items():
            out[k][col] = d
    for k, d in _means(ok, ["kept_precision_gt", "kept_recall_gt"], keys).items():
        out[k].update(d)
    ratio = pc.coalesce(ok["outlier_ratio_gt"], ok["outlier_ratio_est"])
    hard = ok.select(keys).append_column("_hard", pc.cast(pc.greater(ratio, 0.9), pa.float64()))
    hard = hard.filter(pc.is_valid(hard["_hard"]))
    for k, d in _means(hard, ["_hard"], keys).items():
        out[k]["share_over_90"] = d["_hard"]
    return out


def plot(tab: pa.Table, path: Path) -> None:
    """Outlier-ratio histograms per matcher (GT where known, else estimated) + pair counts per source."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    ok = tab.filter(pc.equal(tab["status"], "ok"))
    fig, (a1, a2) = plt.subplots(1, 2, figsize=(12, 4.5))
    ratio = pc.coalesce(ok["outlier_ratio_gt"], ok["outlier_ratio_est"]).to_numpy(zero_copy_only=False)
    matchers = ok["matcher"].to_numpy(zero_copy_only=False)
    for m in sorted(set(matchers)):
        v = ratio[(matchers == m) & np.isfinite(ratio.astype(float))].astype(float)
        if len(v):
            a1.hist(v, bins=np.linspace(0, 1, 21), alpha=0.55, label=f"{m} (n={len(v)}, mean {v.mean():.2f})")
    a1.set_xlabel("outlier ratio (GT where known, else RANSAC estimate)")
    a1.set_ylabel("pairs")
    a1.legend(fontsize=8)
    a1.set_title("outlier ratio per matcher")
    counts = tab.group_by(["source", "status"]).aggregate([("pair_key", "count")]).to_pylist()
    sources = sorted({r["source"] for r in counts})
    statuses = sorted({r["status"] for r in counts})
    bottom = np.zeros(len(sources))
    for s in statuses:
        v = np.array([sum(r["pair_key_count"] for r in counts if r["source"] == src and r["status"] == s) for src in sources])
        a2.barh([Path(x).name for x in sources], v, left=bottom, label=s)
        bottom += v
    a2.set_xlabel("pairs")
    a2.legend(fontsize=8)
    a2.set_title("pairs per source by status")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
