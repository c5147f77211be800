"""Reading datasets: manifests (with column projection; `read_manifests(DIR)` is the public snapshot
reader), shard lists, mixture weights, samples.

Every reader of dcorr data (loader, show, verify, stats, select, ablate, card) comes through here,
so the rules live in one place:
  - the manifest is the commit: readers find shards through committed manifests only, never by
    listing shards/ (a shard without its manifest is a unit being written, or a crash's leftover);
  - a listing of manifests is a consistent snapshot, retried while a compaction moves rows between
    files (no row is missed or seen twice);
  - a shard name in a manifest is a plain `<unit>-NNN.tar` inside DIR/shards (`layout.check_shard_name`);
  - a path read from a file (subset, dataset.json, spec, posed JSON) is a local path, never `pipe:`
    or another scheme (`local_path`), or an object-store URL under the dataset's own root;
  - shards are opened as regular files only (`store.open_regular`: no FIFO blocks a reader) or
    streamed from an object store through fsspec; only what a user types may go to webdataset's gopen;
  - tar members are iterated, never extracted: names with '/', '..', a leading dot, non-regular
    members (links, devices) and members over MAX_MEMBER bytes are refused as bad samples;
  - samples are decoded by `codec.decode_sample` (no pickle, checked headers and values).
"""
from __future__ import annotations

import json
import math
import re
from concurrent.futures import ThreadPoolExecutor
from functools import cached_property
from pathlib import Path
from typing import Iterator

import pyarrow as pa
import pyarrow.parquet as pq

from . import codec, tars
from .errors import DatasetError, ShardError
from .layout import (BROKEN_PREFIX, COMPACT_RE, DATASET_JSON, MANIFESTS, SHARDS, Layout, check_shard_name,
                     is_manifest_name, source_of_shard)
from .schema import MANIFEST_SCHEMA
from .store import is_url, parse_json

MAX_MEMBER = 64 << 20  # bytes; a 2000-match corr.npy is 32 KB
# Unit manifests are ~8 KB: per-file overhead, not bytes, dominates. Plain per-file reads on a few
# threads beat a pyarrow.dataset scan over 20 000 fragments (7.6 s / 0.6 GB against 10.9 s / 2 GB).
READ_THREADS = 4
SNAPSHOT_TRIES = 8
_SCHEME = re.compile(r"^[A-Za-z][A-Za-z0-9+.-]+:")


def local_path(path: str, origin: str, what: str = "path") -> str:
    """A path read from a file must be local: refuse `pipe:…`, `http://…` and any other scheme,
    with one line naming the file and the entry."""
    if not isinstance(path, str) or not path:
        raise DatasetError(f"{origin}: {what} {path!r} is not a path")
    if _SCHEME.match(path):
        raise DatasetError(f"{origin}: {what} {path!r} is not a local path (schemes such as pipe: or URLs are only "
                           "accepted when typed on the command line)")
    return path


def _bad(name: str, url: str, why: str) -> dict:
    return {"__key__": f"<member {name!r}>", "__url__": url, "__bad__": why}


def _member_key(name: str, regular: bool, size: int) -> tuple[str, str] | str:
    """(key, suffix) of a well-formed member, else the reason it is refused."""
    if not regular:
        return "not a regular file"
    if "/" in name or "\\" in name or name.startswith("."):
        return "path separators or a leading dot in the name (members are plain KEY.MEMBER names)"
    key, dot, suffix = name.partition(".")
    if not dot or not codec.KEY_RE.match(key):
        return "not KEY.MEMBER"
    if size > MAX_MEMBER:
        return f"{size} bytes (limit {MAX_MEMBER})"
    return key, suffix


def iter_tar(fileobj, url: str) -> Iterator[dict]:
    """Raw samples {'__key__', '__url__', suffix: bytes} of one tar stream, members grouped by key as
    webdataset does. Refused members come out as samples with '__bad__' (decode_sample rejects them).
    Raises ShardError when the stream ends early or is not a tar."""
    cur: dict | None = None
    try:
        for name, regular, size, data in tars.members(fileobj, MAX_MEMBER):
            got = _member_key(name, regular, size)
            if isinstance(got, str):
                if cur:
                    yield cur
                cur = None
                yield _bad(name, url, got)
                continue
            key, suffix = got
            if cur is None or cur["__key__"] != key:
                if cur:
                    yield cur
                cur = {"__key__": key, "__url__": url}
            cur[suffix] = data
    except GeneratorExit:  # a reader dropped mid-shard (even at interpreter exit): matched first, so the
        raise  # tuple below, whose names may already be cleared at exit, is never evaluated for it
    except (tars.TarFormatError, EOFError, OSError, ValueError) as e:  # ValueError: a bad PAX record
        raise ShardError(f"{url}: unreadable tar ({type(e).__name__}: {e})") from None
    if cur:
        yield cur


def open_shard(url: str, typed: bool = False):
    """A shard's byte stream. Local paths: regular files only. Object-store URLs (s3://, gs://):
    fsspec. Any other scheme (pipe:, http) only when the user typed it on the command line."""
    from .store import Store, open_regular

    try:
        if is_url(url):
            root, _, name = url.rpartition("/")
            return Store(root).open(name)
        if _SCHEME.match(url):
            if not typed:
                raise ShardError(f"{url}: not a local path or an object-store URL (refused)")
            import webdataset as wds

            return wds.gopen(url, "rb")
        return open_regular(url)
    except DatasetError as e:
        raise ShardError(str(e)) from None
    except OSError as e:
        raise ShardError(f"{url}: {e.strerror or e}") from None


def read_tar(path: str | Path) -> Iterator[dict]:
    with open_shard(str(path)) as f:
        yield from iter_tar(f, str(path))


class Dataset:
    """One dataset root (a folder or an object-store URL): `open_dataset(DIR)`."""

    def __init__(self, root: str | Path):
        self.layout = Layout(root)
        self.store = self.layout.store
        self.root = self.layout.root if not self.layout.remote else self.layout.url
        if not self.layout.remote and not self.layout.root.is_dir():
            raise DatasetError(f"{root}: no such folder")
        if not self.layout.is_dataset():
            raise DatasetError(f"{root}: not a dcorr dataset (no dataset.json or manifests/)")

    @cached_property
    def doc(self) -> dict:
        """dataset.json ({} while a first build has not written it)."""
        where = self.store.path(DATASET_JSON)
        if not self.store.isfile(DATASET_JSON):
            if self.store.exists(DATASET_JSON):  # a FIFO, a folder, a dangling link: not "not finished"
                raise DatasetError(f"{where}: not a regular file (a FIFO, a folder or a link): not written by dcorr")
            return {}
        doc = parse_json(self.store.read_bytes(DATASET_JSON, 64 << 20), where)
        if not isinstance(doc, dict):
            raise DatasetError(f"{where}: not a JSON object")
        return doc

    @property
    def complete(self) -> bool:
        return bool(self.doc.get("complete"))

    def source_weights(self) -> dict[str, float]:
        w = self.doc.get("source_weights") or {}
        ok = isinstance(w, dict) and all(isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)
                                         and v >= 0 for v in w.values())
        if not ok:
            raise DatasetError(f"{self.store.path(DATASET_JSON)}: source_weights must map source ids to finite "
                               "numbers ≥ 0")
        return {str(k): float(v) for k, v in w.items()}

    # --- the committed manifests, as a consistent snapshot -----------------------------------------
    def _covered(self, name: str) -> list[str]:
        """The units a compacted file lists (its key-value metadata)."""
        with self.store.open(self.layout.manifest_rel(name)) as f:
            meta = pq.read_schema(f).metadata or {}
        units = json.loads(meta.get(b"dcorr_units", b"[]"))
        if not isinstance(units, list):
            raise DatasetError(f"{self.store.path(MANIFESTS, name)}: dcorr_units is not a list")
        return units

    def listing(self) -> tuple[list[str], list[str], set[str]]:
        """(compacted file names, unit file names they do not cover, covered units). A crash between
        writing a compacted file and deleting its units leaves both; the units' own files are then
        ignored. Names that are not dcorr's (compact-abc.parquet, .tmp files) are ignored."""
        names = [n for n in self.store.list(MANIFESTS) if is_manifest_name(n)]
        covered: set[str] = set()
        compacted = []
        for n in sorted((n for n in names if COMPACT_RE.match(n)), reverse=True):  # newest first
            units = set(self._covered(n))
            if units and units <= covered:  # merged into a newer compacted file (a crash before its removal)
                continue
            compacted.append(n)
            covered |= units
        compacted.sort()
        units = [n for n in names if not COMPACT_RE.match(n) and n[:-len(".parquet")] not in covered]
        return compacted, units, covered

    def manifest_files(self) -> list[str]:
        compacted, units, _ = self.listing()
        return compacted + units

    def done_units(self) -> set[str]:
        """Units with a committed manifest (their own file, or listed in a compacted one)."""
        _, units, covered = self.listing()
        return covered | {n[:-len(".parquet")] for n in units}

    def complete_units(self, expected: dict[str, set[str]] | None = None) -> set[str]:
        """Units a resume may skip, decided by the manifest rows *and* the shards: committed, with a
        row for every pair the plan gives the unit (`expected`: unit → pair keys; a valid but empty
        or short manifest is not a finished unit), and every ok row's shard on storage, listed after
        the manifests (a dead build's writer — a Ray worker outliving its driver — may commit a unit
        after a resume removed its shard as uncommitted). No readable manifest: nothing is done."""
        if not self.manifest_files():
            return set()
        done = self.done_units()
        t = self.manifests(["unit", "pair_key", "shard", "status"])
        on_storage = set(self.layout.shard_files_on_storage())
        keys: dict[str, set[str]] = {}
        gone = set()
        for u, k, sh, st in zip(*(t[c].to_pylist() for c in ("unit", "pair_key", "shard", "status")), strict=True):
            keys.setdefault(u, set()).add(k)
            if st == "ok" and sh not in on_storage:
                gone.add(u)
        done = {u for u in done - gone if keys.get(u)}  # a committed unit has a row for each of its pairs
        if expected is not None:
            done = {u for u in done if u not in expected or expected[u] <= keys[u]}
        return done

    def uncompacted(self) -> int:
        return len(self.listing()[1])

    def manifests(self, columns: list[str] | None = None, filter=None, filter_on: list[str] | None = None) -> pa.Table:
        """All rows (or the given columns / rows matching a pyarrow.dataset `filter`, which reads the
        columns `filter_on`: all when not given), one chunk per column. Older manifests lacking a
        column read it as null. Consistent while a compaction runs (retried)."""
        if columns is None or (filter is not None and filter_on is None):
            names = list(MANIFEST_SCHEMA.names)
        else:
            names = list(dict.fromkeys([*columns, *(filter_on or [])]))
        unknown = [n for n in names if n not in MANIFEST_SCHEMA.names]
        if unknown:
            raise DatasetError(f"{self.root}: not manifest columns: {', '.join(unknown)}")
        tab = first_rows(self._snapshot(list(dict.fromkeys(["pair_key", *names]))))
        if filter is not None:
            tab = tab.filter(filter)
        return tab.select(names if columns is None else columns)

    def _snapshot(self, names: list[str]) -> pa.Table:
        schema = pa.schema([MANIFEST_SCHEMA.field(n) for n in names])
        for _ in range(SNAPSHOT_TRIES):
            try:
                compacted, units, _ = self.listing()
                files = compacted + units
                if not files:
                    raise DatasetError(f"no manifests yet in {self.root}: the build has not committed a unit")
                with ThreadPoolExecutor(min(READ_THREADS, len(files))) as ex:
                    parts = list(ex.map(lambda f: self.read_file(f, names, schema), files))
                if [n for n in self.store.list(MANIFESTS) if COMPACT_RE.match(n)] == compacted:
                    return pa.concat_tables(parts).combine_chunks()
            except FileNotFoundError:  # a compaction deleted a unit file between listing and reading
                continue
        raise DatasetError(f"{self.root}: the manifests kept changing while being read (a compaction or a "
                           "build running?); try again")

    def read_file(self, name: str, names: list[str] | None = None, schema: pa.Schema | None = None) -> pa.Table:
        """One manifest file (`names` of it, all by default) as the manifest schema; DatasetError
        naming the file when it cannot be read."""
        names = names or list(MANIFEST_SCHEMA.names)
        schema = schema or pa.schema([MANIFEST_SCHEMA.field(n) for n in names])
        try:
            with self.store.open(self.layout.manifest_rel(name)) as f:
                return _read_manifest(f, names, schema)
        except FileNotFoundError:
            raise
        except (pa.ArrowInvalid, pa.ArrowTypeError, pa.ArrowNotImplementedError, OSError) as e:
            msg = str(e).strip().splitlines()[0][:300] if str(e).strip() else type(e).__name__
            raise DatasetError(f"{self.store.path(MANIFESTS, name)}: a manifest does not match dcorr's schema or "
                               f"is unreadable ({msg})") from None

    def broken_manifests(self) -> list[tuple[str, str]]:
        """(file name, why) for every committed manifest that cannot be read in full (resume moves
        them aside and redoes their units)."""
        out = []
        names = [n for n in self.store.list(MANIFESTS) if is_manifest_name(n)]
        for n in names:
            try:
                if COMPACT_RE.match(n):
                    self._covered(n)
                self.read_file(n)
            except (DatasetError, ValueError, OSError) as e:
                out.append((n, str(e).split(": ", 1)[-1][:200]))
        return out

    def move_aside(self, name: str) -> str:
        new = f"{BROKEN_PREFIX}{name}"
        self.store.rename(self.layout.manifest_rel(name), f"{MANIFESTS}/{new}")
        return new

    # --- shards ---------------------------------------------------------------------------------------
    def shard_names(self) -> list[str]:
        """Committed shards: the names the manifests give to ok rows (checked), sorted."""
        t = self.manifests(["shard", "status"])
        names = {n for n, s in zip(t["shard"].to_pylist(), t["status"].to_pylist(), strict=True) if s == "ok"}
        return sorted(check_shard_name(n, f"{self.store.path(MANIFESTS)}") for n in names)

    def shards(self) -> list[str]:
        """Paths / URLs of the committed shards."""
        return [self.layout.shard_url(n) for n in self.shard_names()]

    def uncommitted_shards(self) -> list[str]:
        """Tars under shards/ that no committed manifest names (a unit being written, or left by a
        crash: a resumed build removes them; verify reports them)."""
        committed = set(self.shard_names()) if self.manifest_files() else set()
        return [n for n in self.layout.shard_files_on_storage() if n not in committed]

    def shard_counts(self) -> dict[str, int]:
        """Shard file name → ok pairs in it."""
        t = self.manifests(["shard", "status"])
        counts: dict[str, int] = {}
        for name, status in zip(t["shard"].to_pylist(), t["status"].to_pylist(), strict=True):
            if status == "ok":
                counts[name] = counts.get(name, 0) + 1
        return counts

    def shard_weights(self, urls: list[str]) -> list[float]:
        """Draw weight of each of `urls` (shards of this dataset): ok pairs × its part's weight."""
        sw, counts = self.source_weights(), self.shard_counts()
        name = lambda u: str(u).replace("\\", "/").rsplit("/", 1)[-1]  # noqa: E731
        return [sw.get(source_of_shard(name(u)) or "", 1.0) * counts.get(name(u), 0) for u in urls]

    def sample(self, key: str) -> dict:
        """One decoded sample by pair key (DatasetError with the reason when there is none)."""
        import pyarrow.dataset as pads

        t = self.manifests(["pair_key", "shard", "status"], filter=pads.field("pair_key") == key,
                           filter_on=[]).to_pylist()
        if not t:
            raise DatasetError(f"{key}: not in {self.store.path(MANIFESTS)}")
        if t[0]["status"] != "ok":
            raise DatasetError(f"{key}: status {t[0]['status']} (no sample was written)")
        name = check_shard_name(t[0]["shard"], f"{self.store.path(MANIFESTS)} row {key}")
        if not self.store.isfile(self.layout.shard_rel(name)):
            raise DatasetError(f"{key}: shard {name} is missing from {self.store.path(SHARDS)}")
        url = self.layout.shard_url(name)
        try:
            for raw in read_tar(url):
                if raw["__key__"] == key:
                    return codec.decode_sample(raw)
        except ShardError as e:
            raise DatasetError(f"{key}: {e} (the sample is not readable)") from None
        raise DatasetError(f"{key}: not found in {url}")


def _read_manifest(f, names: list[str], schema: pa.Schema) -> pa.Table:
    """`names` of one manifest file as `schema` (the manifest schema's fields; missing columns →
    nulls). The common case, a file written by this version, costs one read and one compare."""
    t = pq.ParquetFile(f).read(columns=names, use_threads=False)  # absent names are left out
    if t.schema.names != names:  # an older manifest lacks a column
        for n in names:
            if n not in t.schema.names:
                t = t.append_column(schema.field(n), pa.nulls(len(t), schema.field(n).type))
        t = t.select(names)
    return t if t.schema.equals(schema) else t.cast(schema)


def first_rows(tab: pa.Table) -> pa.Table:
    """Each pair key's first row only: a key is one pair of a dataset, and a duplicated row (a copied
    manifest, a hand-edited file) is counted once by every reader (`verify` reports it)."""
    import numpy as np
    import pyarrow.compute as pc

    keys = tab["pair_key"]
    if len(pc.unique(keys)) == len(keys):
        return tab
    _, first = np.unique(keys.to_numpy(zero_copy_only=False).astype(str), return_index=True)
    return tab.take(pa.array(np.sort(first)))


def duplicate_keys(root: str | Path) -> list[str]:
    """Pair keys with more than one manifest row (a `verify` problem)."""
    import pyarrow.compute as pc

    keys = Dataset(root)._snapshot(["pair_key"])["pair_key"]
    vc = pc.value_counts(keys).to_pylist()
    return sorted(d["values"] for d in vc if d["counts"] > 1)


def read_manifests(root: str | Path, columns: list[str] | None = None, filter=None) -> pa.Table:
    """The manifests of a dataset as one table — the way to query them while a build runs. Plain
    globs over manifests/*.parquet are safe on finished datasets only: a running build's compaction
    deletes unit files mid-query (FileNotFoundError) and, between writing a compacted file and
    deleting the units it covers, a glob sees those rows twice; over shards/*.tar a glob also sees
    tars not yet committed. This reads the committed files as a consistent snapshot (retried while
    a compaction moves rows), each unit's rows once. `filter`: a pyarrow.dataset expression."""
    return Dataset(root).manifests(columns, filter=filter)


def open_dataset(root: str | Path) -> Dataset:
    return Dataset(root)


def is_dataset(root: str | Path) -> bool:
    try:
        return Layout(root).is_dataset()
    except DatasetError:
        return False


def summary_doc(root: str | Path, config: dict, seed: int, weights: dict, complete: bool, **extra) -> dict:
    """The dataset.json document: versions, config, seed, counts by status, committed shards, weights."""
    import pyarrow.compute as pc

    from .schema import SCHEMA_VERSION, dcorr_version

    counts: dict[str, int] = {}
    n_units, shards = 0, []
    if Layout(root).store.isdir(MANIFESTS):
        ds = Dataset(root)
        try:
            vc = pc.value_counts(ds.manifests(["status"])["status"]).to_pylist()
            counts = {d["values"]: d["counts"] for d in sorted(vc, key=lambda d: d["values"])}
            n_units, shards = len(ds.done_units()), ds.shard_names()
        except DatasetError:
            pass
    return {"schema_version": SCHEMA_VERSION, "dcorr_version": dcorr_version(), "seed": seed,
            "source_weights": weights or {}, "config": config, "complete": complete, "units_done": n_units,
            "pairs_attempted": sum(counts.values()), "pairs_ok": counts.get("ok", 0), "status_counts": counts,
            SHARDS: shards, **extra}
