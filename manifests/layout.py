"""Where every part of a dcorr dataset lives: the one home of its path and name rules.

    DIR/dataset.json              config, seed, versions, counts, shard list, mixture weights, source fingerprints
    DIR/shards/<unit>-000.tar     WebDataset samples of one work unit (more tars when a unit rolls over)
    DIR/manifests/<unit>.parquet  one row per attempted pair of the unit; written last: it *is* the commit
    DIR/manifests/compact-NNNNN.parquet  many units' rows in one file; lists its units
    DIR/manifests/.broken-*       a manifest found unreadable at resume, moved aside (its unit is redone)
    DIR/README.md, DIR/card.png   the dataset card (`dcorr card`)
    DIR/sources/, DIR/sfm/        COLMAP → posed JSON conversions, SfM runs
    DIR/.tmp/<unit>~<attempt>/    a unit being written (never visible, redone after a crash); one folder per
                                  attempt, so a retried or orphaned attempt never writes into another's
    DIR/.lock                     held (fcntl) by the one build writing into DIR; in an object store a
                                  lease object naming pid, host and start, refreshed while the build runs

DIR may be a local folder or an object-store URL (`store.py`); for a URL the `.tmp` staging, the
SfM and COLMAP work happen in a local folder private to the build's processes (made fresh under
`$DCORR_STAGING`, default the system temp dir).
A unit is `<source id>-u<chunk>` (source id `s003-visp_cube`), a pair key `<source id>-<i>-<j>`;
keys never contain dots (webdataset splits member names at the first dot). Every shard name a
manifest gives must be a plain `<unit>-NNN.tar`: a reader never follows `../` out of DIR.
"""
from __future__ import annotations

import hashlib
import json
import os
import re
import stat
import tempfile
from functools import cached_property
from pathlib import Path

from .errors import DatasetError
from .store import Store, create_new, not_special

DATASET_JSON = "dataset.json"
SHARDS = "shards"
MANIFESTS = "manifests"
SOURCES = "sources"
SFM = "sfm"
TMP = ".tmp"
LOCK = ".lock"
CARD = "README.md"
CARD_PLOT = "card.png"
COMPACT_PREFIX = "compact-"
BROKEN_PREFIX = ".broken-"
# everything dcorr may write into DIR: --overwrite removes these and nothing else
OWN = frozenset({DATASET_JSON, SHARDS, MANIFESTS, SOURCES, SFM, TMP, LOCK, CARD, CARD_PLOT, f".{DATASET_JSON}.tmp",
                 f".{CARD}.tmp", f".{CARD_PLOT}.tmp"})

# what a published dataset holds (`dcorr card` prints an `hf upload` that sends these and nothing else: not
# .lock — a pid and host —, .tmp, moved-aside manifests, SfM work or conversions with local paths)
PUBLIC = (CARD, CARD_PLOT, DATASET_JSON, f"{SHARDS}/*.tar", f"{MANIFESTS}/*.parquet")
PRIVATE = (".*", "*/.*")  # hidden names anywhere: locks, temp files, `.broken-*` manifests
CARD_MARK = "<!-- written by dcorr card: dcorr replaces this file when the card is made again -->"
RUN_CONFIG, RUN_METRICS = "config.json", "metrics.jsonl"  # what makes a folder a training run (model/run_dir.py)


def is_run(path) -> bool:
    """A training run folder: config.json and metrics.jsonl written by a run."""
    path = Path(path)
    return (path / RUN_CONFIG).is_file() and (path / RUN_METRICS).exists()

KEY_RE = re.compile(r"^[A-Za-z0-9_-]+\Z")  # \Z: "$" also matches before a trailing newline
SHARD_RE = re.compile(r"^(?P<unit>[A-Za-z0-9_-]+)-(?P<part>\d{3})\.tar\Z")
UNIT_RE = re.compile(r"^(?P<source>[A-Za-z0-9_-]+)-u(?P<chunk>\d{5})\Z")
COMPACT_RE = re.compile(r"^compact-\d{5}\.parquet\Z")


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


def is_manifest_name(name: str) -> bool:
    """A committed manifest file name (unit or compacted), not a temp or moved-aside file."""
    return name.endswith(".parquet") and not name.startswith(".") and (
        COMPACT_RE.match(name) is not None or not name.startswith(COMPACT_PREFIX))


def check_shard_name(name, origin: str) -> str:
    """A shard name from a manifest: a plain `<unit>-NNN.tar` (no path), else a DatasetError."""
    if not isinstance(name, str) or not SHARD_RE.match(name):
        raise DatasetError(f"{origin}: shard {name!r} is not a shard name of this dataset (a plain <unit>-NNN.tar; "
                           "paths are refused)")
    return name


def dataset_of_shard(path: str | Path) -> str | None:
    """The dataset root a shard file sits in (DIR/shards/x.tar → DIR), or None."""
    s = str(path).replace("\\", "/")
    parent, _, name = s.rpartition("/")
    root, _, folder = parent.rpartition("/")
    if folder != SHARDS or not SHARD_RE.match(name) or not root:
        return None
    return root if Layout(root).is_dataset() else None


def source_of_shard(name: str) -> str | None:
    """Shard file name → source id (None for names dcorr does not write)."""
    m = SHARD_RE.match(name)
    if not m:
        return None
    u = UNIT_RE.match(m.group("unit"))
    return u.group("source") if u else m.group("unit")


STAGING_ENV = "DCORR_STAGING_SESSION"  # the process tree's private staging folder (set for worker processes)


def _private(path: str | None) -> Path | None:
    """`path` if it is a real folder (not a link) this user owns that nobody else may enter."""
    if not path:
        return None
    try:
        st = os.lstat(path)
    except OSError:
        return None
    ok = stat.S_ISDIR(st.st_mode) and st.st_uid == os.getuid() and not (st.st_mode & 0o077)
    return Path(path) if ok else None


def _session() -> Path:
    """This build's private staging folder: made fresh (mkdtemp: 0700, an unpredictable name) under
    $DCORR_STAGING or the system temp dir, and inherited by its worker processes through the
    environment — never a predictable shared path another user could plant links in."""
    got = _private(os.environ.get(STAGING_ENV))
    if got is None:
        base = os.environ.get("DCORR_STAGING") or tempfile.gettempdir()
        os.makedirs(base, exist_ok=True)
        got = Path(tempfile.mkdtemp(prefix="dcorr-staging-", dir=base))
        os.environ[STAGING_ENV] = str(got)
        import atexit
        import shutil

        atexit.register(shutil.rmtree, got, True)  # the creating process removes it (workers end first)
    return got


def staging_root(url: str) -> Path:
    """The local folder a build into an object store works in (temp units, SfM, conversions): one
    per URL inside this process tree's private session folder."""
    d = _session() / hashlib.sha1(url.encode()).hexdigest()[:16]
    try:
        os.mkdir(d, 0o700)
    except FileExistsError:
        if not stat.S_ISDIR(os.lstat(d).st_mode):
            raise DatasetError(f"{d}: not a folder (the staging folder of {url})") from None
    return d


class Layout:
    """Names of one dataset root: relative names in its Store (both kinds of root), local Paths
    where a local root exists, and the local work folders (the root itself, or the staging folder
    of an object-store root)."""

    def __init__(self, root):
        self.store = Store(root)
        self.remote = self.store.remote
        self.url = self.store.root
        self.root = Path(self.store.root) if not self.remote else None

    @cached_property
    def work(self) -> Path:
        """Where local work happens: the root, or (an object store) this build's staging folder,
        made only when a writer asks for it."""
        return self.root if not self.remote else staging_root(self.url)

    def __eq__(self, other) -> bool:
        return isinstance(other, Layout) and other.url == self.url

    def _local(self, name: str) -> Path:
        if self.remote:
            raise DatasetError(f"{self.url}: {name} is not a local path (an object-store dataset)")
        return self.root / name

    dataset_json = property(lambda self: self._local(DATASET_JSON))
    shards = property(lambda self: self._local(SHARDS))
    manifests = property(lambda self: self._local(MANIFESTS))
    lock = property(lambda self: self._local(LOCK))
    tmp = property(lambda self: self.work / TMP)
    sources = property(lambda self: self.work / SOURCES)
    sfm = property(lambda self: self.work / SFM)

    def shard_rel(self, name: str) -> str:
        return f"{SHARDS}/{name}"

    def manifest_rel(self, name: str) -> str:
        """`name`: a unit or a manifest file name."""
        return f"{MANIFESTS}/{name if name.endswith('.parquet') else name + '.parquet'}"

    def shard_url(self, name: str, origin: str = "manifest") -> str:
        """The full path / URL of a shard a manifest names (checked to be a plain shard name)."""
        return self.store.path(self.shard_rel(check_shard_name(name, origin)))

    def shard(self, name: str) -> Path:
        return self.shards / name

    def manifest(self, unit: str) -> Path:
        return self.manifests / f"{unit}.parquet"

    def unit_tmp(self, unit: str, attempt: str = "") -> Path:
        return self.tmp / (f"{unit}~{attempt}" if attempt else unit)

    def shard_pattern(self, unit: str, attempt: str = "") -> str:
        """`manifests.tars.ShardSink` pattern of a unit's tars, inside its temp folder."""
        return str(self.unit_tmp(unit, attempt) / f"{unit}-%03d.tar")

    def unit_manifest_tmp(self, unit: str, attempt: str = "") -> Path:
        return self.unit_tmp(unit, attempt) / f"{unit}.parquet"

    def source_json(self, sid: str, what: str) -> Path:
        return self.sources / f"{sid}.{what}.json"

    def sfm_work(self, sid: str) -> Path:
        return self.sfm / sid

    def sfm_frames(self, sid: str) -> Path:
        return self.sfm / f"{sid}-frames"

    def shard_files_on_storage(self) -> list[str]:
        """Every tar name under shards/, committed or not (verify and resume compare it with the
        manifests; readers use `reader.Dataset.shards`, which lists committed ones only)."""
        return [n for n in self.store.list(SHARDS) if n.endswith(".tar")]

    def has_manifests(self) -> bool:
        return self.store.isdir(MANIFESTS)

    def is_dataset(self) -> bool:
        """dataset.json, or (a first build before it) a manifests/ folder holding only Parquet files
        and dcorr's temp files: a folder named manifests/ with anything else in it (a source tree's
        Python package) is not one."""
        if self.store.isfile(DATASET_JSON):
            return True
        return self.store.isdir(MANIFESTS) and all(n.endswith(".parquet") or (n.startswith(".") and n.endswith(".tmp"))
                                                   for n in self.store.list(MANIFESTS))

    def foreign(self) -> list[str]:
        """Entries of DIR that dcorr did not write (sorted)."""
        return [n for n in self.store.list() if n not in OWN]

    def check_own_entries(self) -> None:
        """dcorr's own entries must be what dcorr makes (a folder or a file), never a symlink: a
        planted `.lock` or `.tmp` link would send dcorr's writes elsewhere."""
        folder = self.work  # the dataset folder, or an object-store root's local staging folder
        if not folder.is_dir():
            return
        for name in OWN:
            try:
                mode = os.lstat(folder / name).st_mode
            except FileNotFoundError:
                continue
            if stat.S_ISLNK(mode):
                raise DatasetError(f"{folder / name} is a symlink: dcorr never writes through one (remove it)")

    def write_json(self, rel: str, doc) -> None:
        self.store.write_bytes(rel, json.dumps(doc, indent=2, sort_keys=True).encode())


def write_json(path: Path, doc) -> None:
    """Atomic: a reader sees the old file or the new one, never half of one; never through a link."""
    path = Path(path)
    tmp = path.with_name(f".{path.name}.tmp")
    not_special(str(path))
    with create_new(str(tmp)) as f:
        f.write(json.dumps(doc, indent=2, sort_keys=True).encode())
    os.replace(tmp, path)


__all__ = ["Layout", "write_json", "check_shard_name", "dataset_of_shard", "is_manifest_name"]
