"""Per-sample transforms: a decoded sample → the tensors one training / evaluation step reads.

pretrain  the correspondences CorrMAE reconstructs, chosen by `pretrain_on`:
            kept  the filter's kept set (the matcher + filter setting of the ablation)
            gt    the matches true under the sample's GT (the paper's CorrMAE† input)
            all   every putative match
            gt@R  a controlled mix: GT-true putatives plus GT-false ones (unlabelled ones are neither)
                  so that the input outlier ratio is R, as exactly as the set allows — the
                  outlier level varied with the keypoints, counts and layout held fixed
          at most M of them, drawn without replacement from the distinct ones (exact duplicates —
          SIFT's several orientations at one location — collapse to one). Never padded by
          repetition: a repeated correspondence could sit on both sides of the mask and be
          copied instead of reconstructed (with repeats, kept = 64 / 128 / 256 / 400 of M = 512
          left 96 / 79 / 47 / 18 % of masked targets with an exact visible copy). Short sets are
          batched with sets of similar size and trimmed to the batch's smallest (`data.bucket_batches`).
finetune  N putatives (sampled, or padded with random points labelled exactly under the GT E),
          GT epipolar distances, R, t, E and the virtual correspondences of the essential loss.
eval      the same, with the N drawn by a generator seeded with (seed, pair key): every model, arm
          and seed sees the same N of each pair (N = 0: all stored putatives).
"""
from __future__ import annotations

import numpy as np
import torch

from dcorr.manifests.geometry import essential, network_coords, primary_inliers, primary_labelled, sym_epipolar

from .conf import mix_ratio



def distinct(corr: np.ndarray) -> np.ndarray:
    """(N,) bool: the first of each set of exactly equal correspondences (SIFT gives one location several
    orientations, so ~9 % of SIFT-NN putatives repeat another's four coordinates): CorrMAE reads each
    correspondence once, so a masked target never has a visible twin to copy."""
    _, first = np.unique(np.ascontiguousarray(corr, np.float32).view(np.dtype((np.void, 16))).ravel(),
                         return_index=True)
    out = np.zeros(len(corr), bool)
    out[first] = True
    return out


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


def sym_epi_rows(x: np.ndarray, E: np.ndarray) -> np.ndarray:
    """Symmetric epipolar distance of (N, 4) correspondences."""
    return sym_epipolar(x[:, :2].astype(np.float64), x[:, 2:].astype(np.float64), E)


def frame_scales(meta: dict) -> list[tuple[float, float]]:
    """Per frame (sx, sy): the matching image's pixels per original pixel, as `datagen.frames` resized
    it (round(w·s) × round(h·s)) and as SuperGlue's scale_intrinsics scales K: what a protocol's pixel
    threshold counts in (`pose.estimate_pixels`)."""
    out = []
    for f in meta["frames"]:
        (w, h), s = f["size"], float(f.get("scale") or 1.0)
        out.append((max(1, round(w * s)) / w, max(1, round(h * s)) / h) if s != 1.0 else (1.0, 1.0))
    return out


def pose_inputs(meta: dict) -> dict:
    """What `pose.estimate_pixels` needs besides the matches: K (2, 3, 3) float64 of the original
    images, their (w, h) and the matching scales."""
    return {"K": np.asarray([f["K"] for f in meta["frames"]], np.float64), "scales": frame_scales(meta),
            "sizes": [tuple(f["size"]) for f in meta["frames"]]}


AUG_SHIFT = 0.2  # --augment S: shift ±AUG_SHIFT·S (normalised units), rotation ±180·S°, scale 2^±S/2


def augment(x: np.ndarray, rng: np.random.Generator, strength: float = 1.0) -> np.ndarray:
    """A random similarity (rotation, scale, shift) of each image's coordinates, and the two images
    swapped with p = 0.5: the set stays a set of true correspondences (of cameras turned about their
    axis, zoomed, with another principal point), but no fixed map from one image to the other can be
    memorised. x: (M, 4) → (M, 4) float32."""
    out = np.empty_like(x)
    for side in (0, 1):
        th, s = rng.uniform(-np.pi, np.pi) * strength, 2.0 ** (rng.uniform(-0.5, 0.5) * strength)
        R = s * np.array([[np.cos(th), -np.sin(th)], [np.sin(th), np.cos(th)]])
        out[:, 2 * side:2 * side + 2] = x[:, 2 * side:2 * side + 2] @ R.T + rng.uniform(-1, 1, 2) * AUG_SHIFT * strength
    if rng.random() < 0.5:
        out = out[:, [2, 3, 0, 1]]
    return out.astype(np.float32)


class Transform:
    """Per-sample transform; returns None to skip (counted by reason in self.skips)."""

    def __init__(self, conf, rng: np.random.Generator | None = None):
        self.conf, self.rng = conf, rng if rng is not None else np.random.default_rng(conf.seed)
        self.skips: dict[str, int] = {}

    def _rng(self, key: str) -> np.random.Generator:
        """Eval: a generator of (seed, pair key) only — the same N of a pair for every model."""
        if self.conf.mode != "eval":
            return self.rng
        import hashlib

        return np.random.default_rng(int.from_bytes(hashlib.sha256(f"{self.conf.seed}:{key}".encode()).digest()[:8],
                                                    "little"))

    def _skip(self, why: str):
        self.skips[why] = self.skips.get(why, 0) + 1
        return None

    def __call__(self, s: dict):
        x = network_coords(s["corr"], s["meta"])
        if self.conf.mode == "pretrain":
            return self._pretrain(s, x)
        return self._finetune(s, x)

    def _selection(self, s: dict) -> np.ndarray | None:
        on = self.conf.pretrain_on
        if on == "kept":
            return s["kept"] & distinct(s["corr"])
        if on == "all":
            return distinct(s["corr"])
        true = primary_inliers(s)  # gt: None without GT
        return None if true is None else true & distinct(s["corr"])

    def _mix(self, s: dict, r: float) -> np.ndarray | None:
        """gt@R: indices of m_in GT-true + m_out GT-false putatives, m_out = round(R·m), m as large as
        M and the pair's sets allow; in random order. None without GT."""
        true, lab = primary_inliers(s), primary_labelled(s)
        if true is None:
            return None
        lab = lab & distinct(s["corr"])
        pos, neg = np.flatnonzero(true & lab), np.flatnonzero(lab & ~true)
        m = self.conf.num_kept or len(pos) + len(neg)
        if r < 1:
            m = min(m, int(len(pos) / (1 - r)))
        if r > 0:
            m = min(m, int(len(neg) / r))
        n_out = min(len(neg), int(round(r * m)))
        n_in = min(len(pos), m - n_out)
        take = np.r_[self.rng.permutation(pos)[:n_in], self.rng.permutation(neg)[:n_out]].astype(np.int64)
        return take[self.rng.permutation(len(take))]

    def _pretrain(self, s: dict, x: np.ndarray):
        r = mix_ratio(self.conf.pretrain_on)
        if r is not None:
            take = self._mix(s, r)
            if take is None:
                return self._skip("no_gt")
            if len(take) < self.conf.min_kept:
                return self._skip("few_kept")
            return self._sample(s, x, take)
        sel = self._selection(s)
        if sel is None:
            return self._skip("no_gt")
        idx = np.flatnonzero(sel)
        if len(idx) < self.conf.min_kept:
            return self._skip("few_kept" if self.conf.pretrain_on != "gt" else "few_gt_inliers")
        m = min(self.conf.num_kept, len(idx)) if self.conf.num_kept else len(idx)
        return self._sample(s, x, idx[self.rng.permutation(len(idx))[:m]])  # distinct correspondences only

    def _sample(self, s: dict, x: np.ndarray, take: np.ndarray) -> dict:
        if self.conf.augment:
            x = augment(x[take], self.rng, self.conf.augment)
            take_x = np.arange(len(take))
        else:
            take_x = take
        return {"corr": torch.from_numpy(x[take_x]), "index": torch.from_numpy(take.astype(np.int64)),
                "key": s["__key__"], "source": s["meta"]["source"], "url": s.get("__url__") or ""}

    def _finetune(self, s: dict, x: np.ndarray):
        meta = s["meta"]
        gt = meta.get("gt") or {}
        if "gt_err" not in s or gt.get("R") is None or meta["normalisation"]["kind"] != "intrinsics":
            return self._skip("no_gt")
        R, t = np.asarray(gt["R"], np.float64), np.asarray(gt["t"], np.float64)
        E = essential(R, t)
        err = s["gt_err"].astype(np.float32)
        n_have, n = len(x), self.conf.num_corr
        rng = self._rng(s["__key__"])
        idx = None
        if n == 0:
            pass  # evaluation on the stored putative set
        elif n_have >= n:
            idx = np.sort(rng.choice(n_have, n, replace=False))
            x, err = x[idx], err[idx]
        else:  # pad with random correspondences inside the data's range, labelled exactly under E
            lo, hi = x.min(0), x.max(0)
            pad = (lo + (hi - lo) * rng.random((n - n_have, 4))).astype(np.float32)
            x = np.concatenate([x, pad])
            err = np.concatenate([err, sym_epi_rows(pad, E).astype(np.float32)])
        out = {"corr": torch.from_numpy(x), "gt_err": torch.from_numpy(err),
               "R": torch.from_numpy(R.astype(np.float32)), "t": torch.from_numpy(t.astype(np.float32)),
               "E": torch.from_numpy(E.astype(np.float32)),
               "virt": torch.from_numpy(virtual_correspondences(E, self.conf.virtual)),
               "key": s["__key__"], "source": meta["source"], "url": s.get("__url__") or ""}
        if self.conf.mode == "eval":  # the estimator's inputs as the protocols take them: pixels, K, GT in float64
            out.update(px=self._pixels(s["corr"], x, idx, meta), gt_R=R, gt_t=t, **pose_inputs(meta))
        return out

    @staticmethod
    def _pixels(corr: np.ndarray, x: np.ndarray, idx: np.ndarray | None, meta: dict) -> np.ndarray:
        """(N, 4) float32 original pixels of the N evaluated rows: the stored ones, and for padding
        rows their normalised coordinates taken back through K."""
        px = corr if idx is None else corr[idx]
        if len(px) == len(x):
            return px
        K = [np.asarray(f["K"], np.float64) for f in meta["frames"]]
        pad = x[len(px):].astype(np.float64)
        back = np.c_[pad[:, :2] * K[0][[0, 1], [0, 1]] + K[0][:2, 2], pad[:, 2:] * K[1][[0, 1], [0, 1]] + K[1][:2, 2]]
        return np.concatenate([px, back.astype(np.float32)])
