"""The pre-training sanity report: CorrMAE's held-out reconstruction loss beside the trivial
predictors' (`baselines.py`) on the same masked sets.

Held-out sets are read from --eval-shards as pre-training reads its data (at the run's M and
min-kept), from the GT-true matches when the shards have GT (the geometry reconstruction is meant
to recover), else from what the run pre-trains on. Each set's mask and its prompts' random
keypoints come from a generator seeded with (seed, pair key), so every model, step and arm is
scored on the same masked sets, and the predictors see exactly the visible / masked split the
model sees. The loss is the model's rec_a + rec_b (no distribution term): mean squared L2 error of
the reconstructed keypoints, per pair, averaged over pairs.
"""
from __future__ import annotations

import hashlib
from dataclasses import dataclass, replace

import numpy as np
import torch

from .baselines import PREDICTORS, reconstruction_loss
from .conf import CorrMAEConf, LoaderConf
from .data import LoaderStarved, make_pipeline

MAX_PAIRS = 500  # held-out sets scored (the first ones in the seeded shard order)
BATCH = 16


@dataclass(frozen=True)
class MaskedSet:
    key: str
    corr: np.ndarray  # (M, 4) network coordinates
    masked: np.ndarray  # (rM,) indices
    visible: np.ndarray  # (M − rM,)
    noise: np.ndarray  # (rM, 4) uniform [0, 1) draws of the prompts' random keypoints (A slots, B slots)


def key_rng(seed: int, key: str) -> np.random.Generator:
    return np.random.default_rng(int.from_bytes(hashlib.sha256(f"{seed}:{key}".encode()).digest()[:8], "little"))


def make_mask(corr: np.ndarray, conf: CorrMAEConf, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """The model's masking rule (`CorrMAE.mask`) with a given generator: (masked, visible) indices."""
    M = len(corr)
    n_mask = int(round(M * conf.mask_ratio))
    if conf.block_mask:
        centre = corr[int(rng.integers(M)), :2]
        order = np.argsort(np.linalg.norm(corr[:, :2] - centre, axis=1), kind="stable")
    else:
        order = rng.permutation(M)
    return order[:n_mask], order[n_mask:]


def _read(lconf: LoaderConf, max_pairs: int) -> list[dict]:
    pipe = make_pipeline(replace(lconf, mode="pretrain", resampled=False, shuffle=0, workers=0, batch=1, augment=0.0))
    out = []
    for b in pipe:
        out.append({"key": b["key"][0], "corr": b["corr"][0].numpy()})
        if len(out) >= max_pairs:
            break
    return out


def held_out_sets(lconf: LoaderConf, conf: CorrMAEConf, seed: int = 0, max_pairs: int = MAX_PAIRS
                  ) -> tuple[list[MaskedSet], str]:
    """(the masked sets, what they were read from: 'gt' or lconf.pretrain_on)."""
    on = "gt"
    try:
        raw = _read(replace(lconf, pretrain_on="gt"), max_pairs)
    except LoaderStarved:
        raw = []
    if not raw and lconf.pretrain_on != "gt":
        on, raw = lconf.pretrain_on, _read(lconf, max_pairs)
    sets = []
    for r in raw:
        rng = key_rng(seed, r["key"])
        masked, visible = make_mask(r["corr"], conf, rng)
        sets.append(MaskedSet(r["key"], r["corr"], masked, visible, rng.random((len(masked), 4)).astype(np.float32)))
    return sets, on


def _stack(arrays: list[np.ndarray], device) -> torch.Tensor:
    return torch.from_numpy(np.stack(arrays)).to(device)


@torch.no_grad()
def model_losses(model, sets: list[MaskedSet], device) -> np.ndarray:
    """The model's rec_a + rec_b per set, in the sets' order (batched by set size)."""
    was = model.training
    model.eval()
    out = np.empty(len(sets))
    by_m: dict[tuple[int, int], list[int]] = {}
    for i, s in enumerate(sets):
        by_m.setdefault((len(s.corr), len(s.masked)), []).append(i)
    for idx in by_m.values():
        for c in range(0, len(idx), BATCH):
            part = [sets[i] for i in idx[c:c + BATCH]]
            corr = _stack([s.corr for s in part], device)
            masks = (_stack([s.masked for s in part], device).long(), _stack([s.visible for s in part], device).long())
            r = model(corr, masks=masks, noise=_stack([s.noise for s in part], device))
            pa, pb, gt = r["pred_a"].float(), r["pred_b"].float(), r["gt"].float()
            per = ((pa - gt[..., :2]) ** 2).sum(-1).mean(-1) + ((pb - gt[..., 2:]) ** 2).sum(-1).mean(-1)
            out[idx[c:c + BATCH]] = per.cpu().numpy()
    model.train(was)
    return out


class HeldOut:
    """The held-out masked sets and the trivial predictors' losses on them (computed once)."""

    def __init__(self, shards, lconf: LoaderConf, conf: CorrMAEConf, seed: int = 0, max_pairs: int = MAX_PAIRS):
        self.shards, self.seed, self.conf = [str(s) for s in shards], seed, conf
        self.sets, self.on = held_out_sets(replace(lconf, shards=tuple(self.shards), subset=None), conf, seed,
                                           max_pairs)
        if not self.sets:
            raise LoaderStarved(f"--eval-shards {self.shards}: no held-out sets of ≥ {lconf.min_kept} matches")
        self.per_pair = {n: np.array([reconstruction_loss(n, s.corr, s.masked, s.visible) for s in self.sets])
                         for n in PREDICTORS}

    def report(self, model, device) -> dict:
        """{'model', 'mean', 'copy_nearest', 'affine', 'homography', 'local_affine', …}."""
        m = model_losses(model, self.sets, device)
        rep = {"model": float(m.mean()), **{n: float(v.mean()) for n, v in self.per_pair.items()}}
        cn = self.per_pair["copy_nearest"]
        rep.update(model_over_copy_nearest=rep["model"] / rep["copy_nearest"] if rep["copy_nearest"] > 0 else None,
                   pairs_worse_than_copy_nearest=float((m > cn).mean()), pairs=len(self.sets),
                   masked_per_pair=float(np.mean([len(s.masked) for s in self.sets])),
                   set_size=float(np.mean([len(s.corr) for s in self.sets])), seed=self.seed,
                   mask_ratio=self.conf.mask_ratio, block_mask=self.conf.block_mask, read_from=self.on,
                   eval_shards=self.shards)
        return rep


def one_line(rep: dict) -> str:
    parts = " · ".join(f"{n} {rep[n]:.4g}" for n in PREDICTORS)
    ratio = rep.get("model_over_copy_nearest")
    return (f"held-out reconstruction ({rep['pairs']} pairs, seed {rep['seed']}): model {rep['model']:.4g}"
            + (f" (× {ratio:.2f} copy_nearest; worse on {100 * rep['pairs_worse_than_copy_nearest']:.0f} % of pairs)"
               if ratio is not None else "") + f" | {parts}")


__all__ = ["HeldOut", "MaskedSet", "held_out_sets", "make_mask", "model_losses", "one_line"]
