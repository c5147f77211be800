"""Trivial predictors of CorrMAE's task: given the visible correspondences and one keypoint of each
masked correspondence, predict its other keypoint. A pre-trained encoder that does not beat these
has not learned the geometry the task is about (it may still have memorised a scene).

Each predictor maps (visible source keypoints (V, 2), visible target keypoints (V, 2), masked
source keypoints (Q, 2)) → predicted masked target keypoints (Q, 2). Branch A of CorrMAE predicts
image-A keypoints from image-B ones (source = B, target = A); branch B the other way round.

  mean          the mean of the visible targets
  copy_nearest  the target of the visible correspondence whose source is nearest
  affine        a global affine map source → target, least squares over the visible set
  homography    a global homography source → target (OpenCV DLT, all visible points; no RANSAC:
                the sets are GT inliers), the affine where the DLT is degenerate
  local_affine  an affine map per query from its k nearest visible correspondences (by source)
"""
from __future__ import annotations

import numpy as np

PREDICTORS = ("mean", "copy_nearest", "affine", "homography", "local_affine")
LOCAL_K = 8  # neighbours of the local affine (the review's "8 nearest visible")


def _nearest(vis_src: np.ndarray, q: np.ndarray, k: int) -> np.ndarray:
    """Indices (Q, k) of the k visible sources nearest each query (ascending distance)."""
    d = ((q[:, None, :] - vis_src[None]) ** 2).sum(-1)
    k = min(k, len(vis_src))
    idx = np.argpartition(d, k - 1, axis=1)[:, :k]
    order = np.take_along_axis(d, idx, 1).argsort(1)
    return np.take_along_axis(idx, order, 1)


def _lift(x: np.ndarray) -> np.ndarray:
    return np.concatenate([x, np.ones(x.shape[:-1] + (1,), x.dtype)], -1)


def mean(vis_src, vis_dst, q):
    return np.broadcast_to(vis_dst.mean(0), q.shape).copy()


def copy_nearest(vis_src, vis_dst, q):
    return vis_dst[_nearest(vis_src, q, 1)[:, 0]]


def affine(vis_src, vis_dst, q):
    w, *_ = np.linalg.lstsq(_lift(vis_src), vis_dst, rcond=None)  # (3, 2)
    return _lift(q) @ w


def homography(vis_src, vis_dst, q):
    import cv2

    H = None
    if len(vis_src) >= 4:
        try:
            H, _ = cv2.findHomography(vis_src.astype(np.float64), vis_dst.astype(np.float64), 0)
        except cv2.error:
            H = None
    if H is None or not np.isfinite(H).all():
        return affine(vis_src, vis_dst, q)
    p = _lift(q.astype(np.float64)) @ H.T
    z = p[:, 2:]
    ok = np.abs(z[:, 0]) > 1e-12
    out = affine(vis_src, vis_dst, q).astype(np.float64)
    out[ok] = p[ok, :2] / z[ok]
    return out


def local_affine(vis_src, vis_dst, q, k: int = LOCAL_K):
    """Per query: least squares on its k nearest (pseudo-inverse: a collinear set gets the
    minimum-norm fit instead of an error)."""
    nb = _nearest(vis_src, q, k)  # (Q, k)
    X, Y = _lift(vis_src[nb].astype(np.float64)), vis_dst[nb].astype(np.float64)  # (Q, k, 3), (Q, k, 2)
    w = np.linalg.pinv(X) @ Y  # (Q, 3, 2)
    return (_lift(q.astype(np.float64))[:, None, :] @ w)[:, 0]


FUNCS = {"mean": mean, "copy_nearest": copy_nearest, "affine": affine, "homography": homography,
         "local_affine": local_affine}
assert tuple(FUNCS) == PREDICTORS


def reconstruction_loss(name: str, corr: np.ndarray, masked: np.ndarray, visible: np.ndarray) -> float:
    """rec_a + rec_b of predictor `name` on one masked set, as CorrMAE's loss counts it: the mean
    squared L2 error of the reconstructed A keypoints plus that of the B keypoints.

    corr: (M, 4) [xa, ya, xb, yb]; masked, visible: index arrays into corr."""
    f = FUNCS[name]
    vis, gt = corr[visible].astype(np.float64), corr[masked].astype(np.float64)
    pred_a = f(vis[:, 2:], vis[:, :2], gt[:, 2:])  # branch A: from B keypoints to A keypoints
    pred_b = f(vis[:, :2], vis[:, 2:], gt[:, :2])
    return float(((pred_a - gt[:, :2]) ** 2).sum(-1).mean() + ((pred_b - gt[:, 2:]) ** 2).sum(-1).mean())


__all__ = ["LOCAL_K", "PREDICTORS", "reconstruction_loss"]
