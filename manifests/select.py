"""Subsets without rebuilding: a selection over the Parquet manifests → (shard, key) lists the
trainer's loader reads (`--select EXPR`, or a subset file written by `dcorr select --out`).

EXPR is `;`-separated clauses:
  domain=indoor,outdoor    matcher=sift-nn    source_kind=video    label_kind=epipolar    filter=ransac
  outlier_gt=0.2:0.9       outlier_est=:0.5   n_kept=100:          (ranges LO:HI, inclusive, either side open)
  count=1000               seed=0             (a seeded draw of COUNT pairs)
Only `ok` pairs are selectable. The draw orders pairs by a hash of (seed, the dataset's position in
the list, pair key) — not its path: a copy elsewhere draws the same pairs —, so for one filter and
seed, count=1000 ⊂ count=2000 ⊂ …: nested subsets for scale studies, at no rebuild cost.
"""
from __future__ import annotations

import hashlib
import json
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc

from .errors import DatasetError, DcorrError
from .layout import SHARDS, Layout, check_shard_name
from .reader import Dataset, local_path
from .store import is_url, open_regular, parse_json

SET_FIELDS = ("domain", "matcher", "source", "source_kind", "label_kind", "filter")
RANGE_FIELDS = {"outlier_gt": "outlier_ratio_gt", "outlier_est": "outlier_ratio_est", "n_kept": "n_kept",
                "n_putative": "n_putative"}


@dataclass(frozen=True)
class Selection:
    sets: tuple[tuple[str, tuple[str, ...]], ...] = ()
    ranges: tuple[tuple[str, float | None, float | None], ...] = ()
    count: int | None = None
    seed: int = 0


def parse(expr: str) -> Selection:
    sets, ranges, count, seed = [], [], None, 0
    for clause in filter(None, (c.strip() for c in expr.split(";"))):
        key, eq, val = clause.partition("=")
        key, val = key.strip(), val.strip()
        if not eq:
            raise DcorrError(f"--select: {clause!r} is not KEY=VALUE")
        if key in SET_FIELDS:
            sets.append((key, tuple(v.strip() for v in val.split(","))))
        elif key in RANGE_FIELDS:
            ranges.append((key, *_range(key, val)))
        elif key in ("count", "seed"):
            n = _int(key, val)
            if key == "count" and n < 1:
                raise DcorrError(f"--select: count must be ≥ 1, got {n}")
            count, seed = (n, seed) if key == "count" else (count, n)
        else:
            known = ", ".join([*SET_FIELDS, *RANGE_FIELDS, "count", "seed"])
            raise DcorrError(f"--select: unknown key {key!r}; known: {known}")
    return Selection(tuple(sets), tuple(ranges), count, seed)


def _int(key: str, val: str) -> int:
    try:
        return int(val)
    except ValueError:
        raise DcorrError(f"--select: {key} takes an integer, got {val!r}") from None


def _range(key: str, val: str) -> tuple[float | None, float | None]:
    lo, colon, hi = val.partition(":")
    if not colon:
        raise DcorrError(f"--select: {key} takes a range LO:HI, got {val!r}")
    try:
        return (float(lo) if lo else None, float(hi) if hi else None)
    except ValueError:
        raise DcorrError(f"--select: {key} range {val!r} is not LO:HI numbers") from None


def _rank(keys: list[str], seed: int) -> np.ndarray:
    """A per-key pseudo-random rank, independent of the other keys (so draws nest)."""
    return np.array([int.from_bytes(hashlib.blake2b(f"{seed}:{k}".encode(), digest_size=8).digest(), "little")
                     for k in keys], dtype=np.uint64)


def select(roots: list[str | Path], sel: Selection) -> pa.Table:
    """Rows (root, shard, pair_key, …) of the selected ok pairs, across datasets."""
    tables, pos = [], {}  # pos: each dataset's first position in the list
    for i, root in enumerate(roots):
        root = str(root) if is_url(str(root)) else str(Path(root).resolve())
        pos.setdefault(root, i)
        try:
            dset = Dataset(root)
        except DatasetError as e:
            raise DcorrError(f"{e} (--select needs dataset folders)") from None
        expr = pc.field("status") == "ok"
        for key, vals in sel.sets:
            expr &= pc.field(key).isin(list(vals))
        for key, lo, hi in sel.ranges:
            col = pc.field(RANGE_FIELDS[key])
            if lo is not None:
                expr &= col >= lo
            if hi is not None:
                expr &= col <= hi
        cols = ["pair_key", "shard", "domain", "matcher", "source", "outlier_ratio_gt", "outlier_ratio_est"]
        used = ["status", *(k for k, _ in sel.sets), *(RANGE_FIELDS[k] for k, _, _ in sel.ranges)]
        t = dset.manifests(cols, filter=expr, filter_on=used)
        tables.append(t.append_column("root", pa.array([root] * len(t), pa.string())))
    t = pa.concat_tables(tables) if tables else pa.table({})
    if sel.count is not None and len(t) > sel.count:
        # (the dataset's position in the list, key): a copy of a dataset elsewhere draws the same pairs
        ids = [f"{pos[r]}/{k}" for r, k in zip(t["root"].to_pylist(), t["pair_key"].to_pylist(), strict=False)]
        order = np.argsort(_rank(ids, sel.seed), kind="stable")[:sel.count]
        t = t.take(pa.array(np.sort(order)))
    return t


def write_subset(roots, sel: Selection, out: str, expr: str = "") -> dict:
    """A subset file: the selection, and per shard path the keys to read."""
    t = select(roots, sel)
    by_shard: dict[str, list[str]] = {}
    for root, shard, key in zip(t["root"].to_pylist(), t["shard"].to_pylist(), t["pair_key"].to_pylist(), strict=False):
        by_shard.setdefault(Layout(root).shard_url(shard, f"{root} manifests"), []).append(key)
    roots = [str(r) if is_url(str(r)) else str(Path(r).resolve()) for r in roots]
    doc = {"format": "dcorr-subset/1", "expr": expr, "selection": asdict(sel), "datasets": roots,
           "pairs": len(t), SHARDS: {k: sorted(v) for k, v in sorted(by_shard.items())}}
    from .output import write_file

    write_file(str(out), json.dumps(doc, indent=2, sort_keys=True).encode(), "--out",
               inputs=[r for r in roots if not is_url(r)])
    return doc


def _subset_shard(url, roots: list[str], origin: str) -> str:
    """A shard entry of a subset file: `<dataset>/shards/<unit>-NNN.tar` of one of the file's own
    datasets (a URL only under such a root; a local path resolved, so `..` or links cannot leave it)."""
    if not isinstance(url, str):
        raise DcorrError(f"{origin}: shard entry {url!r} is not a path")
    parent, _, name = url.replace("\\", "/").rpartition("/")
    root, _, folder = parent.rpartition("/")
    check_shard_name(name, origin)
    if folder != SHARDS:
        raise DcorrError(f"{origin}: shard {url!r} is not in a dataset's {SHARDS}/ folder")
    if is_url(url):
        if root not in roots:
            raise DcorrError(f"{origin}: shard {url!r} is not under one of the file's datasets (a URL in a subset file "
                             "must be inside its own dataset root)")
        return url
    local_path(url, origin, "shard")
    real = Path(url).resolve()
    if str(real.parent.parent) not in roots or real.parent.name != SHARDS:
        raise DcorrError(f"{origin}: shard {url!r} resolves outside the file's datasets ({real})")
    return str(real)


def read_subset(path: str | Path) -> dict[str, frozenset[str]]:
    """Shard path → keys. Every shard must lie in the `shards/` folder of one of the datasets the
    file names (a subset file never gets to run `pipe:` commands, reach other URLs or leave its
    datasets): anything else is refused naming the file and the entry."""
    try:
        with open_regular(str(path), follow=True) as f:
            doc = parse_json(f.read(64 << 20), str(path), DcorrError)
    except OSError as e:
        raise DcorrError(f"{path}: not a readable subset file ({e.strerror or e})") from None
    if not isinstance(doc, dict) or doc.get("format") != "dcorr-subset/1" or not isinstance(doc.get(SHARDS), dict):
        raise DcorrError(f"{path}: not a dcorr subset file")
    datasets = doc.get("datasets") or []
    if not isinstance(datasets, list) or not all(isinstance(d, str) for d in datasets):
        raise DcorrError(f"{path}: datasets must be a list of paths")
    roots = [d if is_url(d) else str(Path(d).resolve()) for d in datasets]
    out = {}
    for url, keys in doc[SHARDS].items():
        if not isinstance(keys, list) or not all(isinstance(k, str) for k in keys):
            raise DcorrError(f"{path}: shard entry {url!r} is not a .tar path with a list of keys")
        out[_subset_shard(url, roots, str(path))] = frozenset(keys)
    return out
