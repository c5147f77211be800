"""`dcorr stats`: what datasets hold, from their Parquet manifests only (never the shards).

Everything is computed with pyarrow.compute group-bys over a projected scan (only the columns
below): no Python loop over rows, so a million-row manifest takes seconds. JSON keys are stable
(STATS_KEYS documents them); JSON output rounds floats to 4 decimals (`rounded`).
"""
from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc

from .errors import DcorrError
from .reader import Dataset

COLUMNS = ["pair_key", "source", "source_kind", "domain", "matcher", "filter", "status", "n_putative", "n_kept",
           "outlier_ratio_est", "outlier_ratio_gt", "kept_precision_gt", "kept_recall_gt", "label_kind", "gate",
           "overlap", "error"]  # error: `--by status,error` groups the skips by their reason
QUANTILES = (0.1, 0.25, 0.5, 0.75, 0.9)
HIST_BINS = 10  # outlier-ratio histogram over [0, 1]
OVERLAP_BIN = 0.1  # --by overlap groups pairs in bins of this width

# JSON layout: {"datasets": [...], "by": [...], "source_prefix": str, "overall": GROUP, "groups": [GROUP, ...]}
STATS_KEYS = {
    "key": "dict of the --by columns → value (empty for overall)",
    "pairs_attempted": "rows in the manifests",
    "pairs_ok": "rows with status ok (samples in shards)",
    "skipped": "status → count, for every status other than ok",
    "gate": "gt | estimated → attempted pairs whose keep/skip checks used true geometry / the filter's estimate",
    "correspondences": "sum of n_putative over ok pairs",
    "n_putative": "DIST over ok pairs", "n_kept": "DIST over ok pairs",
    "outlier_ratio_est": "DIST + hist over ok pairs with an estimate",
    "outlier_ratio_gt": "DIST + hist over ok pairs with ground truth",
    "kept_precision_gt": "mean over ok pairs with GT", "kept_recall_gt": "mean over ok pairs with GT",
    "share_over_90": "share of ok pairs with outlier ratio > 0.9 (GT where known, else estimated)",
    "DIST": "{count, mean, min, max, q10, q25, median, q75, q90}; hist: counts in 10 bins over [0, 1]",
}


def _relative_sources(t: pa.Table) -> tuple[pa.Table, str]:
    enc = t["source"].combine_chunks().dictionary_encode()  # a few sources, many rows: work on the few
    vals = enc.dictionary.to_pylist()
    absolute = sorted({v for v in vals if v and os.path.isabs(v)})
    if not absolute:
        return t, ""
    prefix = os.path.commonpath(absolute) if len(absolute) > 1 else os.path.dirname(absolute[0])
    rel = pa.array([os.path.relpath(v, prefix) if v and os.path.isabs(v) else v for v in vals], pa.string())
    return t.set_column(t.schema.get_field_index("source"), "source", rel.take(enc.indices)), prefix


def load(roots: list[Path]) -> pa.Table:
    """All manifests of the given dataset folders (projected), with a `dataset` column; sources
    relative to their common folder (kept in the table's metadata)."""
    tabs = []
    for r in roots:
        t = Dataset(r).manifests(COLUMNS)
        tabs.append(t.append_column("dataset", pa.array([str(r)] * len(t), pa.string())))
    t, prefix = _relative_sources(pa.concat_tables(tabs, promote_options="default"))
    domain = pc.if_else(pc.equal(pc.fill_null(t["domain"], ""), ""), "-", t["domain"])
    t = t.set_column(t.schema.get_field_index("domain"), "domain", domain)
    return t.replace_schema_metadata({b"source_prefix": prefix.encode()})


def _binned(t: pa.Table, by: list[str]) -> pa.Table:
    if "overlap" not in by:
        return t
    v = t["overlap"].to_numpy(zero_copy_only=False).astype(float)
    lo = np.floor(np.nan_to_num(v, nan=-1) / OVERLAP_BIN) * OVERLAP_BIN
    labels = [f"{a:.1f}-{a + OVERLAP_BIN:.1f}" if np.isfinite(x) else "-" for a, x in zip(lo, v, strict=False)]
    return t.set_column(t.schema.get_field_index("overlap"), "overlap", pa.array(labels, pa.string()))


def _dist(t: pa.Table, col: str, keys: list[str], hist: bool) -> dict[tuple, dict]:
    valid = t.filter(pc.is_valid(t[col]))
    if len(valid) == 0:
        return {}
    valid = valid.set_column(valid.schema.get_field_index(col), col, pc.cast(valid[col], pa.float64())) \
        if pa.types.is_floating(valid.schema.field(col).type) else valid
    aggs = [(col, "count"), (col, "mean"), (col, "min"), (col, "max"),
            (col, "tdigest", pc.TDigestOptions(q=list(QUANTILES)))]
    g = valid.group_by(keys, use_threads=True).aggregate(aggs) if keys else None
    rows = g.to_pylist() if g is not None else [{
        f"{col}_count": len(valid), f"{col}_mean": pc.mean(valid[col]).as_py(),
        f"{col}_min": pc.min(valid[col]).as_py(),
        f"{col}_max": pc.max(valid[col]).as_py(),
        f"{col}_tdigest": pc.tdigest(valid[col], q=list(QUANTILES)).to_pylist()}]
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


def _round(x):
    if isinstance(x, float):
        return round(x, 4)
    if isinstance(x, dict):
        return {k: _round(v) for k, v in x.items()}
    if isinstance(x, list):
        return [_round(v) for v in x]
    return x


def compute(tab: pa.Table, by: list[str]) -> dict:
    for k in by:
        if k not in tab.schema.names:
            raise DcorrError(f"--by {k!r}: not a manifest column ({', '.join(tab.schema.names)})")
    tab = _binned(tab, by)
    report = {"datasets": sorted(set(tab["dataset"].to_pylist())), "by": by,
              "source_prefix": (tab.schema.metadata or {}).get(b"source_prefix", b"").decode()}
    report["overall"] = _group_stats(tab, [])[()]
    res = _group_stats(tab, by) if by else {}
    report["groups"] = [res[k] for k in sorted(res, key=lambda k: [str(x) for x in k])]
    return report


def rounded(report: dict) -> dict:
    """The report for JSON output: floats to 4 decimals (float32 columns carry noise beyond that)."""
    return _round(report)


def _counts(tab: pa.Table, keys: list[str], col: str) -> list[dict]:
    return tab.group_by(keys + [col]).aggregate([("pair_key", "count")]).to_pylist()


def _group_stats(tab: pa.Table, keys: list[str]) -> dict[tuple, dict]:
    ok = tab.filter(pc.equal(tab["status"], "ok"))
    att = (tab.group_by(keys).aggregate([("status", "count")]).to_pylist() if keys
           else [{"status_count": len(tab)}])
    out: dict[tuple, dict] = {}
    for r in att:
        k = tuple(r[c] for c in keys)
        out[k] = {"key": dict(zip(keys, k, strict=False)), "pairs_attempted": r["status_count"], "pairs_ok": 0,
                  "skipped": {},
                  "gate": {}, "correspondences": 0, "n_putative": None, "n_kept": None, "outlier_ratio_est": None,
                  "outlier_ratio_gt": None, "kept_precision_gt": None, "kept_recall_gt": None, "share_over_90": None}
    for r in _counts(tab, keys, "status"):
        g = out[tuple(r[c] for c in keys)]
        if r["status"] == "ok":
            g["pairs_ok"] = r["pair_key_count"]
        else:
            g["skipped"][r["status"]] = r["pair_key_count"]
    for r in _counts(tab.filter(pc.is_valid(tab["gate"])), keys, "gate"):
        out[tuple(r[c] for c in keys)]["gate"][r["gate"]] = r["pair_key_count"]
    if len(ok):
        _ok_stats(ok, keys, out)
    return out


def _ok_stats(ok: pa.Table, keys: list[str], out: dict) -> None:
    sums = (ok.group_by(keys).aggregate([("n_putative", "sum")]).to_pylist() if keys
            else [{"n_putative_sum": pc.sum(ok["n_putative"]).as_py()}])
    for r in sums:
        out[tuple(r[c] for c in keys)]["correspondences"] = r["n_putative_sum"]
    dists = (("n_putative", False), ("n_kept", False), ("outlier_ratio_est", True), ("outlier_ratio_gt", True))
    for col, hist in dists:
        for k, d in _dist(ok, col, keys, hist).items():
            out[k][col] = d
    for k, d in _means(ok, ["kept_precision_gt", "kept_recall_gt"], keys).items():
        out[k].update(d)
    ratio = pc.coalesce(ok["outlier_ratio_gt"], ok["outlier_ratio_est"])
    hard = ok.select(keys).append_column("_hard", pc.cast(pc.greater(ratio, 0.9), pa.float64()))
    hard = hard.filter(pc.is_valid(hard["_hard"]))
    for k, d in _means(hard, ["_hard"], keys).items():
        out[k]["share_over_90"] = d["_hard"]
