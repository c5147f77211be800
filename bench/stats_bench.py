"""dcorr stats on a large manifest: a synthetic million-row manifest (100 Parquet files), timed
end to end (scan + group-bys) against a plain Python loop over the same rows, in one run.

    python bench/stats_bench.py [--rows 1000000]
"""
from __future__ import annotations

import argparse
import shutil
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq

from dcorr.manifests.codec import table
from dcorr.manifests.layout import Layout
from dcorr.manifests.stats import compute, load


def make(root: Path, rows: int, files: int = 100) -> None:
    rng = np.random.default_rng(0)
    lay = Layout(root)
    lay.manifests.mkdir(parents=True)
    per = rows // files
    for f in range(files):
        n = rng.integers(100, 2001, per)
        kept = (n * rng.uniform(0.05, 0.9, per)).astype(int)
        ok = rng.random(per) > 0.1
        gt = np.where(rng.random(per) > 0.5, 1 - kept / n + rng.normal(0, 0.03, per), np.nan)
        names = ("sift-nn", "sift-ratio", "lightglue-disk")
        recs = [{"pair_key": f"f{f}-{i}", "source": f"src{i % 50}", "matcher": names[i % 3],
                 "filter": "ransac", "status": "ok" if ok[i] else "static", "n_putative": int(n[i]),
                 "n_kept": int(kept[i]),
                 "outlier_ratio_est": float(1 - kept[i] / n[i]),
                 "outlier_ratio_gt": None if np.isnan(gt[i]) else float(gt[i]),
                 "kept_precision_gt": None if np.isnan(gt[i]) else 0.95} for i in range(per)]
        pq.write_table(table(recs), lay.manifest(f"u{f:04d}"))


def python_loop(root: Path) -> dict:
    rows = load([root]).to_pylist()
    groups: dict[str, list] = {}
    for r in rows:
        if r["status"] == "ok":
            groups.setdefault(r["matcher"], []).append(r["outlier_ratio_est"])
    return {k: (statistics.mean(v), statistics.median(v)) for k, v in groups.items()}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--rows", type=int, default=1_000_000)
    a = ap.parse_args()
    root = Path(tempfile.mkdtemp(prefix="dcorr-stats-bench-"))
    t = time.perf_counter()
    make(root, a.rows)
    t_make = time.perf_counter() - t
    t = time.perf_counter()
    rep = compute(load([root]), ["matcher", "source"])
    t_stats = time.perf_counter() - t
    t = time.perf_counter()
    python_loop(root)
    t_loop = time.perf_counter() - t
    print(f"\nmanifest: {a.rows:,} rows in 100 Parquet files (written in {t_make:.1f} s); {len(rep['groups'])} groups")
    print(f"{'what':58} {'s':>7}")
    print(f"{'dcorr stats (all statistics, --by matcher,source)':58} {t_stats:7.2f}")
    print(f"{'python row loop (mean + median of one column per matcher)':58} {t_loop:7.2f}")
    print(f"ratio loop / dcorr: {t_loop / t_stats:.1f}× (the loop computes far less)")
    shutil.rmtree(root)


if __name__ == "__main__":
    main()
