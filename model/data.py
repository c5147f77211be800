"""Shards → batched tensors: one iterable the DataLoader's workers each run.

shards (seeded resampling or a rank/worker split) → tar members (`manifests.reader.iter_tar`) →
decode (`manifests.codec.decode_sample`: contract members only, no pickle, finite values) →
per-sample transform (`transforms.Transform`) → seeded shuffle buffer → batches.

Everything random is created *inside* each worker's iteration from (seed, epoch, rank, worker id):
workers never repeat each other's batches, and a fixed seed still gives the same overall stream.
In resampled mode every rank yields exactly `epoch_batches` batches an epoch, split over its
workers (the first `epoch_batches % workers` workers take one more), so any worker count works.
A persistent DataLoader runs every epoch: each worker's iterable counts its own epochs.

A corrupt or truncated shard is skipped with a warning naming it (and counted), or raised with
strict=True; refused samples are counted by reason, and every batch carries its worker's running
counts (`_counts`) so the trainer can report them at the end. When nothing usable comes out of a
full pass over the shard list the loader stops with one line saying why (`LoaderStarved`).

Security: local shard paths are opened by `manifests.reader.open_shard` (regular files only, no
symlinks followed into FIFOs); object-store URLs (s3://, gs://) stream through fsspec; only shard
URLs typed on the command line reach webdataset's gopen (pipe:, http). Paths from a subset file are
checked to be inside their dataset (`manifests.select.read_subset`).
"""
from __future__ import annotations

import functools
import glob
import itertools
import os
import random
import sys
import warnings

import numpy as np
import torch

from dcorr.manifests.codec import decode_sample
from dcorr.manifests.errors import DcorrError, SampleError, ShardError
from dcorr.manifests.layout import dataset_of_shard
from dcorr.manifests.prefetch import shard_files
from dcorr.manifests.reader import Dataset, is_dataset, iter_tar

from .conf import LoaderConf
from .transforms import Transform


class LoaderStarved(DcorrError):
    """A full pass over the shards gave no usable sample; the message says why."""


def expand_shards(patterns) -> list[str]:
    """Command-line shard arguments → URLs. A dataset folder (or URL) gives its committed shards;
    URL schemes and brace patterns (typed by the user) pass through webdataset's expansion."""
    import webdataset as wds

    from dcorr.manifests.store import is_url

    urls: list[str] = []
    for p in patterns:
        if is_dataset(p):
            urls += Dataset(p).shards()
        elif "{" in p and not is_url(p) and ":" not in p.split("/")[0]:  # a local brace pattern: as a glob is
            hits = [u for u in wds.shardlists.expand_urls(p) if os.path.isfile(u)]
            if not hits:
                raise DcorrError(f"no shards match {p!r}")
            urls += _committed(hits)  # only existing, committed tars (a missing or uncommitted one is never read)
        elif "{" in p or (":" in p.split("/")[0] and not os.path.exists(p)):
            urls += list(wds.shardlists.expand_urls(p))
        elif os.path.isdir(p):
            urls += _committed(sorted(glob.glob(os.path.join(p, "*.tar"))))
        else:
            hits = sorted(glob.glob(p))
            if not hits:
                raise DcorrError(f"no shards match {p!r}")
            urls += _committed(hits)
    if not urls:
        raise DcorrError(f"no shards in {list(patterns)}")
    _check_backends(urls)
    return urls


def _check_backends(urls: list[str]) -> None:
    """An object-store URL needs its fsspec backend and a store that answers: say which extra to
    install, or why the store cannot be read, now, not after a pass of 'unreadable shards'."""
    from dcorr.manifests.store import Store, is_url

    for scheme in sorted({u.split("://", 1)[0] for u in urls if is_url(u)}):
        u = next(u for u in urls if u.startswith(f"{scheme}://"))
        store = Store(u.rsplit("/", 1)[0])
        _ = store.fs  # imports and configures the backend, or one line with the extra
        try:  # readable at all (credentials, endpoint): now, before a run folder exists, not after a pass
            store.exists(u.rsplit("/", 1)[1])
        except Exception as e:  # noqa: BLE001 - every backend raises its own (NoCredentialsError, ClientError …)
            first = (str(e).strip().splitlines() or [""])[0][:160]
            raise DcorrError(f"cannot read {u}: {type(e).__name__}: {first}") from None


def _committed(paths: list[str]) -> list[str]:
    """Tars given by folder or glob that lie in a dcorr dataset's shards/: only those its manifests
    commit (a unit being written, or a crash's leftover, is never read); others as given."""
    out, datasets = [], {}
    for p in paths:
        root = dataset_of_shard(p)
        if root is None:
            out.append(p)
            continue
        key = str(root)
        if key not in datasets:
            datasets[key] = {os.path.basename(u) for u in Dataset(key).shards()}
        if os.path.basename(p) in datasets[key]:
            out.append(p)
    return out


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


def shard_stream(urls: list[str], conf: LoaderConf, epoch: int, weights: list[float] | None = None,
                 where: tuple[int, int, int, int] = (0, 1, 0, 1)):
    """Shard URLs for one (rank, world, worker, workers) `where`. Resampled: an endless seeded draw;
    otherwise each rank × worker takes a disjoint slice, shuffled with the seed."""
    rank, world, wid, nw = where
    rng = random.Random(f"{conf.seed}:{epoch}:{rank}:{wid}")
    if conf.resampled:
        while True:
            yield rng.choices(urls, weights)[0] if weights else rng.choice(urls)
    mine = urls[rank * nw + wid::world * nw]
    rng.shuffle(mine)
    yield from mine


def _pick(buf: list, rng: np.random.Generator):
    k = int(rng.integers(len(buf)))
    buf[k], buf[-1] = buf[-1], buf[k]
    return buf.pop()


def shuffled(src, size: int, rng: np.random.Generator, initial: int = 100):
    """A seeded shuffle buffer (webdataset's scheme): the buffer grows by two samples per one it
    yields until it holds `size`, yielding once it holds `initial`; drained at the end."""
    initial, buf, it = min(initial, size), [], iter(src)
    for s in it:
        buf.append(s)
        if len(buf) < size:
            nxt = next(it, buf)  # `buf` as the end marker: never a sample
            if nxt is not buf:
                buf.append(nxt)
        if len(buf) >= initial:
            yield _pick(buf, rng)
    while buf:
        yield _pick(buf, rng)


class Reader:
    """Shard URLs → usable transformed samples, with the counts that explain a starved loader."""

    def __init__(self, conf: LoaderConf, transform: Transform, handler: SkipCounter, n_urls: int, keys=None):
        self.conf, self.transform, self.handler, self.n_urls, self.keys = conf, transform, handler, n_urls, keys
        self.opened: set[str] = set()
        self.refused: dict[str, set[str]] = {}  # reason → the distinct samples (a resampled run reads them again)
        self.read = self.usable = 0

    def _raw(self, urls):
        typed = self.conf.subset is None  # subset paths are checked local paths; CLI URLs may be typed
        for url, opener in shard_files(urls, typed):  # object-store shards: the next one fetched ahead
            try:
                with opener() as f:
                    yield from iter_tar(f, url)
            except ShardError as e:
                if not self.handler(e):
                    raise
            finally:
                self.opened.add(url)
            self._check_starved()

    def __call__(self, urls):
        for raw in self._raw(urls):
            if self.keys is not None and raw["__key__"] not in self.keys.get(raw.get("__url__"), ()):
                continue
            self.read += 1
            try:
                out = self.transform(decode_sample(raw))
            except SampleError as e:
                reason = str(e).split(": ", 1)[-1]
                self.refused.setdefault(reason, set()).add(f"{raw.get('__url__')}#{raw['__key__']}")
                out = None
            if out is not None:
                self.usable += 1
                yield out

    def _check_starved(self) -> None:
        if self.usable == 0 and len(self.opened) >= self.n_urls:
            raise LoaderStarved(self.why())

    def counts(self) -> dict:
        """Running counts: reads / usable reads, the distinct samples refused by reason, skipped reads by
        reason, bad shards."""
        return {"read": self.read, "usable": self.usable, "refused": {r: sorted(k) for r, k in self.refused.items()},
                "skipped": dict(self.transform.skips), "unreadable_shards": len(self.handler.skipped)}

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
            parts.append(f"{sum(len(k) for k in self.refused.values())} distinct samples refused ({first})")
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


def plain_batches(src, batch: int, partial: bool):
    group: list[dict] = []
    for s in src:
        group.append(s)
        if len(group) == batch:
            yield collate(group)
            group = []
    if partial and group:
        yield collate(group)


def worker_share(total: int, wid: int, nw: int) -> int:
    """Batches worker `wid` of `nw` yields so that the workers together yield exactly `total`."""
    return total // nw + (1 if wid < total % nw else 0)


def _urls_and_keys(conf: LoaderConf):
    if not conf.subset:
        return expand_shards(conf.shards), None
    from dcorr.manifests.select import read_subset

    keys = read_subset(conf.subset)
    if not keys:
        raise DcorrError(f"{conf.subset}: the selection is empty")
    return sorted(keys), keys


class Stream(torch.utils.data.IterableDataset):
    """The loader's pipeline for epochs start_epoch, start_epoch + 1, … (one per iteration)."""

    def __init__(self, conf: LoaderConf, start_epoch: int = 0):
        super().__init__()
        self.conf, self.epoch = conf, start_epoch - 1
        self.urls, self.keys = _urls_and_keys(conf)
        self.weights = shard_weights(self.urls) if conf.resampled else None
        rank, world = _rank_world()
        workers = max(conf.workers or 0, 1)
        if not conf.resampled and len(self.urls) < world * workers:
            raise DcorrError(f"{len(self.urls)} shard(s) for {world} rank(s) × {workers} loader worker(s): some "
                             "would get no data and hang; use resampled shards or fewer workers/ranks")
        self.handler = SkipCounter(conf.strict)
        self.reader: Reader | None = None  # the last iteration's (in this process)

    @property
    def transform(self) -> Transform | None:
        return self.reader.transform if self.reader else None

    def __iter__(self):
        self.epoch += 1
        (rank, world), (wid, nw) = _rank_world(), _worker()
        c = self.conf
        seeds = [c.seed, self.epoch, rank, wid]
        transform = Transform(c, np.random.default_rng(seeds))
        self.reader = reader = Reader(c, transform, self.handler, len(self.urls), self.keys)
        samples = reader(shard_stream(self.urls, c, self.epoch, self.weights, (rank, world, wid, nw)))
        if c.shuffle:
            samples = shuffled(samples, c.shuffle, np.random.default_rng([*seeds, 1]))
        if c.mode == "pretrain":
            batches = bucket_batches(samples, c.batch, c.num_kept, partial=not c.resampled)
        else:
            batches = plain_batches(samples, c.batch, partial=not c.resampled)
        if c.resampled:
            batches = itertools.islice(batches, worker_share(c.epoch_batches, wid, nw))
        for b in batches:
            b["_counts"] = (wid, reader.counts())
            yield b


def make_pipeline(conf: LoaderConf, epoch: int = 0) -> Stream:
    """The iterable for one process (workers = 0), starting at `epoch`."""
    return Stream(conf, epoch)


def make_loader(conf: LoaderConf, start_epoch: int = 0, pin_memory: bool = False):
    """A persistent DataLoader over the stream (batching happens in the stream); the stream itself
    when conf.workers is 0."""
    stream = Stream(conf, start_epoch)
    if not conf.workers:
        return stream
    ctx = "spawn" if sys.platform == "darwin" else None
    return torch.utils.data.DataLoader(stream, batch_size=None, num_workers=conf.workers, pin_memory=pin_memory,
                                       persistent_workers=True, multiprocessing_context=ctx)


def merge_counts(by_worker: dict[int, dict]) -> dict:
    """The workers' running counts, summed (the trainer reports them at the end of a run)."""
    out = {"read": 0, "usable": 0, "refused": {}, "skipped": {}, "unreadable_shards": 0}
    for c in by_worker.values():
        for k in ("read", "usable", "unreadable_shards"):
            out[k] += c[k]
        for reason, n in c["skipped"].items():
            out["skipped"][reason] = out["skipped"].get(reason, 0) + n
        for reason, keys in c["refused"].items():  # distinct samples: a worker pool reads disjoint shards per epoch,
            out["refused"].setdefault(reason, set()).update(keys)  # resampling reads one sample many times
    out["refused"] = {r: sorted(k) for r, k in out["refused"].items()}
    return out
