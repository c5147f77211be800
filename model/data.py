"""Shards → batched tensors: a WebDataset pipeline of generator stages.

shards (seeded resampling or a rank/worker split) → tar members (`manifests.reader.iter_tar`) →
decode (`manifests.codec.decode_sample`: contract members only, no pickle) → per-sample transform
(`transforms.Transform`) → seeded shuffle buffer → batches. A corrupt or truncated shard is skipped
with a warning naming it (and counted), or raised with strict=True; refused samples are counted.

When nothing usable comes out of a full pass over the shard list, the loader stops with one line
saying why (`LoaderStarved`), in resampled mode too, where it would otherwise wait forever.

Security: local shard paths are opened directly, never through webdataset's `gopen`; only shard
URLs typed on the command line (pipe:, http …) go there. Paths from a subset file are checked to
be local (`manifests.select.read_subset`). WDS_SECURE is not set: in webdataset 1.0.x it also
refuses every local path.
"""
from __future__ import annotations

import functools
import glob
import os
import random
import sys
import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
import webdataset as wds

from dcorr.manifests.codec import SampleError, decode_sample
from dcorr.manifests.layout import Layout, dataset_of_shard
from dcorr.manifests.reader import Dataset, ShardError, is_dataset, iter_tar, open_stream

from .transforms import PRETRAIN_ON, Transform


@dataclass(frozen=True)
class LoaderConf:
    shards: tuple[str, ...]  # dataset folders, paths, globs, brace patterns or (typed) pipe:/URLs
    mode: str = "pretrain"  # pretrain: M chosen correspondences; finetune / eval: N putatives + GT
    num_corr: int = 2000  # finetune / eval: N putatives per sample; 0 = as stored (batch 1)
    num_kept: int = 512  # pretrain: M correspondences at most per sample (never repeated)
    min_kept: int = 64  # pretrain: skip pairs with fewer chosen correspondences
    pretrain_on: str = "kept"  # pretrain: kept | gt | all (see transforms)
    batch: int = 32
    shuffle: int = 1000  # buffer size (0: no shuffling)
    seed: int = 0
    resampled: bool = True  # sample shards with replacement (DDP-safe with a fixed epoch length)
    epoch_batches: int = 1000  # batches per epoch per process when resampled
    workers: int = 0
    strict: bool = False
    virtual: int = 20  # virtual correspondences per side of the grid (20 × 20 = 400)
    subset: str | None = None  # a subset file (dcorr select / --select): read only its (shard, key) pairs

    def __post_init__(self):
        if self.pretrain_on not in PRETRAIN_ON:
            raise ValueError(f"--pretrain-on {self.pretrain_on!r}: one of {', '.join(PRETRAIN_ON)}")


class LoaderStarved(RuntimeError):
    """A full pass over the shards gave no usable sample; the message says why."""


def expand_shards(patterns) -> list[str]:
    """Command-line shard arguments → URLs. A dataset folder gives its shards; URL schemes and brace
    patterns (typed by the user) pass through webdataset's expansion."""
    urls: list[str] = []
    for p in patterns:
        if "{" in p or (":" in p.split("/")[0] and not os.path.exists(p)):
            urls += list(wds.shardlists.expand_urls(p))
        elif os.path.isdir(p):
            found = Dataset(p).shards() if is_dataset(p) else []
            urls += found or sorted(glob.glob(str(Layout(Path(p)).shards / "*.tar")) or glob.glob(os.path.join(p,
                                                                                                            "*.tar")))
        else:
            hits = sorted(glob.glob(p))
            if not hits:
                raise FileNotFoundError(f"no shards match {p!r}")
            urls += hits
    if not urls:
        raise FileNotFoundError(f"no shards in {list(patterns)}")
    return urls


class SkipCounter:
    """Shard-level handler: warn, name the shard, count, continue (or re-raise when strict)."""

    def __init__(self, strict: bool):
        self.strict, self.skipped = strict, []

    def __call__(self, exn: Exception) -> bool:
        if self.strict:
            raise exn
        self.skipped.append(f"{type(exn).__name__}: {exn}")
        warnings.warn(f"dcorr: skipping unreadable shard data ({exn})", stacklevel=2)
        return True


def _rank_world() -> tuple[int, int]:
    if torch.distributed.is_available() and torch.distributed.is_initialized():
        return torch.distributed.get_rank(), torch.distributed.get_world_size()
    return 0, 1


def _worker() -> tuple[int, int]:
    info = torch.utils.data.get_worker_info()
    return (info.id, info.num_workers) if info else (0, 1)


@functools.lru_cache(maxsize=64)
def _dataset(root: str) -> Dataset:
    return Dataset(root)  # manifests read once per process, not per epoch


def shard_weights(urls: list[str]) -> list[float] | None:
    """Per-shard draw weights for resampled reading: (pairs in the shard) × (its part's `weight` in a
    mixture's dataset.json), so every pair of a part is drawn at the part's rate. None: uniform
    (shards not in a dcorr dataset folder, or no weights other than 1)."""
    roots = [dataset_of_shard(u) for u in urls]
    if any(r is None for r in roots):
        return None
    if all(all(w == 1.0 for w in _dataset(str(r)).source_weights().values()) for r in set(roots)):
        return None  # plain dataset: keep the uniform draw
    return [_dataset(str(r)).shard_weights([u])[0] for r, u in zip(roots, urls, strict=True)]


def shard_stream(urls: list[str], conf: LoaderConf, epoch: int, weights: list[float] | None = None):
    """Yields {'url': …}. Resampled: an endless seeded draw per (seed, epoch, rank, worker).
    Otherwise each rank × worker takes a disjoint slice, shuffled with the seed."""
    rank, world = _rank_world()
    wid, nw = _worker()
    rng = random.Random(f"{conf.seed}:{epoch}:{rank}:{wid}")
    if conf.resampled:
        while True:
            yield {"url": rng.choices(urls, weights)[0] if weights else rng.choice(urls)}
    mine = urls[rank * nw + wid::world * nw]
    rng.shuffle(mine)
    for u in mine:
        yield {"url": u}


class Reader:
    """Shard URLs → usable transformed samples, with the counts that explain a starved loader."""

    def __init__(self, conf: LoaderConf, transform: Transform, handler: SkipCounter, n_urls: int, keys=None):
        self.conf, self.transform, self.handler, self.n_urls, self.keys = conf, transform, handler, n_urls, keys
        self.opened: set[str] = set()
        self.refused: dict[str, int] = {}
        self.read = self.usable = 0

    def _raw(self, src):
        typed = self.conf.subset is None  # subset paths are local by construction; CLI URLs may be typed
        for d in src:
            url = d["url"]
            try:
                with open_stream(url, typed) as f:
                    yield from iter_tar(f, url)
            except (ShardError, OSError) as e:
                if not self.handler(e if isinstance(e, ShardError) else ShardError(f"{url}: {e}")):
                    raise
            finally:
                self.opened.add(url)
            self._check_starved()

    def __call__(self, src):
        for raw in self._raw(src):
            if self.keys is not None and raw["__key__"] not in self.keys.get(raw.get("__url__"), ()):
                continue
            self.read += 1
            try:
                out = self.transform(decode_sample(raw))
            except SampleError as e:
                reason = str(e).split(": ", 1)[-1]
                self.refused[reason] = self.refused.get(reason, 0) + 1
                out = None
            if out is not None:
                self.usable += 1
                yield out

    def _check_starved(self) -> None:
        if self.usable == 0 and len(self.opened) >= self.n_urls:
            raise LoaderStarved(self.why())

    def why(self) -> str:
        """One line: why no sample was usable."""
        sk, n = self.transform.skips, self.read
        if n == 0:
            return f"no samples in {self.n_urls} shard(s) ({len(self.handler.skipped)} unreadable)"
        parts = []
        if sk.get("no_gt"):
            need = "finetune / eval need gt_err and a GT pose" if self.conf.mode != "pretrain" else \
                "--pretrain-on gt needs GT labels (gt_err / gt_reproj / gt_px)"
            parts.append(f"no GT labels in these shards: {need} ({sk['no_gt']} of {n} samples lack them)")
        for k, what in (("few_kept", "kept matches"), ("few_gt_inliers", "GT-true matches")):
            if sk.get(k):
                parts.append(f"{sk[k]} of {n} samples have < --min-kept {self.conf.min_kept} {what}")
        if self.refused:
            first = next(iter(self.refused))
            parts.append(f"{sum(self.refused.values())} samples refused ({first})")
        return "; ".join(parts) or f"{n} samples read, none usable"


def collate(batch: list[dict]) -> dict:
    out = {}
    for k in batch[0]:
        vals = [b[k] for b in batch]
        out[k] = torch.stack(vals) if isinstance(vals[0], torch.Tensor) else vals
    return out


def _trimmed(group: list[dict]) -> dict:
    m = min(s["corr"].shape[0] for s in group)
    return collate([{**s, "corr": s["corr"][:m], "index": s["index"][:m]} for s in group])


def bucket_batches(src, batch: int, cap: int, partial: bool):
    """Pretrain batching without repeats: sets of M (or more) form full batches; shorter ones wait in
    power-of-two size buckets and a batch is trimmed to its smallest set (random subsets: the
    transform drew them in random order)."""
    buckets: dict[int, list[dict]] = {}
    for s in src:
        n = s["corr"].shape[0]
        b = cap if (cap and n >= cap) else 1 << (n.bit_length() - 1)
        group = buckets.setdefault(b, [])
        group.append(s)
        if len(group) == batch:
            yield _trimmed(group)
            buckets[b] = []
    if partial:
        for group in buckets.values():
            if group:
                yield _trimmed(group)


def _urls_and_keys(conf: LoaderConf):
    if not conf.subset:
        return expand_shards(conf.shards), None
    from dcorr.manifests.select import read_subset

    keys = read_subset(conf.subset)
    if not keys:
        raise ValueError(f"{conf.subset}: the selection is empty")
    return sorted(keys), keys


def make_pipeline(conf: LoaderConf, epoch: int = 0, handler: SkipCounter | None = None,
                  transform: Transform | None = None) -> wds.DataPipeline:
    urls, keys = _urls_and_keys(conf)
    weights = shard_weights(urls) if conf.resampled else None
    rank, world = _rank_world()
    if not conf.resampled and len(urls) < world * max(conf.workers, 1):
        raise ValueError(f"{len(urls)} shard(s) for {world} rank(s) × {max(conf.workers, 1)} loader worker(s): "
                         "some would get no data and hang; use resampled shards or fewer workers/ranks")
    handler = handler or SkipCounter(conf.strict)
    transform = transform or Transform(conf, np.random.default_rng([conf.seed, epoch, rank]))
    reader = Reader(conf, transform, handler, len(urls), keys)
    stages = [lambda _=None: shard_stream(urls, conf, epoch, weights), reader]
    if conf.shuffle:
        stages.append(wds.shuffle(conf.shuffle, initial=min(conf.shuffle, 100),
                                  seed=(conf.seed * 1_000_003 + epoch * 101 + rank) & 0xFFFFFFFF))
    if conf.mode == "pretrain":
        stages.append(functools.partial(bucket_batches, batch=conf.batch, cap=conf.num_kept,
                                        partial=not conf.resampled))
    else:
        stages.append(wds.batched(conf.batch, collation_fn=collate, partial=not conf.resampled))
    pipe = wds.DataPipeline(*stages)
    if conf.resampled:
        pipe = pipe.with_epoch(max(1, conf.epoch_batches // max(conf.workers, 1)))
    pipe.dcorr_handler, pipe.dcorr_transform, pipe.dcorr_reader = handler, transform, reader
    return pipe


def make_loader(conf: LoaderConf, epoch: int = 0, pin_memory: bool = False):
    """A torch DataLoader over the pipeline (batching happens in the pipeline)."""
    pipe = make_pipeline(conf, epoch)
    if conf.workers == 0:
        return pipe
    return torch.utils.data.DataLoader(pipe, batch_size=None, num_workers=conf.workers, pin_memory=pin_memory,
                                       persistent_workers=False, multiprocessing_context="spawn"
                                       if sys.platform == "darwin" else None)
