"""Your own DataLoader over a dcorr dataset: `PairDataset` yields one pair at a time — its arrays
(variable N) as tensors, its key and meta.json — from the committed shards only (through the same
reader and decoder as dcorr's trainer: no pickle, checked values), split over DataLoader workers
and DDP ranks; `pad_collate` pads the variable-length arrays of a batch to its longest pair and
adds the mask torch's default collate cannot (it needs equal shapes).

    from torch.utils.data import DataLoader
    from dcorr.model import PairDataset, pad_collate

    loader = DataLoader(PairDataset("out/demo"), batch_size=8, collate_fn=pad_collate, num_workers=2)
    for batch in loader:  # batch["corr"] (B, Nmax, 4) pixels, batch["mask"] (B, Nmax) True on real rows
        ...

dcorr's own training loader instead draws a fixed N per pair (`transforms.py`: sampled, or padded
with random points labelled under the GT) so that batches need no mask; this is the plain view.
"""
from __future__ import annotations

import numpy as np
import torch

ARRAY_MEMBERS = ("corr", "kept", "score", "gt_err", "gt_reproj", "gt_px")


class PairDataset(torch.utils.data.IterableDataset):
    """The pairs of dcorr datasets (folders or object-store URLs). Each item: {member: tensor (N, …)}
    for the members a pair has, plus 'key', 'url' and 'meta'.

    shuffle: 0 = shard order (deterministic), else the shards in a seeded order and the pairs
    through a buffer of this many (dcorr's own loader does the same: `LoaderConf.shuffle`); seed and
    `set_epoch(e)` fix the order of each epoch, the same in every process of a job, so the workers'
    and ranks' shares still partition the shards."""

    def __init__(self, *roots: str, shuffle: int = 0, seed: int = 0):
        from dcorr.manifests.reader import Dataset

        if shuffle < 0:
            raise ValueError("shuffle is a buffer size ≥ 0")
        self.urls = [u for r in roots for u in Dataset(r).shards()]
        self.shuffle, self.seed, self.epoch = shuffle, seed, 0

    def set_epoch(self, epoch: int) -> None:
        """Call before each epoch (as DistributedSampler.set_epoch): a new order per epoch."""
        self.epoch = epoch

    def _mine(self) -> tuple[list[str], int]:
        info = torch.utils.data.get_worker_info()
        wid, nw = (info.id, info.num_workers) if info else (0, 1)
        rank, world = 0, 1
        if torch.distributed.is_available() and torch.distributed.is_initialized():
            rank, world = torch.distributed.get_rank(), torch.distributed.get_world_size()
        urls = list(self.urls)
        if self.shuffle:
            np.random.default_rng([self.seed, self.epoch]).shuffle(urls)  # one order for every process
        return urls[rank * nw + wid::world * nw], rank * nw + wid

    def _items(self, urls: list[str]):
        from dcorr.manifests.codec import decode_sample
        from dcorr.manifests.reader import read_tar

        for url in urls:
            for raw in read_tar(url):
                s = decode_sample(raw)
                item = {k: torch.from_numpy(np.ascontiguousarray(s[k])) for k in ARRAY_MEMBERS if k in s}
                yield {**item, "key": s["__key__"], "url": url, "meta": s["meta"]}

    def __iter__(self):
        urls, share = self._mine()
        if not self.shuffle:
            yield from self._items(urls)
            return
        rng, buf = np.random.default_rng([self.seed, self.epoch, share]), []
        for item in self._items(urls):
            buf.append(item)
            if len(buf) >= self.shuffle:
                yield buf.pop(int(rng.integers(len(buf))))
        while buf:
            yield buf.pop(int(rng.integers(len(buf))))


def pad_collate(batch: list[dict], pad_value: float = 0.0) -> dict:
    """Pairs (dicts from PairDataset, or `datasets` rows with `corr.npy`-style keys) → one batch:
    arrays padded along their first axis to the batch's longest (pad_value; False for bools), a
    `mask` (B, Nmax) that is True on real rows (from `corr`), members a pair lacks as None in a
    list, everything else (keys, meta) as lists."""
    out: dict = {}
    names = list(dict.fromkeys(k for b in batch for k in b))
    for k in names:
        vals = [b.get(k) for b in batch]
        arrs = [None if v is None else _tensor(v) for v in vals] \
            if all(v is None or isinstance(v, (np.ndarray, torch.Tensor, list)) for v in vals) else None
        if arrs is None or any(a is not None and a.dim() == 0 for a in arrs) or all(a is None for a in arrs):
            out[k] = vals
            continue
        if any(a is None for a in arrs):  # absent in some pairs (no GT): not paddable as one tensor
            out[k] = arrs
            continue
        n = max(a.shape[0] for a in arrs)
        dtype = arrs[0].dtype
        for a in arrs[1:]:
            dtype = torch.promote_types(dtype, a.dtype)  # a bool first pair must not turn floats into bools
        fill = False if dtype == torch.bool else pad_value
        padded = torch.full((len(arrs), n, *arrs[0].shape[1:]), fill, dtype=dtype)
        for i, a in enumerate(arrs):
            padded[i, :a.shape[0]] = a
        out[k] = padded
    corr = next((k for k in ("corr", "corr.npy") if k in out and isinstance(out[k], torch.Tensor)), None)
    if corr is not None:
        lengths = torch.tensor([len(np.asarray(b[corr])) for b in batch])
        out["mask"] = torch.arange(out[corr].shape[1])[None] < lengths[:, None]
    return out


def _tensor(v) -> torch.Tensor:
    """A tensor of one pair's array; a read-only numpy array (`datasets` rows) is copied, not shared
    (torch warns on non-writable memory)."""
    if isinstance(v, torch.Tensor):
        return v
    a = np.asarray(v)
    return torch.from_numpy(a if a.flags.writeable else a.copy())


__all__ = ["ARRAY_MEMBERS", "PairDataset", "pad_collate"]
