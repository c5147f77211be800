"""The manifest contract: one Parquet row per *attempted* pair (ok or skipped), one file per work unit.

A sample (one per ok pair, in the unit's shard) holds:
  corr.npy   float32 (N, 4)  x1, y1, x2, y2 in original-image pixels, all putative matches
  kept.npy   bool    (N,)    the filter's decision
  score.npy  float32 (N,)    matcher confidence, higher = better
  gt_err.npy float32 (N,)    symmetric epipolar distance on normalised coords (when pose known)
  gt_reproj.npy float32 (N,) reprojection error in px, NaN unlabelled, inf occluded (when depth known)
  gt_px.npy     float32 (N,) homography transfer / disparity error in px (homography / disparity GT)
  meta.json  sizes, K1/K2, source, frames, timestamps, matcher/filter conf, resize, GT pose, normalisation
"""
from __future__ import annotations

from importlib import metadata

import pyarrow as pa

SCHEMA_VERSION = 1

MANIFEST_SCHEMA = pa.schema([
    ("pair_key", pa.string()),
    ("unit", pa.string()),
    ("shard", pa.string()),  # shard file name (relative to DIR/shards), null when skipped
    ("source", pa.string()),
    ("source_kind", pa.string()),
    ("domain", pa.string()),
    ("frame0", pa.int32()),
    ("frame1", pa.int32()),
    ("t0", pa.float64()),
    ("t1", pa.float64()),
    ("matcher", pa.string()),
    ("filter", pa.string()),
    ("n_putative", pa.int32()),
    ("n_kept", pa.int32()),
    ("outlier_ratio_est", pa.float32()),  # 1 − n_kept / n_putative under a geometric filter; null under none
    ("outlier_ratio_gt", pa.float32()),  # over labelled matches; null without GT
    ("n_labelled", pa.int32()),
    ("label_kind", pa.string()),
    ("kept_precision_gt", pa.float32()),
    ("kept_recall_gt", pa.float32()),
    ("median_motion_px", pa.float32()),
    ("width0", pa.int32()),
    ("height0", pa.int32()),
    ("width1", pa.int32()),
    ("height1", pa.int32()),
    ("status", pa.string()),  # ok | static | too_few_matches | decode_error | filter_error | no_media | ...
    ("error", pa.string()),
])


def dcorr_version() -> str:
    try:
        return metadata.version("dcorr")
    except metadata.PackageNotFoundError:  # running from a source tree
        return "0+unknown"


def table(rows: list[dict]) -> pa.Table:
    cols = {f.name: [r.get(f.name) for r in rows] for f in MANIFEST_SCHEMA}
    t = pa.table(cols, schema=MANIFEST_SCHEMA)
    return t.replace_schema_metadata({b"dcorr_schema_version": str(SCHEMA_VERSION).encode(),
                                      b"dcorr_version": dcorr_version().encode()})
