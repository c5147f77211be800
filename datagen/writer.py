"""Writing a work unit: samples → webdataset ShardWriter tars, rows → one Parquet manifest.

Atomicity: tars are written under DIR/.tmp/<unit>~<attempt>/ and renamed into DIR/shards/ when closed; the
manifest is renamed into DIR/manifests/ last, so its presence marks the unit done. A unit killed
half-way leaves no manifest and is redone on the next run, rewriting its shards byte-identically.
Names and paths come from `manifests.layout`, bytes from `manifests.codec`.
"""
from __future__ import annotations

import os
import shutil
import uuid
from pathlib import Path

import pyarrow.parquet as pq
import webdataset as wds

from dcorr.manifests.codec import TAR_MTIME, table
from dcorr.manifests.layout import Layout, shard_name


class UnitWriter:
    def __init__(self, out_dir: Path, unit: str, maxcount: int, maxsize: float):
        self.layout, self.unit = Layout(Path(out_dir)), unit
        self.attempt = f"{os.getpid()}-{uuid.uuid4().hex[:8]}"  # a retry never shares a temp folder
        self.tmp = self.layout.unit_tmp(unit, self.attempt)
        self.tmp.mkdir(parents=True)
        self.maxcount, self.maxsize = maxcount, maxsize
        self.sink: wds.ShardWriter | None = None
        self.closed_shards: list[str] = []

    @property
    def current_shard(self) -> str:
        return shard_name(self.unit, self.sink.shard - 1 if self.sink else 0)

    def write(self, sample: dict) -> str:
        """Write one encoded sample; returns the shard file name it landed in."""
        if self.sink is None:  # opened lazily: a unit with no ok pair writes no empty tar
            self.sink = wds.ShardWriter(self.layout.shard_pattern(self.unit, self.attempt), maxcount=self.maxcount,
                                        maxsize=self.maxsize, verbose=0, mtime=TAR_MTIME,
                                        post=lambda f: self.closed_shards.append(f))
        self.sink.write(sample)  # ShardWriter rolls to the next tar at maxcount / maxsize
        return self.current_shard

    def abort(self) -> None:
        """After a write failed (disk full): drop the open tar without a second error later. Its
        bytes stay in DIR/.tmp (invisible, cleared by the next run)."""
        sink, self.sink = self.sink, None
        if sink is None:
            return
        tar = getattr(getattr(sink, "tarstream", None), "tarstream", None)  # ShardWriter → TarWriter → TarFile
        try:
            sink.close()
        except Exception:  # noqa: BLE001 - the disk is full: closing fails the same way
            pass
        if tar is not None:  # mark closed so tarfile's finaliser does not try (and report) again
            tar.closed = True
            if hasattr(tar.fileobj, "closed"):
                tar.fileobj.closed = True

    def commit(self, rows: list[dict]) -> None:
        if self.sink is not None:
            self.sink.close()
        self.layout.shards.mkdir(exist_ok=True)
        for f in self.closed_shards:
            os.replace(f, self.layout.shard(Path(f).name))
        self.layout.manifests.mkdir(exist_ok=True)
        tmp = self.layout.unit_manifest_tmp(self.unit, self.attempt)
        pq.write_table(table(rows), tmp)
        os.replace(tmp, self.layout.manifest(self.unit))
        shutil.rmtree(self.tmp, ignore_errors=True)
