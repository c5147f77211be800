"""Where every part of a dcorr dataset lives: the one home of its path and name rules.

    DIR/dataset.json              config, seed, versions, counts, shard list, mixture weights
    DIR/shards/<unit>-000.tar     WebDataset samples of one work unit (more tars when a unit rolls over)
    DIR/manifests/<unit>.parquet  one row per attempted pair of the unit; its presence marks the unit done
    DIR/manifests/compact-*.parquet  many units' rows in one file (`dcorr compact`); lists its units
    DIR/sources/, DIR/sfm/        COLMAP → posed JSON conversions, SfM runs
    DIR/.tmp/<unit>~<attempt>/    a unit being written (never visible, redone after a crash); one folder per
                                  attempt, so a retried or orphaned attempt never writes into another's
    DIR/.lock                     held (fcntl) by the one build writing into DIR

A unit is `<source id>-u<chunk>` (source id `s003-visp_cube`), a pair key `<source id>-<i>-<j>`;
keys never contain dots (webdataset splits member names at the first dot).
"""
from __future__ import annotations

import fcntl
import json
import os
import re
import socket
import time
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

DATASET_JSON = "dataset.json"
SHARDS = "shards"
MANIFESTS = "manifests"
SOURCES = "sources"
SFM = "sfm"
TMP = ".tmp"
LOCK = ".lock"
COMPACT_PREFIX = "compact-"
# everything dcorr may write into DIR: --overwrite removes these and nothing else
OWN = frozenset({DATASET_JSON, SHARDS, MANIFESTS, SOURCES, SFM, TMP, LOCK, f".{DATASET_JSON}.tmp"})

KEY_RE = re.compile(r"^[A-Za-z0-9_-]+$")
SHARD_RE = re.compile(r"^(?P<unit>[A-Za-z0-9_-]+)-(?P<part>\d{3})\.tar$")
UNIT_RE = re.compile(r"^(?P<source>[A-Za-z0-9_-]+)-u(?P<chunk>\d{5})$")


class DatasetError(ValueError):
    """A folder that is not (yet) a usable dcorr dataset, or one another build holds."""


def source_id(index: int, stem: str) -> str:
    """A short, dot-free, filesystem-safe id: s003-visp_cube."""
    stem = re.sub(r"[^A-Za-z0-9_-]+", "_", stem)[:40] or "src"
    return f"s{index:03d}-{stem}"


def unit_name(source: str, chunk: int) -> str:
    return f"{source}-u{chunk:05d}"


def pair_key(source: str, i: int, j: int) -> str:
    return f"{source}-{i:06d}-{j:06d}"


def source_row_key(source: str) -> str:
    """The key of the one row a source that could not be planned gets."""
    return f"{source}-source"


def shard_name(unit: str, part: int) -> str:
    return f"{unit}-{part:03d}.tar"


def dataset_of_shard(path: str | Path) -> Path | None:
    """The dataset folder a shard file sits in (DIR/shards/x.tar → DIR), or None."""
    p = Path(path)
    return p.parent.parent if p.parent.name == SHARDS and Layout(p.parent.parent).is_dataset() else None


def source_of_shard(name: str) -> str | None:
    """Shard file name → source id (None for names dcorr does not write)."""
    m = SHARD_RE.match(name)
    if not m:
        return None
    u = UNIT_RE.match(m.group("unit"))
    return u.group("source") if u else m.group("unit")


@dataclass(frozen=True)
class Layout:
    """Paths of one dataset folder."""

    root: Path

    def __post_init__(self):
        object.__setattr__(self, "root", Path(self.root))

    dataset_json = property(lambda self: self.root / DATASET_JSON)
    shards = property(lambda self: self.root / SHARDS)
    manifests = property(lambda self: self.root / MANIFESTS)
    sources = property(lambda self: self.root / SOURCES)
    sfm = property(lambda self: self.root / SFM)
    tmp = property(lambda self: self.root / TMP)
    lock = property(lambda self: self.root / LOCK)

    def unit_tmp(self, unit: str, attempt: str = "") -> Path:
        return self.tmp / (f"{unit}~{attempt}" if attempt else unit)

    def shard_pattern(self, unit: str, attempt: str = "") -> str:
        """webdataset ShardWriter pattern of a unit's tars, inside its temp folder."""
        return str(self.unit_tmp(unit, attempt) / f"{unit}-%03d.tar")

    def shard(self, name: str) -> Path:
        return self.shards / name

    def manifest(self, unit: str) -> Path:
        return self.manifests / f"{unit}.parquet"

    def unit_manifest_tmp(self, unit: str, attempt: str = "") -> Path:
        return self.unit_tmp(unit, attempt) / f"{unit}.parquet"

    def source_json(self, sid: str, what: str) -> Path:
        return self.sources / f"{sid}.{what}.json"

    def sfm_work(self, sid: str) -> Path:
        return self.sfm / sid

    def sfm_frames(self, sid: str) -> Path:
        return self.sfm / f"{sid}-frames"

    def shard_files(self) -> list[Path]:
        return sorted(self.shards.glob("*.tar")) if self.shards.is_dir() else []

    def is_dataset(self) -> bool:
        return self.dataset_json.is_file()

    def foreign(self) -> list[str]:
        """Entries of DIR that dcorr did not write (sorted)."""
        if not self.root.is_dir():
            return []
        return sorted(p.name for p in self.root.iterdir() if p.name not in OWN)


def write_json(path: Path, doc) -> None:
    """Atomic: a reader sees the old file or the new one, never half of one."""
    path = Path(path)
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_text(json.dumps(doc, indent=2, sort_keys=True))
    os.replace(tmp, path)


@contextmanager
def hold(root: Path):
    """Exclusive build lock on DIR/.lock (fcntl: released by the kernel when the holder dies, so a
    killed build never leaves a stale lock). A second build into DIR gets a DatasetError naming the
    holder."""
    lay = Layout(root)
    fd = os.open(lay.lock, os.O_RDWR | os.O_CREAT, 0o644)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        holder = os.pread(fd, 512, 0).decode(errors="replace").strip() or "another process"
        os.close(fd)
        raise DatasetError(f"{root} is locked by a running build ({holder}); wait for it or use another --out") \
            from None
    os.ftruncate(fd, 0)
    os.pwrite(fd, f"pid {os.getpid()} on {socket.gethostname()} since {time.strftime('%Y-%m-%d %H:%M:%S')}".encode(), 0)
    try:
        yield
    finally:
        fcntl.flock(fd, fcntl.LOCK_UN)
        os.close(fd)
