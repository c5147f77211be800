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
    """The pairs of dcorr datasets (folders or object-store URLs), in shard order. Each item:
    {member: tensor (N, …)} for the members a pair has, plus 'key', 'url' and 'meta'."""

    def __init__(self, *roots: str):
        from dcorr.manifests.reader import Dataset

        self.urls = [u for r in roots for u in Dataset(r).shards()]

    def _mine(self) -> list[str]:
        info = torch.utils.data.get_worker_info()
        wid, nw = (info.id, info.num_workers) if info else (0, 1)
        rank, world = 0, 1
        if torch.distributed.is_available() and torch.distributed.is_initialized():
            rank, world = torch.distributed.get_rank(), torch.distributed.get_world_size()
        return self.urls[rank * nw + wid::world * nw]

    def __iter__(self):
        from dcorr.manifests.codec import decode_sample
        from dcorr.manifests.reader import read_tar

        for url in self._mine():
            for raw in read_tar(url):
                s = decode_sample(raw)
                item = {k: torch.from_numpy(np.ascontiguousarray(s[k])) for k in ARRAY_MEMBERS if k in s}
                yield {**item, "key": s["__key__"], "url": url, "meta": s["meta"]}


def pad_collate(batch: list[dict], pad_value: float = 0.0) -> dict:
    """Pairs (dicts from PairDataset, or `datasets` rows with `corr.npy`-style keys) → one batch:
    arrays padded along their first axis to the batch's longest (pad_value; False for bools), a
    `mask` (B, Nmax) that is True on real rows (from `corr`), members a pair lacks as None in a
    list, everything else (keys, meta) as lists."""
    out: dict = {}
    names = list(dict.fromkeys(k for b in batch for k in b))
    for k in names:
        vals = [b.get(k) for b in batch]
        arrs = [None if v is None else torch.as_tensor(np.asarray(v)) for v in vals] \
            if all(v is None or isinstance(v, (np.ndarray, torch.Tensor, list)) for v in vals) else None
        if arrs is None or any(a is not None and a.dim() == 0 for a in arrs) or all(a is None for a in arrs):
            out[k] = vals
            continue
        if any(a is None for a in arrs):  # absent in some pairs (no GT): not paddable as one tensor
            out[k] = arrs
            continue
        n = max(a.shape[0] for a in arrs)
        fill = False if arrs[0].dtype == torch.bool else pad_value
        padded = arrs[0].new_full((len(arrs), n, *arrs[0].shape[1:]), fill)
        for i, a in enumerate(arrs):
            padded[i, :a.shape[0]] = a
        out[k] = padded
    corr = next((k for k in ("corr", "corr.npy") if k in out and isinstance(out[k], torch.Tensor)), None)
    if corr is not None:
        lengths = torch.tensor([len(np.asarray(b[corr])) for b in batch])
        out["mask"] = torch.arange(out[corr].shape[1])[None] < lengths[:, None]
    return out


__all__ = ["ARRAY_MEMBERS", "PairDataset", "pad_collate"]
