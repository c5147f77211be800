"""Reading datasets: manifests (with column projection), shard lists, mixture weights, samples.

Every reader of dcorr data (loader, show, verify, stats, select, ablate) comes through here, so the
safety rules live in one place:
  - a path read from a file (subset, dataset.json, spec, posed JSON) is a local path, never `pipe:`
    or another URL scheme (`local_path`); only what a user types on the command line may be a URL;
  - tar members are iterated, never extracted: names with '/', '..', a leading dot, non-regular
    members (links, devices) and members over MAX_MEMBER bytes are refused as bad samples;
  - samples are decoded by `codec.decode_sample` (no pickle, checked headers).
"""
from __future__ import annotations

import json
import re
import tarfile
from concurrent.futures import ThreadPoolExecutor
from functools import cached_property
from pathlib import Path
from typing import Iterator

import pyarrow as pa
import pyarrow.dataset as pads
import pyarrow.parquet as pq

from . import codec
from .layout import COMPACT_PREFIX, KEY_RE, SHARDS, DatasetError, Layout, source_of_shard
from .schema import MANIFEST_SCHEMA

MAX_MEMBER = 64 << 20  # bytes; a 2000-match corr.npy is 32 KB
# Unit manifests are ~8 KB: per-file overhead, not bytes, dominates. Plain per-file reads on a few
# threads beat a pyarrow.dataset scan over 20 000 fragments (7.6 s / 0.6 GB against 10.9 s / 2 GB).
READ_THREADS = 4
_SCHEME = re.compile(r"^[A-Za-z][A-Za-z0-9+.-]+:")


class ShardError(OSError):
    """A tar that cannot be read to the end (truncated, not a tar)."""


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


def _member_key(m: tarfile.TarInfo) -> tuple[str, str] | str:
    """(key, suffix) of a well-formed member, else the reason it is refused."""
    name = m.name
    if not m.isreg():
        return "not a regular file"
    if "/" in name or "\\" in name or name.startswith("."):
        return "path separators or a leading dot in the name (members are plain KEY.MEMBER names)"
    key, dot, suffix = name.partition(".")
    if not dot or not KEY_RE.match(key):
        return "not KEY.MEMBER"
    if m.size > MAX_MEMBER:
        return f"{m.size} bytes (limit {MAX_MEMBER})"
    return key, suffix


def iter_tar(fileobj, url: str) -> Iterator[dict]:
    """Raw samples {'__key__', '__url__', suffix: bytes} of one tar stream, members grouped by key as
    webdataset does. Refused members come out as samples with '__bad__' (decode_sample rejects them).
    Raises ShardError when the stream ends early or is not a tar."""
    cur: dict | None = None
    try:
        with tarfile.open(fileobj=fileobj, mode="r|*") as tf:
            for m in tf:
                got = _member_key(m)
                if isinstance(got, str):
                    if cur:
                        yield cur
                    cur = None
                    yield _bad(m.name, url, got)
                    continue
                key, suffix = got
                if cur is None or cur["__key__"] != key:
                    if cur:
                        yield cur
                    cur = {"__key__": key, "__url__": url}
                cur[suffix] = tf.extractfile(m).read()
    except (tarfile.TarError, EOFError, OSError) as e:
        raise ShardError(f"{url}: unreadable tar ({type(e).__name__}: {e})") from None
    if cur:
        yield cur


def open_stream(url: str, typed: bool):
    """A shard's byte stream. Local paths are opened directly; only a command-line (typed) URL goes
    through webdataset's gopen (pipe:, http, s3 …)."""
    if typed and _SCHEME.match(url):
        import webdataset as wds

        return wds.gopen(url, "rb")
    return open(url, "rb")


def read_tar(path: str | Path) -> Iterator[dict]:
    with open(path, "rb") as f:
        yield from iter_tar(f, str(path))


class Dataset:
    """One dataset folder: `open_dataset(DIR)`."""

    def __init__(self, root: str | Path):
        self.layout = Layout(Path(root))
        self.root = self.layout.root
        if not self.root.is_dir():
            raise DatasetError(f"{root}: no such folder")
        if not self.layout.is_dataset() and not self.layout.manifests.is_dir():
            raise DatasetError(f"{root}: not a dcorr dataset (no dataset.json or manifests/)")

    @cached_property
    def doc(self) -> dict:
        """dataset.json ({} while a first build has not written it)."""
        p = self.layout.dataset_json
        if not p.is_file():
            return {}
        try:
            doc = json.loads(p.read_text())
        except (ValueError, UnicodeDecodeError) as e:
            raise DatasetError(f"{p}: not valid JSON ({e})") from None
        if not isinstance(doc, dict):
            raise DatasetError(f"{p}: not a JSON object")
        return doc

    def source_weights(self) -> dict[str, float]:
        w = self.doc.get("source_weights") or {}
        if not isinstance(w, dict) or not all(isinstance(v, (int, float)) and v >= 0 for v in w.values()):
            raise DatasetError(f"{self.layout.dataset_json}: source_weights must map source ids to numbers ≥ 0")
        return {str(k): float(v) for k, v in w.items()}

    def _compacted(self) -> tuple[list[Path], set[str]]:
        files, units = [], set()
        for p in sorted(self.layout.manifests.glob(f"{COMPACT_PREFIX}*.parquet")):
            meta = pq.read_schema(p).metadata or {}
            units |= set(json.loads(meta.get(b"dcorr_units", b"[]")))
            files.append(p)
        return files, units

    def manifest_files(self) -> list[Path]:
        """Compacted files plus the unit files they do not cover (a crash between writing a compacted
        file and deleting its units leaves both; the units' own files are then ignored)."""
        if not self.layout.manifests.is_dir():
            return []
        files, covered = self._compacted()
        for p in sorted(self.layout.manifests.glob("*.parquet")):
            if not p.name.startswith(COMPACT_PREFIX) and p.stem not in covered:
                files.append(p)
        return files

    def done_units(self) -> set[str]:
        """Units with a committed manifest (their own file, or listed in a compacted one)."""
        if not self.layout.manifests.is_dir():
            return set()
        _, covered = self._compacted()
        own = {p.stem for p in self.layout.manifests.glob("*.parquet") if not p.name.startswith(COMPACT_PREFIX)}
        return covered | own

    def manifests(self, columns: list[str] | None = None, filter=None, filter_on: list[str] | None = None) -> pa.Table:
        """All rows (or the given columns / rows matching a pyarrow.dataset `filter`, which reads the
        columns `filter_on`: all when not given), one chunk per column. Older manifests lacking a
        column read it as null."""
        files = self.manifest_files()
        if not files:
            raise DatasetError(f"no manifests yet in {self.root}: the build has not committed a unit")
        if columns is None or (filter is not None and filter_on is None):
            names = list(MANIFEST_SCHEMA.names)
        else:
            names = list(dict.fromkeys([*columns, *(filter_on or [])]))
        unknown = [n for n in names if n not in MANIFEST_SCHEMA.names]
        if unknown:
            raise DatasetError(f"{self.root}: not manifest columns: {', '.join(unknown)}")
        try:
            schema = pa.schema([MANIFEST_SCHEMA.field(n) for n in names])
            with ThreadPoolExecutor(min(READ_THREADS, len(files))) as ex:
                parts = list(ex.map(lambda f: _read_manifest(f, names, schema), files))
            tab = pa.concat_tables(parts).combine_chunks()
            if filter is not None:
                tab = tab.filter(filter)
            return tab if columns is None else tab.select(columns)
        except (pa.ArrowInvalid, pa.ArrowTypeError, pa.ArrowNotImplementedError, OSError) as e:
            msg = str(e).strip().splitlines()[0][:300]
            why = f"a manifest does not match dcorr's schema or is unreadable ({msg})"
            raise DatasetError(f"{self.root}: {why}") from None

    def shards(self) -> list[str]:
        return [str(p) for p in self.layout.shard_files()]

    def shard_counts(self) -> dict[str, int]:
        """Shard file name → ok pairs in it."""
        t = self.manifests(["shard"], filter=pads.field("status") == "ok", filter_on=["status"])
        counts: dict[str, int] = {}
        for name in t["shard"].to_pylist():
            counts[name] = counts.get(name, 0) + 1
        return counts

    def shard_weights(self, urls: list[str]) -> list[float]:
        """Draw weight of each of `urls` (shards of this dataset): ok pairs × its part's weight."""
        sw, counts = self.source_weights(), self.shard_counts()
        return [sw.get(source_of_shard(Path(u).name) or "", 1.0) * counts.get(Path(u).name, 0) for u in urls]

    def sample(self, key: str) -> dict:
        """One decoded sample by pair key (KeyError with the reason when there is none)."""
        t = self.manifests(["pair_key", "shard", "status"], filter=pads.field("pair_key") == key,
                           filter_on=[]).to_pylist()
        if not t:
            raise KeyError(f"{key}: not in {self.layout.manifests}")
        if t[0]["status"] != "ok":
            raise KeyError(f"{key}: status {t[0]['status']} (no sample was written)")
        path = self.layout.shard(t[0]["shard"])
        if not path.is_file():
            raise KeyError(f"{key}: shard {t[0]['shard']} is missing from {self.layout.shards}")
        for raw in read_tar(path):
            if raw["__key__"] == key:
                return codec.decode_sample(raw)
        raise KeyError(f"{key}: not found in {path}")


def _read_manifest(path: Path, names: list[str], schema: pa.Schema) -> pa.Table:
    """`names` of one manifest file as `schema` (the manifest schema's fields; missing columns →
    nulls). The common case, a file written by this version, costs one read and one compare."""
    t = pq.ParquetFile(path).read(columns=names, use_threads=False)  # absent names are left out
    if t.schema.names != names:  # an older manifest lacks a column
        for n in names:
            if n not in t.schema.names:
                t = t.append_column(schema.field(n), pa.nulls(len(t), schema.field(n).type))
        t = t.select(names)
    return t if t.schema.equals(schema) else t.cast(schema)


def open_dataset(root: str | Path) -> Dataset:
    return Dataset(root)


def is_dataset(root: str | Path) -> bool:
    return Layout(Path(root)).is_dataset() or Layout(Path(root)).manifests.is_dir()


def summary_doc(root: str | Path, config: dict, seed: int, weights: dict, complete: bool, **extra) -> dict:
    """The dataset.json document: versions, config, seed, counts by status, shard list, weights."""
    import pyarrow.compute as pc

    from .schema import SCHEMA_VERSION, dcorr_version

    lay = Layout(Path(root))
    counts: dict[str, int] = {}
    n_units = 0
    if lay.manifests.is_dir():
        ds = Dataset(root)
        try:
            vc = pc.value_counts(ds.manifests(["status"])["status"]).to_pylist()
            counts = {d["values"]: d["counts"] for d in sorted(vc, key=lambda d: d["values"])}
            n_units = len(ds.done_units())
        except DatasetError:
            pass
    return {"schema_version": SCHEMA_VERSION, "dcorr_version": dcorr_version(), "seed": seed,
            "source_weights": weights or {}, "config": config, "complete": complete, "units_done": n_units,
            "pairs_attempted": sum(counts.values()), "pairs_ok": counts.get("ok", 0), "status_counts": counts,
            SHARDS: [p.name for p in lay.shard_files()], **extra}
