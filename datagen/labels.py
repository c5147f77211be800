"""Ground-truth errors of correspondences from known geometry.

- epipolar: symmetric epipolar distance on normalised coordinates (the OANet/CLNet label; inlier < 1e-4)
- reprojection: pixel error after lifting with depth and projecting into the other view, with an
  occlusion check; NaN where depth is unknown (unlabelled, never an outlier), +inf when occluded
- homography: transfer error in pixels (planar scenes)
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

EPI_TH = 1e-4
REPROJ_TH_PX = 3.0
HOMOGRAPHY_TH_PX = 3.0


def relative_pose(T1: np.ndarray, T2: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """World-to-camera poses → (R, t) mapping camera-1 coordinates to camera-2: X2 = R X1 + t."""
    R = T2[:3, :3] @ T1[:3, :3].T
    t = T2[:3, 3] - R @ T1[:3, 3]
    return R, t


def skew(v: np.ndarray) -> np.ndarray:
    return np.array([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0]])


def essential(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    return skew(t / np.linalg.norm(t)) @ R


def to_normalised(pts: np.ndarray, K: np.ndarray) -> np.ndarray:
    return (pts.astype(np.float64) - K[:2, 2]) / np.array([K[0, 0], K[1, 1]])


def sym_epipolar(x1: np.ndarray, x2: np.ndarray, E: np.ndarray) -> np.ndarray:
    """Symmetric epipolar distance; x1, x2: (N, 2) normalised coordinates. Float64 throughout."""
    h1 = np.concatenate([x1, np.ones((len(x1), 1))], 1)
    h2 = np.concatenate([x2, np.ones((len(x2), 1))], 1)
    Ex1 = h1 @ E.T
    Etx2 = h2 @ E
    num = np.sum(h2 * Ex1, 1) ** 2
    return num * (1.0 / (Ex1[:, 0] ** 2 + Ex1[:, 1] ** 2 + 1e-15) + 1.0 / (Etx2[:, 0] ** 2 + Etx2[:, 1] ** 2 + 1e-15))


def epipolar_error(corr: np.ndarray, K1, K2, R, t) -> np.ndarray:
    return sym_epipolar(to_normalised(corr[:, :2], K1), to_normalised(corr[:, 2:], K2), essential(R, t))


def sample_depth(depth: np.ndarray, pts: np.ndarray, rel_tol: float = 0.03) -> np.ndarray:
    """Nearest-pixel depth at pts (N, 2); NaN outside the map, where unknown, or on a depth edge
    (3×3 neighbourhood spread above rel_tol: the keypoint may belong to either surface)."""
    H, W = depth.shape
    xi, yi = np.rint(pts[:, 0]).astype(int), np.rint(pts[:, 1]).astype(int)
    inside = (xi >= 0) & (xi < W) & (yi >= 0) & (yi < H)
    out = np.full(len(pts), np.nan)
    if not inside.any():
        return out
    pad = np.pad(depth.astype(np.float64), 1, constant_values=np.nan)
    xs, ys = xi[inside] + 1, yi[inside] + 1
    nb = np.stack([pad[ys + dy, xs + dx] for dy in (-1, 0, 1) for dx in (-1, 0, 1)], 1)
    with np.errstate(invalid="ignore"):
        lo, hi = np.min(nb, 1), np.max(nb, 1)
        edge = ~np.isfinite(lo) | ~np.isfinite(hi) | ((hi - lo) > rel_tol * lo) | (lo <= 0)
    d = nb[:, 4]
    d[edge] = np.nan
    out[inside] = d
    return out


def project_with_depth(pts, depth_vals, K1, K2, R, t):
    """Lift pixels of view 1 with z-depth, move to view 2, project. Returns (pixels (N, 2), z in view 2)."""
    x = to_normalised(pts, K1)
    X1 = np.concatenate([x, np.ones((len(x), 1))], 1) * depth_vals[:, None]
    X2 = X1 @ R.T + t
    with np.errstate(divide="ignore", invalid="ignore"):
        uv = X2[:, :2] / X2[:, 2:3]
    return uv * np.array([K2[0, 0], K2[1, 1]]) + K2[:2, 2], X2[:, 2]


def _one_way(p1, p2, depth1, depth2, K1, K2, R, t, occ_tol):
    z1 = sample_depth(depth1, p1)
    proj, z2 = project_with_depth(p1, z1, K1, K2, R, t)
    err = np.linalg.norm(proj - p2, axis=1)
    H, W = depth2.shape
    with np.errstate(invalid="ignore"):
        outside = (z2 <= 0) | (proj[:, 0] < -0.5) | (proj[:, 0] > W - 0.5) | (proj[:, 1] < -0.5) | (proj[:, 1] > H - 0.5)
    seen = sample_depth(depth2, np.where(np.isfinite(proj), proj, -10))
    with np.errstate(invalid="ignore"):
        occluded = z2 > seen * (1 + occ_tol)
    err = np.where(outside | occluded, np.inf, err)
    err[~np.isfinite(z1)] = np.nan
    # in view but unknown depth there: the occlusion test cannot be done → unlabelled
    err[~outside & ~np.isfinite(seen) & np.isfinite(z1)] = np.nan
    return err


def reprojection_error(corr, K1, K2, R, t, depth1, depth2, occ_tol: float = 0.03) -> np.ndarray:
    """max of the 1→2 and 2→1 reprojection errors where both are labelled, else whichever is.
    +inf = the true point is occluded or out of view in the other image (the match must be wrong)."""
    e12 = _one_way(corr[:, :2], corr[:, 2:], depth1, depth2, K1, K2, R, t, occ_tol)
    Rb = R.T
    e21 = _one_way(corr[:, 2:], corr[:, :2], depth2, depth1, K2, K1, Rb, -Rb @ t, occ_tol)
    return np.where(np.isnan(e12), e21, np.where(np.isnan(e21), e12, np.maximum(e12, e21))).astype(np.float64)


def homography_error(corr: np.ndarray, H: np.ndarray) -> np.ndarray:
    """Transfer error |H x1 − x2| in pixels."""
    h1 = np.concatenate([corr[:, :2].astype(np.float64), np.ones((len(corr), 1))], 1) @ H.T
    return np.linalg.norm(h1[:, :2] / h1[:, 2:3] - corr[:, 2:], axis=1)


@dataclass
class Labels:
    kind: str  # 'reprojection' | 'epipolar' | 'homography'
    err: np.ndarray  # (N,) error of `kind` (NaN = unlabelled)
    inlier: np.ndarray  # (N,) bool
    labelled: np.ndarray  # (N,) bool
    epi: np.ndarray | None  # (N,) symmetric epipolar distance (when pose known)


def label_pair(corr, f0, f1) -> tuple[Labels | None, dict]:
    """Labels from what both frames know (pose, depth). Returns (labels or None, geometry for meta)."""
    if f0.pose is None or f1.pose is None or f0.K is None or f1.K is None:
        return None, {}
    R, t = relative_pose(f0.pose, f1.pose)
    geo = {"R": R.tolist(), "t": t.tolist()}
    tn = np.linalg.norm(t)
    epi = epipolar_error(corr, f0.K, f1.K, R, t) if tn > 1e-5 else None
    if f0.depth is not None and f1.depth is not None:
        err = reprojection_error(corr, f0.K, f1.K, R, t, f0.depth, f1.depth)
        labelled = ~np.isnan(err)
        return Labels("reprojection", err, labelled & (err < REPROJ_TH_PX), labelled, epi), geo
    if epi is None:  # pure rotation: the epipolar label is undefined
        return None, geo
    return Labels("epipolar", epi, epi < EPI_TH, np.ones(len(epi), bool), epi), geo
