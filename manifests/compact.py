"""Compaction: many unit manifests → few Parquet files, rows unchanged (`dcorr compact DIR`, and at
the end of a large build). A DiverseCorr-scale build (1 M pairs, 128 a unit) has ~8,000 unit files;
scanning that many files costs more than reading their rows.

Each compacted file `manifests/compact-NNNNN.parquet` lists its units in its key-value metadata
(`dcorr_units`). It is written beside, renamed into place, and only then are the unit files deleted;
a crash in between leaves both, and the reader ignores unit files a compacted file covers, so no
row is ever seen twice and a resumed build still knows which units are done.
"""
from __future__ import annotations

import json
import os
from pathlib import Path

import pyarrow as pa
import pyarrow.parquet as pq

from .layout import COMPACT_PREFIX
from .reader import Dataset
from .schema import MANIFEST_SCHEMA

GROUP = 1024  # units per compacted file
COMPACT_AT = 256  # unit manifests a build leaves before it compacts them (and `stats` suggests it)


def uncompacted(root: str | Path) -> int:
    """Unit manifest files not yet merged into a compacted file."""
    return sum(not p.name.startswith(COMPACT_PREFIX) for p in Dataset(root).manifest_files())


def compact(root: str | Path, min_files: int = 1, group: int = GROUP) -> dict:
    """Merge uncovered unit manifests once there are at least `min_files` of them. Returns
    {'compacted_units', 'files_written', 'removed_covered'}."""
    ds = Dataset(root)
    lay = ds.layout
    files, covered = ds._compacted()
    stale = [p for p in lay.manifests.glob("*.parquet") if not p.name.startswith(COMPACT_PREFIX) and p.stem in covered]
    for p in stale:  # finish a compaction a crash interrupted
        p.unlink()
    units = sorted(p for p in lay.manifests.glob("*.parquet") if not p.name.startswith(COMPACT_PREFIX))
    report = {"compacted_units": 0, "files_written": 0, "removed_covered": len(stale)}
    if len(units) < max(1, min_files):
        return report
    nxt = 1 + max((int(p.stem[len(COMPACT_PREFIX):]) for p in files), default=-1)
    for k in range(0, len(units), group):
        chunk = units[k:k + group]
        tab = pa.concat_tables([pq.read_table(p, schema=MANIFEST_SCHEMA) for p in chunk])
        meta = dict(tab.schema.metadata or {})
        meta[b"dcorr_units"] = json.dumps([p.stem for p in chunk]).encode()
        target = lay.manifests / f"{COMPACT_PREFIX}{nxt:05d}.parquet"
        tmp = lay.manifests / f".{target.name}.tmp"  # '.'-prefixed: invisible to pyarrow.dataset
        pq.write_table(tab.replace_schema_metadata(meta), tmp)
        os.replace(tmp, target)
        for p in chunk:
            p.unlink()
        nxt += 1
        report["compacted_units"] += len(chunk)
        report["files_written"] += 1
    return report
