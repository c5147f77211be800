"""Shards → batched tensors: a WebDataset pipeline of generator stages.

shards (seeded resampling or a rank/worker split) → tar members → decode .npy/.json only →
per-sample transform (normalise, sample/pad, labels) → seeded shuffle buffer → batches. A corrupt
or truncated shard is skipped with a warning naming it (and counted), or raised with strict=True.

Security: no webdataset decoder runs. `decode` accepts .npy (np.load with allow_pickle=False) and
.json only and rejects any other member (.pyd, .pth, .pickle …), so nothing can unpickle. WDS_SECURE
is deliberately *not* set: in webdataset 1.0.x it also refuses every local path and pipe: URL.
"""
from __future__ import annotations

import functools
import glob
import io
import json
import os
import random
import sys
import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
import webdataset as wds

EPI_TH = 1e-4


@dataclass(frozen=True)
class LoaderConf:
    shards: tuple[str, ...]  # paths, globs, brace patterns or pipe:/URLs (webdataset syntax)
    mode: str = "pretrain"  # pretrain: kept matches (M); finetune / eval: all putatives (N) + GT
    n: int = 2000  # correspondences per sample (finetune/eval: N; pretrain: M); 0 = as stored (batch 1)
    min_kept: int = 64  # pretrain: skip pairs with fewer kept matches
    batch: int = 32
    shuffle: int = 1000  # buffer size (0: no shuffling)
    seed: int = 0
    resampled: bool = True  # sample shards with replacement (DDP-safe with a fixed epoch length)
    epoch_batches: int = 1000  # batches per epoch per process when resampled
    workers: int = 0
    strict: bool = False
    virtual: int = 20  # virtual correspondences per side of the grid (20 × 20 = 400)
    subset: str | None = None  # a subset file (dcorr select / --select): read only its (shard, key) pairs


def expand_shards(patterns) -> list[str]:
    urls: list[str] = []
    for p in patterns:
        if p.startswith(("pipe:", "http://", "https://", "gs://", "s3://")) or "{" in p:
            urls += list(wds.shardlists.expand_urls(p))
        elif os.path.isdir(p):
            urls += sorted(glob.glob(os.path.join(p, "shards", "*.tar")) or glob.glob(os.path.join(p, "*.tar")))
        else:
            hits = sorted(glob.glob(p))
            if not hits:
                raise FileNotFoundError(f"no shards match {p!r}")
            urls += hits
    if not urls:
        raise FileNotFoundError(f"no shards in {list(patterns)}")
    return urls


class SkipCounter:
    """webdataset handler: warn, name the shard, count, continue (or re-raise when strict)."""

    def __init__(self, strict: bool):
        self.strict, self.skipped = strict, []

    def __call__(self, exn: Exception) -> bool:
        if self.strict:
            raise exn
        where = getattr(exn, "args", [""])[-1] if exn.args else ""
        self.skipped.append(f"{type(exn).__name__}: {exn}")
        warnings.warn(f"dcorr: skipping unreadable shard data ({type(exn).__name__}: {exn}) {where}", stacklevel=2)
        return True


def _rank_world() -> tuple[int, int]:
    if torch.distributed.is_available() and torch.distributed.is_initialized():
        return torch.distributed.get_rank(), torch.distributed.get_world_size()
    return 0, 1


def _worker() -> tuple[int, int]:
    info = torch.utils.data.get_worker_info()
    return (info.id, info.num_workers) if info else (0, 1)


def shard_weights(urls: list[str]) -> list[float] | None:
    """Per-shard draw weights for resampled reading: (pairs in the shard) × (its part's `weight` in a
    mixture's dataset.json), so every pair of a part is drawn at the part's rate. None: uniform
    (shards not in a dcorr dataset folder, or no weights other than 1)."""
    import re

    out, any_weight = [], False
    for u in urls:
        p = Path(u)
        if p.parent.name != "shards" or not (p.parent.parent / "dataset.json").exists():
            return None
        weights, counts = _dataset_weights(str(p.parent.parent))
        any_weight |= any(w != 1.0 for w in weights.values())
        m = re.match(r"^(.*)-u\d{5}-\d{3}\.tar$", p.name)
        out.append((weights.get(m.group(1), 1.0) if m else 1.0) * counts.get(p.name, 0))
    return out if any_weight else None  # plain dataset: keep the uniform draw


@functools.lru_cache(maxsize=64)
def _dataset_weights(root: str) -> tuple[dict, dict]:
    """(source id → weight, shard name → ok pairs) of one dataset; read once per process, not per epoch."""
    import pyarrow.dataset as pads

    sw = json.loads((Path(root) / "dataset.json").read_text()).get("source_weights") or {}
    t = pads.dataset(str(Path(root) / "manifests"), format="parquet").to_table(
        columns=["shard"], filter=pads.field("status") == "ok")
    counts: dict[str, int] = {}
    for name in t["shard"].to_pylist():
        counts[name] = counts.get(name, 0) + 1
    return sw, counts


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


def decode(sample: dict) -> dict:
    """Raw tar members → arrays / dict. Only .npy (no pickle) and .json are accepted."""
    out = {"__key__": sample["__key__"], "__url__": sample.get("__url__")}
    for k, v in sample.items():
        if k.endswith(".npy"):
            out[k[:-4]] = np.load(io.BytesIO(v), allow_pickle=False)
        elif k.endswith(".json"):
            out[k[:-5]] = json.loads(v)
        elif not k.startswith("__"):
            raise ValueError(f"{sample['__key__']}: refusing member {k!r} (only .npy and .json)")
    return out


def normalise(corr: np.ndarray, meta: dict) -> np.ndarray:
    """Pixels → normalised coordinates: K⁻¹x when both intrinsics are known, else the documented
    image-size rule (x − (w − 1)/2) / max(w, h)."""
    out = np.empty_like(corr, dtype=np.float32)
    for side, f in enumerate(meta["frames"]):
        xy = corr[:, 2 * side:2 * side + 2].astype(np.float64)
        if f.get("K") is not None and meta["normalisation"]["kind"] == "intrinsics":
            K = np.asarray(f["K"])
            xy = (xy - K[:2, 2]) / np.array([K[0, 0], K[1, 1]])
        else:
            w, h = f["size"]
            xy = (xy - np.array([(w - 1) / 2, (h - 1) / 2])) / max(w, h)
        out[:, 2 * side:2 * side + 2] = xy
    return out


def skew(v):
    return np.array([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0]])


def sym_epi_np(x: np.ndarray, E: np.ndarray) -> np.ndarray:
    p1 = np.c_[x[:, :2], np.ones(len(x))]
    p2 = np.c_[x[:, 2:], np.ones(len(x))]
    Ep1, Etp2 = p1 @ E.T, p2 @ E
    num = np.sum(p2 * Ep1, 1) ** 2
    return num * (1 / (Ep1[:, 0] ** 2 + Ep1[:, 1] ** 2 + 1e-15) + 1 / (Etp2[:, 0] ** 2 + Etp2[:, 1] ** 2 + 1e-15))


def virtual_correspondences(E: np.ndarray, n: int = 20) -> np.ndarray:
    """Virtual correspondences exactly on the GT geometry: an n × n grid p in [−1, 1)² in image 1,
    each paired with the point of its epipolar line E p closest to p in image 2 → (n², 4).
    (cv2.correctMatches gives the optimal correction but costs ~26 ms a pair; this is closed form.)"""
    g = np.linspace(-1, 1, n, endpoint=False)
    p = np.stack(np.meshgrid(g, g), -1).reshape(-1, 2)
    line = np.c_[p, np.ones(len(p))] @ E.T  # (a, b, c): a x + b y + c = 0 in image 2
    ab = line[:, :2]
    off = (np.sum(ab * p, 1) + line[:, 2]) / np.maximum(np.sum(ab * ab, 1), 1e-15)
    q = p - off[:, None] * ab
    return np.concatenate([p, q], 1).astype(np.float32)


class Transform:
    """Per-sample transform; returns None to skip (counted by reason in self.skips)."""

    def __init__(self, conf: LoaderConf, rng: np.random.Generator):
        self.conf, self.rng = conf, rng
        self.skips: dict[str, int] = {}

    def _skip(self, why: str):
        self.skips[why] = self.skips.get(why, 0) + 1
        return None

    def _take(self, n_have: int) -> np.ndarray:
        """Indices of a fixed-size draw: a random subset, or all plus repeats when short."""
        n = self.conf.n
        if n_have >= n:
            return np.sort(self.rng.choice(n_have, n, replace=False))
        return np.r_[np.arange(n_have), self.rng.choice(n_have, n - n_have)]

    def __call__(self, s: dict):
        meta = s["meta"]
        x = normalise(s["corr"], meta)
        if self.conf.mode == "pretrain":
            kept = x[s["kept"]]
            if len(kept) < self.conf.min_kept:
                return self._skip("few_kept")
            take = self._take(len(kept)) if self.conf.n else np.arange(len(kept))
            return {"corr": torch.from_numpy(kept[take]), "key": s["__key__"],
                    "source": meta["source"], "url": s.get("__url__") or ""}
        gt = meta.get("gt") or {}
        if "gt_err" not in s or gt.get("R") is None or meta["normalisation"]["kind"] != "intrinsics":
            return self._skip("no_gt")
        R, t = np.asarray(gt["R"]), np.asarray(gt["t"])
        E = skew(t / np.linalg.norm(t)) @ R
        err = s["gt_err"].astype(np.float32)
        n_have, n = len(x), self.conf.n
        if n == 0:
            pass  # evaluation on the stored putative set
        elif n_have >= n:
            idx = np.sort(self.rng.choice(n_have, n, replace=False))
            x, err = x[idx], err[idx]
        else:  # pad with random correspondences inside the data's range, labelled exactly under E
            lo, hi = x.min(0), x.max(0)
            pad = (lo + (hi - lo) * self.rng.random((n - n_have, 4))).astype(np.float32)
            x = np.concatenate([x, pad])
            err = np.concatenate([err, sym_epi_np(pad.astype(np.float64), E).astype(np.float32)])
        return {"corr": torch.from_numpy(x), "gt_err": torch.from_numpy(err),
                "R": torch.from_numpy(R.astype(np.float32)), "t": torch.from_numpy(t.astype(np.float32)),
                "virt": torch.from_numpy(virtual_correspondences(E, self.conf.virtual)),
                "key": s["__key__"], "source": meta["source"], "url": s.get("__url__") or ""}


def collate(batch: list[dict]) -> dict:
    out = {}
    for k in batch[0]:
        vals = [b[k] for b in batch]
        out[k] = torch.stack(vals) if isinstance(vals[0], torch.Tensor) else vals
    return out


def make_pipeline(conf: LoaderConf, epoch: int = 0, handler: SkipCounter | None = None,
                  transform: Transform | None = None) -> wds.DataPipeline:
    keys = None
    if conf.subset:
        from dcorr.manifests.select import read_subset

        keys = read_subset(conf.subset)
        urls = sorted(keys)
        if not urls:
            raise ValueError(f"{conf.subset}: the selection is empty")
    else:
        urls = expand_shards(conf.shards)
    weights = shard_weights(urls) if conf.resampled else None
    rank, world = _rank_world()
    if not conf.resampled and len(urls) < world * max(conf.workers, 1):
        raise ValueError(f"{len(urls)} shard(s) for {world} rank(s) × {max(conf.workers, 1)} loader worker(s): "
                         "some would get no data and hang; use resampled shards or fewer workers/ranks")
    handler = handler or SkipCounter(conf.strict)
    transform = transform or Transform(conf, np.random.default_rng([conf.seed, epoch, rank]))
    stages = [
        lambda _=None: shard_stream(urls, conf, epoch, weights),
        wds.tarfile_to_samples(handler=handler),
        *([wds.select(lambda s: s["__key__"] in keys.get(s.get("__url__"), ()))] if keys is not None else []),
        wds.map(decode, handler=handler),
        wds.map(transform),
        wds.select(lambda s: s is not None),
    ]
    if conf.shuffle:
        stages.append(wds.shuffle(conf.shuffle, initial=min(conf.shuffle, 100), seed=(conf.seed * 1_000_003 + epoch * 101 + rank) & 0xFFFFFFFF))
    stages.append(wds.batched(conf.batch, collation_fn=collate, partial=not conf.resampled))
    pipe = wds.DataPipeline(*stages)
    if conf.resampled:
        pipe = pipe.with_epoch(max(1, conf.epoch_batches // max(conf.workers, 1)))
    pipe.dcorr_handler, pipe.dcorr_transform = handler, transform
    return pipe


def make_loader(conf: LoaderConf, epoch: int = 0, pin_memory: bool = False):
    """A torch DataLoader over the pipeline (batching happens in the pipeline)."""
    pipe = make_pipeline(conf, epoch)
    if conf.workers == 0:
        return pipe
    return torch.utils.data.DataLoader(pipe, batch_size=None, num_workers=conf.workers, pin_memory=pin_memory,
                                       persistent_workers=False, multiprocessing_context="spawn"
                                       if sys.platform == "darwin" else None)
