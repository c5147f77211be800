"""Writing a work unit: samples → webdataset ShardWriter tars, rows → one Parquet manifest.

Atomicity: tars are written under DIR/.tmp/<unit>/ and renamed into DIR/shards/ when closed; the
manifest is renamed into DIR/manifests/ last, so its presence marks the unit done. A unit killed
half-way leaves no manifest and is redone on the next run, rewriting its shards byte-identically.
"""
from __future__ import annotations

import io
import json
import os
import shutil
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import webdataset as wds

from dcorr.manifests.schema import table

TAR_MTIME = 0  # fixed so the same input and seed give byte-identical tars; an int: a float mtime
# makes tarfile add a PAX header to every member, which doubles the cost of reading the shards


def npy_bytes(a: np.ndarray) -> bytes:
    buf = io.BytesIO()
    np.save(buf, np.ascontiguousarray(a), allow_pickle=False)
    return buf.getvalue()


def json_bytes(obj) -> bytes:
    return json.dumps(obj, sort_keys=True, separators=(",", ":")).encode()


def encode_sample(key: str, arrays: dict[str, np.ndarray], meta: dict) -> dict:
    assert "." not in key, "webdataset keys must not contain dots"
    sample = {"__key__": key}
    sample.update({f"{k}.npy": npy_bytes(v) for k, v in arrays.items()})
    sample["meta.json"] = json_bytes(meta)
    return sample


class UnitWriter:
    def __init__(self, out_dir: Path, unit: str, maxcount: int, maxsize: float):
        self.out, self.unit = Path(out_dir), unit
        self.tmp = self.out / ".tmp" / unit
        shutil.rmtree(self.tmp, ignore_errors=True)
        self.tmp.mkdir(parents=True)
        self.maxcount, self.maxsize = maxcount, maxsize
        self.sink: wds.ShardWriter | None = None
        self.closed_shards: list[str] = []

    @property
    def current_shard(self) -> str:
        return f"{self.unit}-{self.sink.shard - 1:03d}.tar" if self.sink else f"{self.unit}-000.tar"

    def write(self, sample: dict) -> str:
        """Write one encoded sample; returns the shard file name it landed in."""
        if self.sink is None:  # opened lazily: a unit with no ok pair writes no empty tar
            self.sink = wds.ShardWriter(str(self.tmp / f"{self.unit}-%03d.tar"), maxcount=self.maxcount,
                                        maxsize=self.maxsize, verbose=0, mtime=TAR_MTIME,
                                        post=lambda f: self.closed_shards.append(f))
        self.sink.write(sample)  # ShardWriter rolls to the next tar at maxcount / maxsize
        return self.current_shard

    def commit(self, rows: list[dict]) -> None:
        if self.sink is not None:
            self.sink.close()
        shards = self.out / "shards"
        shards.mkdir(exist_ok=True)
        for f in self.closed_shards:
            os.replace(f, shards / Path(f).name)
        manifests = self.out / "manifests"
        manifests.mkdir(exist_ok=True)
        tmp = self.tmp / f"{self.unit}.parquet"
        pq.write_table(table(rows), tmp)
        os.replace(tmp, manifests / f"{self.unit}.parquet")
        shutil.rmtree(self.tmp, ignore_errors=True)


def unit_done(out_dir: Path, unit: str) -> bool:
    return (Path(out_dir) / "manifests" / f"{unit}.parquet").exists()
