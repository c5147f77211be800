"""`dcorr verify`: shards ↔ manifests agreement and, unless --quick, every sample against the contract.

Full check: each committed tar's sha256 equals the one its manifest rows record (a flipped byte is
caught even where the sample still parses); each tar reads to the end; members are only the
contract's (no pickle, no stray names); `.npy` headers parse with the contract's dtype and shape,
lengths equal corr.npy's N, values are finite and in range; meta.json parses with its required keys
and a sane geometry; the manifest row agrees with its sample (n_putative, n_kept).
--quick: keys only (which shards hold which keys), as fast as reading tar headers; no checksums.
Also reported: tars no manifest names (uncommitted: a unit being written, or a crash's leftover,
which a resumed build removes), unreadable manifests, and an unfinished build (`complete: false`).
"""
from __future__ import annotations

import hashlib
from collections import Counter
from dataclasses import dataclass, field

from .codec import decode_sample
from .errors import DatasetError, SampleError, ShardError
from .layout import MANIFESTS, check_shard_name
from .reader import Dataset, duplicate_keys, iter_tar, open_shard


@dataclass
class Report:
    problems: list[str] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)  # not problems: an unfinished build, leftovers of a unit
    units: int = 0
    shards: int = 0
    samples: int = 0
    rows: dict[str, int] = field(default_factory=dict)

    def summary(self) -> str:
        rows = ", ".join(f"{k} {v}" for k, v in sorted(self.rows.items()))
        return f"{self.units} units, {self.shards} shards, {self.samples} samples; rows: {rows or 'none'}"


def _expected(tab: list[dict], rep: Report, where: str) -> dict[str, dict[str, dict]]:
    expected: dict[str, dict[str, dict]] = {}
    for r in tab:
        if r["status"] != "ok":
            continue
        try:
            name = check_shard_name(r["shard"], f"{where} row {r['pair_key']}")
        except DatasetError as e:
            rep.problems.append(str(e))
            continue
        expected.setdefault(name, {})[r["pair_key"]] = r
    return expected


def _check_sample(raw: dict, row: dict | None, name: str) -> str | None:
    try:
        s = decode_sample(raw)
    except SampleError as e:
        return f"shard {name}: {e}"
    if row is None:
        return None
    if row["n_putative"] != len(s["corr"]) or row["n_kept"] != int(s["kept"].sum()):
        return (f"shard {name}: {s['__key__']}: manifest says {row['n_putative']} putative / {row['n_kept']} kept, "
                f"the sample holds {len(s['corr'])} / {int(s['kept'].sum())}")
    return None


class _Hashing:
    """A read-only file wrapper that hashes what passes through it."""

    def __init__(self, f):
        self.f, self.h = f, hashlib.sha256()

    def read(self, n: int = -1) -> bytes:
        data = self.f.read(n)
        self.h.update(data)
        return data

    def drain(self) -> str:
        for chunk in iter(lambda: self.f.read(1 << 20), b""):
            self.h.update(chunk)
        return self.h.hexdigest()


def _digest(want: dict[str, dict]) -> str | None:
    got = {r.get("shard_sha256") for r in want.values()}
    return next(iter(got)) if len(got) == 1 else None


def _digest_problem(name: str, want: dict[str, dict], schema: int) -> str | None:
    """A shard's rows must agree on one sha256, and (schema ≥ 3) record one: a null must not turn the
    check off."""
    got = {r.get("shard_sha256") for r in want.values()}
    if len(got) > 1:
        return f"shard {name}: its manifest rows record {len(got)} different sha256 values"
    if got == {None} and schema >= 3:
        return f"shard {name}: no sha256 recorded in its manifest rows (schema {schema} records one for every shard)"
    return None


def _check_shard(ds: Dataset, name: str, want: dict[str, dict], quick: bool, rep: Report) -> None:
    url, keys = ds.layout.shard_url(name), []
    try:
        with open_shard(url) as f:
            src = _Hashing(f)
            for raw in iter_tar(src, url):
                if "__bad__" in raw:
                    rep.problems.append(f"shard {name}: {raw['__key__']} refused: {raw['__bad__']}")
                    continue
                keys.append(raw["__key__"])
                if not quick:
                    err = _check_sample(raw, want.get(raw["__key__"]), name)
                    if err:
                        rep.problems.append(err)
            digest = src.drain()
    except ShardError as e:
        rep.problems.append(f"shard {name} unreadable: {e}")
        return
    rep.samples += len(keys)
    schema = ds.doc.get("schema_version") if isinstance(ds.doc.get("schema_version"), int) else 3
    why = None if quick else _digest_problem(name, want, schema)
    if why:
        rep.problems.append(why)
    recorded = _digest(want)
    if not quick and recorded and digest != recorded:
        rep.problems.append(f"shard {name}: sha256 {digest[:12]}… is not the {recorded[:12]}… its manifest records "
                            "(the file changed after it was written)")
    if len(keys) != len(set(keys)):
        rep.problems.append(f"shard {name} repeats a key")
    if set(keys) != set(want):
        rep.problems.append(f"shard {name}: {len(set(keys) - set(want))} keys not in manifests, "
                            f"{len(set(want) - set(keys))} manifest keys missing")


def verify(root, quick: bool = False) -> Report:
    """A Report (problems empty = consistent). DatasetError for a folder with nothing to verify."""
    ds = Dataset(root)
    rep = Report()
    for name, why in ds.broken_manifests():
        rep.problems.append(f"manifest {name} unreadable: {why} (a resumed build moves it aside and redoes its unit)")
    if rep.problems:
        return rep
    tab = ds.manifests(["pair_key", "shard", "status", "unit", "n_putative", "n_kept", "shard_sha256"]).to_pylist()
    rep.units, rep.rows = len({r["unit"] for r in tab}), dict(Counter(r["status"] for r in tab))
    dup = duplicate_keys(root)  # readers count each key once; two rows of one key are still a problem
    if dup:
        rep.problems.append(f"{len(dup)} duplicated pair keys in manifests (readers count each once), e.g. {dup[0]}")
    expected = _expected(tab, rep, ds.store.path(MANIFESTS))
    on_storage = set(ds.layout.shard_files_on_storage())
    rep.shards = len(set(expected) & on_storage)
    for name in sorted(set(expected) - on_storage):
        rep.problems.append(f"shard {name} is in the manifests but missing on disk")
    for name in sorted(set(expected) & on_storage):
        _check_shard(ds, name, expected[name], quick, rep)
    stray = sorted(on_storage - set(expected))
    if stray:
        rep.notes.append(f"{len(stray)} uncommitted shard(s) no manifest names (a unit being written, or left by an "
                         f"interrupted build; a resume removes them): {', '.join(stray[:3])}")
    if not ds.complete:
        rep.notes.append(f"{root}: the build is not finished (dataset.json complete: false): a resume adds units")
    return rep
