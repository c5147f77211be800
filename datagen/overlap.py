"""Pair overlap from known geometry (for `--pairs overlap`), and the true motion of a pair.

overlap(v0, v1): the share of frame-0 grid pixels (every `step` px, where frame 0's depth is
known) whose 3-D point projects inside frame 1 at a positive depth that agrees, within 3 %, with
frame 1's depth at the nearest pixel. One-directional (frame 0 → frame 1), nearest-pixel depth
look-ups, no edge test: the rule is simple enough to recompute independently (the tests do).
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import numpy as np

from .labels import distort, relative_pose, to_normalised

DEPTH_TOL = 0.03  # relative depth agreement, as the reprojection labels' occlusion test
GRID_STEP = 8  # px between grid samples in frame 0


@dataclass(frozen=True)
class View:
    """What overlap needs of a frame: intrinsics, distortion, world-to-camera pose, size, and its
    depth at integer pixels of the image (NaN unknown)."""

    K: np.ndarray
    T: np.ndarray
    size: tuple[int, int]  # (width, height)
    depth_at: Callable[[np.ndarray], np.ndarray]  # (M, 2) int pixels → (M,) metres
    dist: np.ndarray | None = None


def map_lookup(depth: np.ndarray, px: np.ndarray) -> np.ndarray:
    """Nearest-pixel values of a map at (M, 2) pixel coordinates; NaN outside or where unknown."""
    h, w = depth.shape
    xi, yi = np.rint(px[:, 0]).astype(np.int64), np.rint(px[:, 1]).astype(np.int64)
    inside = (xi >= 0) & (xi < w) & (yi >= 0) & (yi < h)
    out = np.full(len(px), np.nan)
    out[inside] = depth[yi[inside], xi[inside]]
    out[out <= 0] = np.nan
    return out


def view_of_frame(f) -> View | None:
    """A View of a decoded Frame that knows K, pose and depth; None otherwise."""
    if f.K is None or f.pose is None or f.depth is None:
        return None
    K, dist, DK = np.asarray(f.K), f.dist, f.depth_K

    def depth_at(px):
        dpx = px if DK is None else to_normalised(px, K, dist) * np.array([DK[0, 0], DK[1, 1]]) + DK[:2, 2]
        return map_lookup(f.depth, dpx)

    return View(K, np.asarray(f.pose), tuple(f.orig_size), depth_at, dist)


def grid(size: tuple[int, int], step: int = GRID_STEP) -> np.ndarray:
    w, h = size
    xs, ys = np.meshgrid(np.arange(step // 2, w, step), np.arange(step // 2, h, step))
    return np.c_[xs.ravel(), ys.ravel()].astype(np.float64)


def reproject(v0: View, v1: View, step: int = GRID_STEP):
    """Frame-0 grid → (p0 (M, 2), p1 (M, 2), known (M,), consistent (M,)) where `known` has depth in
    frame 0 and `consistent` lands in frame 1 with agreeing depth."""
    p0 = grid(v0.size, step)
    z0 = v0.depth_at(p0)
    known = np.isfinite(z0)
    R, t = relative_pose(v0.T, v1.T)
    x = to_normalised(p0, v0.K, v0.dist)
    X1 = (np.c_[x, np.ones(len(x))] * np.where(known, z0, 1.0)[:, None]) @ R.T + t
    with np.errstate(divide="ignore", invalid="ignore"):
        xn1 = X1[:, :2] / X1[:, 2:3]
    ahead = known & (X1[:, 2] > 1e-9) & np.isfinite(xn1).all(1)
    p1 = np.full_like(p0, np.nan)
    p1[ahead] = distort(xn1[ahead], v1.K, v1.dist)
    w, h = v1.size
    inside = ahead & (p1[:, 0] >= -0.5) & (p1[:, 0] < w - 0.5) & (p1[:, 1] >= -0.5) & (p1[:, 1] < h - 0.5)
    z1 = np.full(len(p0), np.nan)
    z1[inside] = v1.depth_at(p1[inside])
    with np.errstate(invalid="ignore"):
        consistent = inside & (np.abs(X1[:, 2] - z1) <= DEPTH_TOL * z1)
    return p0, p1, known, consistent


def overlap(v0: View, v1: View, step: int = GRID_STEP) -> float | None:
    """Share of frame-0 grid pixels with known depth that are seen, unoccluded, in frame 1."""
    _, _, known, consistent = reproject(v0, v1, step)
    return float(consistent.sum() / known.sum()) if known.any() else None


def true_motion(corr: np.ndarray, true: np.ndarray, f0, f1) -> float:
    """Median true image motion of a pair in pixels: the GT flow over a grid where both depths and
    poses are known (rotation and translation relative to the scene depth), else the median
    displacement of the GT-true matches."""
    v0, v1 = view_of_frame(f0), view_of_frame(f1)
    if v0 is not None and v1 is not None:
        p0, p1, _, consistent = reproject(v0, v1)
        if consistent.sum() >= 8:
            return float(np.median(np.linalg.norm(p1[consistent] - p0[consistent], axis=1)))
    if not true.any():
        return 0.0
    return float(np.median(np.linalg.norm(corr[true, 2:] - corr[true, :2], axis=1)))
