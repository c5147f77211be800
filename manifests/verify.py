"""`dcorr verify`: shards ↔ manifests agreement, and every tar readable."""
from __future__ import annotations

import tarfile
from collections import Counter
from pathlib import Path

import pyarrow.dataset as ds


def shard_keys(path: Path) -> list[str]:
    """Sample keys of one tar, in order (webdataset groups members by the name before the first dot)."""
    keys: list[str] = []
    with tarfile.open(path) as tf:
        for m in tf:
            key = m.name.split(".", 1)[0]
            if not keys or keys[-1] != key:
                keys.append(key)
    return keys


def manifest_table(root: Path, columns: list[str] | None = None):
    return ds.dataset(str(Path(root) / "manifests"), format="parquet").to_table(columns=columns)


def verify(root: Path) -> list[str]:
    """Returns a list of problems (empty = consistent)."""
    root = Path(root)
    problems: list[str] = []
    if not (root / "manifests").exists():
        return [f"{root}: no manifests/ folder"]
    tab = manifest_table(root, ["pair_key", "shard", "status"]).to_pylist()
    dup = [k for k, c in Counter(r["pair_key"] for r in tab).items() if c > 1]
    if dup:
        problems.append(f"{len(dup)} duplicated pair keys in manifests, e.g. {dup[0]}")
    expected: dict[str, set[str]] = {}
    for r in tab:
        if r["status"] == "ok":
            if not r["shard"]:
                problems.append(f"{r['pair_key']}: ok row without shard")
            expected.setdefault(r["shard"], set()).add(r["pair_key"])
    on_disk = {p.name: p for p in sorted((root / "shards").glob("*.tar"))} if (root / "shards").exists() else {}
    for name in sorted(set(expected) - set(on_disk)):
        problems.append(f"shard {name} is in the manifests but missing on disk")
    for name, path in on_disk.items():
        try:
            keys = shard_keys(path)
        except (tarfile.TarError, OSError, EOFError) as e:
            problems.append(f"shard {name} unreadable: {e}")
            continue
        if len(keys) != len(set(keys)):
            problems.append(f"shard {name} repeats a key")
        want = expected.get(name, set())
        if set(keys) != want:
            problems.append(f"shard {name}: {len(set(keys) - want)} keys not in manifests, "
                            f"{len(want - set(keys))} manifest keys missing")
    return problems
