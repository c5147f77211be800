"""Compaction: many unit manifests → few Parquet files, rows unchanged (`dcorr compact DIR`, and
during a build, whenever COMPACT_AT unit files have accumulated). A DiverseCorr-scale build (1 M
pairs, 128 a unit) has ~8,000 units; scanning that many files costs more than reading their rows.

Each compacted file `manifests/compact-NNNNN.parquet` lists its units in its key-value metadata
(`dcorr_units`). It is written whole (temp + rename, or one object), and only then are the unit
files deleted; a crash in between leaves both, and the reader ignores unit files a compacted file
covers, so no row is ever seen twice and a resumed build still knows which units are done. Readers
take a consistent snapshot while this runs (`reader.Dataset.manifests`). Units being committed
while it runs are left for the next compaction.
"""
from __future__ import annotations

import io
import json
from pathlib import Path

import pyarrow as pa
import pyarrow.parquet as pq

from .errors import DatasetError
from .layout import COMPACT_PREFIX, COMPACT_RE, MANIFESTS
from .reader import Dataset
from .schema import schema_metadata

GROUP = 1024  # units per compacted file at most
COMPACT_AT = 256  # uncompacted unit manifests a build lets accumulate (and `stats` suggests compacting at)


def uncompacted(root: str | Path) -> int:
    """Unit manifest files not yet merged into a compacted file."""
    return Dataset(root).uncompacted()


def compact(root: str | Path, min_files: int = 1, group: int = GROUP) -> dict:
    """Merge uncovered unit manifests once there are at least `min_files` of them. Returns
    {'compacted_units', 'files_written', 'removed_covered'}. A full disk or a read-only folder is
    one line; what was committed stays as it was."""
    try:
        return _compact(Dataset(root), min_files, group)
    except OSError as e:
        raise DatasetError(f"{root}: cannot compact ({e.strerror or e}); the manifests are unchanged") from None


def _units_of(ds: Dataset, name: str) -> list[str]:
    md = pq.read_schema(ds.store.open(ds.layout.manifest_rel(name))).metadata or {}
    return json.loads(md.get(b"dcorr_units", b"[]"))


def _merge_compacted(ds: Dataset, names: list[str]) -> int:
    """Compacted files → one (their units listed together); the new file is written whole before the
    old ones are removed (a crash in between leaves old files whose units the newer one covers:
    `Dataset.listing` ignores them, and the next compaction removes them)."""
    st, lay = ds.store, ds.layout
    units = [u for n in names for u in _units_of(ds, n)]
    tab = pa.concat_tables([ds.read_file(n) for n in names])
    meta = {**schema_metadata(), b"dcorr_units": json.dumps(units).encode()}
    buf = io.BytesIO()
    pq.write_table(tab.replace_schema_metadata(meta), buf)
    nxt = 1 + max(int(n[len(COMPACT_PREFIX):-len(".parquet")]) for n in ds.listing()[0])
    st.write_bytes(lay.manifest_rel(f"{COMPACT_PREFIX}{nxt:05d}.parquet"), buf.getvalue())
    for n in names:
        st.remove(lay.manifest_rel(n))
    return len(names)


def _compact(ds: Dataset, min_files: int, group: int) -> dict:
    st, lay = ds.store, ds.layout
    compacted, units, covered = ds.listing()
    stale = [n for n in st.list(MANIFESTS) if n.endswith(".parquet") and (n[:-8] in covered if not COMPACT_RE.match(n)
                                                                          else n not in compacted)]
    for n in stale:  # finish a compaction a crash interrupted
        st.remove(lay.manifest_rel(n))
    report = {"compacted_units": 0, "files_written": 0, "removed_covered": len(stale), "merged_compact": 0}
    small = [n for n in compacted if len(_units_of(ds, n)) < group] if min_files <= 1 else []
    if len(small) > 1:  # `dcorr compact`: the small compact files a --compact-every 1 build leaves, merged too
        report["merged_compact"] = _merge_compacted(ds, small)
        compacted, units, _ = ds.listing()
    if len(units) < max(1, min_files):
        return report
    nxt = 1 + max((int(n[len(COMPACT_PREFIX):-len(".parquet")]) for n in compacted), default=-1)
    for k in range(0, len(units), group):
        chunk = units[k:k + group]
        tab = pa.concat_tables([ds.read_file(n) for n in chunk])  # an unreadable one: one line naming it
        meta = {**schema_metadata(), b"dcorr_units": json.dumps([n[:-len(".parquet")] for n in chunk]).encode()}
        buf = io.BytesIO()
        pq.write_table(tab.replace_schema_metadata(meta), buf)
        st.write_bytes(lay.manifest_rel(f"{COMPACT_PREFIX}{nxt:05d}.parquet"), buf.getvalue())
        for n in chunk:
            st.remove(lay.manifest_rel(n))
        nxt += 1
        report["compacted_units"] += len(chunk)
        report["files_written"] += 1
    return report
