"""`dcorr verify`: shards ↔ manifests agreement and, unless --quick, every sample against the contract.

Full check: each tar reads to the end; members are only the contract's (no pickle, no stray names);
`.npy` headers parse with the contract's dtype and shape, lengths equal corr.npy's N; meta.json
parses with its required keys; the manifest row agrees with its sample (n_putative, n_kept).
--quick: keys only (which shards hold which keys), as fast as reading tar headers.
"""
from __future__ import annotations

from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path

from .codec import SampleError, decode_sample
from .reader import Dataset, ShardError, read_tar


@dataclass
class Report:
    problems: list[str] = field(default_factory=list)
    units: int = 0
    shards: int = 0
    samples: int = 0
    rows: dict[str, int] = field(default_factory=dict)

    def summary(self) -> str:
        rows = ", ".join(f"{k} {v}" for k, v in sorted(self.rows.items()))
        return f"{self.units} units, {self.shards} shards, {self.samples} samples; rows: {rows or 'none'}"


def _expected(tab: list[dict], rep: Report) -> dict[str, dict[str, dict]]:
    dup = [k for k, c in Counter(r["pair_key"] for r in tab).items() if c > 1]
    if dup:
        rep.problems.append(f"{len(dup)} duplicated pair keys in manifests, e.g. {dup[0]}")
    expected: dict[str, dict[str, dict]] = {}
    for r in tab:
        if r["status"] == "ok":
            if not r["shard"]:
                rep.problems.append(f"{r['pair_key']}: ok row without shard")
                continue
            expected.setdefault(r["shard"], {})[r["pair_key"]] = r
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


def _check_shard(path: Path, want: dict[str, dict], quick: bool, rep: Report) -> None:
    keys = []
    try:
        for raw in read_tar(path):
            if "__bad__" in raw:
                rep.problems.append(f"shard {path.name}: {raw['__key__']} refused: {raw['__bad__']}")
                continue
            keys.append(raw["__key__"])
            if not quick:
                err = _check_sample(raw, want.get(raw["__key__"]), path.name)
                if err:
                    rep.problems.append(err)
    except ShardError as e:
        rep.problems.append(f"shard {path.name} unreadable: {e}")
        return
    rep.samples += len(keys)
    if len(keys) != len(set(keys)):
        rep.problems.append(f"shard {path.name} repeats a key")
    if set(keys) != set(want):
        rep.problems.append(f"shard {path.name}: {len(set(keys) - set(want))} keys not in manifests, "
                            f"{len(set(want) - set(keys))} manifest keys missing")


def verify(root: Path, quick: bool = False) -> Report:
    """A Report (problems empty = consistent). DatasetError for a folder with nothing to verify."""
    ds = Dataset(root)
    tab = ds.manifests(["pair_key", "shard", "status", "unit", "n_putative", "n_kept"]).to_pylist()
    rep = Report(units=len({r["unit"] for r in tab}), rows=dict(Counter(r["status"] for r in tab)))
    expected = _expected(tab, rep)
    on_disk = {p.name: p for p in ds.layout.shard_files()}
    rep.shards = len(on_disk)
    for name in sorted(set(expected) - set(on_disk)):
        rep.problems.append(f"shard {name} is in the manifests but missing on disk")
    for name, path in on_disk.items():
        _check_shard(path, expected.get(name, {}), quick, rep)
    return rep
