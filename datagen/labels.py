"""Ground-truth errors of correspondences from known geometry.

- epipolar: symmetric epipolar distance on normalised coordinates (the OANet/CLNet label; inlier < 1e-4)
- reprojection: pixel error after lifting with depth and projecting into the other view, with an
  occlusion check; NaN where depth is unknown (unlabelled, never an outlier), +inf when occluded
- homography: transfer error in pixels (planar scenes)
- disparity: rectified pairs with a left disparity map d: error = |(x1 − d, y1) − (x2, y2)| in pixels,
  d interpolated bilinearly at the sub-pixel keypoint, NaN unless all 4 neighbouring pixels are known
  (keypoints are sub-pixel; a nearest-pixel d adds up to half a pixel times the disparity gradient)
Keypoints are undistorted first wherever distortion coefficients are known. Thresholds and the
epipolar distance are the contract's (`dcorr.manifests.geometry`).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from dcorr.manifests.geometry import EPI_TH, PX_TH, REPROJ_TH_PX, essential, skew, sym_epipolar

__all__ = ["EPI_TH", "PX_TH", "REPROJ_TH_PX", "essential", "skew", "sym_epipolar", "label_pair", "Labels"]


def relative_pose(T1: np.ndarray, T2: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """World-to-camera poses → (R, t) mapping camera-1 coordinates to camera-2: X2 = R X1 + t."""
    R = T2[:3, :3] @ T1[:3, :3].T
    t = T2[:3, 3] - R @ T1[:3, 3]
    return R, t


def to_normalised(pts: np.ndarray, K: np.ndarray, dist: np.ndarray | None = None) -> np.ndarray:
    """Pixels → normalised camera coordinates (undistorted when `dist` is given)."""
    pts = pts.astype(np.float64)
    if dist is not None and np.any(dist):
        import cv2

        return cv2.undistortPoints(pts.reshape(-1, 1, 2), K, dist).reshape(-1, 2)
    return (pts - K[:2, 2]) / np.array([K[0, 0], K[1, 1]])


def distort(xn: np.ndarray, K: np.ndarray, dist: np.ndarray | None) -> np.ndarray:
    """Normalised (ideal) coordinates → pixels of the real (distorted) camera."""
    if dist is None or not np.any(dist):
        return xn * np.array([K[0, 0], K[1, 1]]) + K[:2, 2]
    import cv2

    pts = np.c_[xn, np.ones(len(xn))].reshape(-1, 1, 3)
    return cv2.projectPoints(pts, np.zeros(3), np.zeros(3), K, dist)[0].reshape(-1, 2)


def epipolar_error(corr: np.ndarray, K1, K2, R, t, dist1=None, dist2=None) -> np.ndarray:
    return sym_epipolar(to_normalised(corr[:, :2], K1, dist1), to_normalised(corr[:, 2:], K2, dist2), essential(R, t))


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


def _depth_px(pts: np.ndarray, K: np.ndarray, dist, depth_K) -> np.ndarray:
    """Where image pixels fall in the depth map: the same pixels, or via the depth camera's K."""
    if depth_K is None:
        return pts
    return to_normalised(pts, K, dist) * np.array([depth_K[0, 0], depth_K[1, 1]]) + depth_K[:2, 2]


def _one_way(p1, p2, v1, v2, R, t, occ_tol):
    """v = (K, dist, depth, depth_K) of each view. Error in ideal (undistorted) pixels of view 2."""
    K1, d1, D1, DK1 = v1
    K2, d2, D2, DK2 = v2
    z1 = sample_depth(D1, _depth_px(p1, K1, d1, DK1))
    x = to_normalised(p1, K1, d1)
    X2 = (np.c_[x, np.ones(len(x))] * z1[:, None]) @ R.T + t
    with np.errstate(divide="ignore", invalid="ignore"):
        xn2 = X2[:, :2] / X2[:, 2:3]
    z2 = X2[:, 2]
    f2 = np.array([K2[0, 0], K2[1, 1]])
    err = np.linalg.norm((xn2 - to_normalised(p2, K2, d2)) * f2, axis=1)
    proj = distort(np.where(np.isfinite(xn2), xn2, 1e6), K2, d2)  # where the point lands in the real image 2
    Hd, Wd = D2.shape
    with np.errstate(invalid="ignore"):
        dpx = _depth_px(proj, K2, d2, DK2) if DK2 is not None else proj
        outside = (z2 <= 0) | ~np.isfinite(dpx).all(1) | (dpx[:, 0] < -0.5) | (dpx[:, 0] > Wd - 0.5) | \
            (dpx[:, 1] < -0.5) | (dpx[:, 1] > Hd - 0.5)
    seen = sample_depth(D2, np.where(np.isfinite(dpx), dpx, -10))
    with np.errstate(invalid="ignore"):
        occluded = z2 > seen * (1 + occ_tol)
    err = np.where(outside | occluded, np.inf, err)
    err[~np.isfinite(z1)] = np.nan
    # in view but unknown depth there: the occlusion test cannot be done → unlabelled
    err[~outside & ~np.isfinite(seen) & np.isfinite(z1)] = np.nan
    return err


def reprojection_error(corr, K1, K2, R, t, depth1, depth2, occ_tol: float = 0.03, dist1=None, dist2=None,
                       depth_K1=None, depth_K2=None) -> np.ndarray:
    """max of the 1→2 and 2→1 reprojection errors where both are labelled, else whichever is.
    +inf = the true point is occluded or out of view in the other image (the match must be wrong)."""
    v1, v2 = (K1, dist1, depth1, depth_K1), (K2, dist2, depth2, depth_K2)
    e12 = _one_way(corr[:, :2], corr[:, 2:], v1, v2, R, t, occ_tol)
    Rb = R.T
    e21 = _one_way(corr[:, 2:], corr[:, :2], v2, v1, Rb, -Rb @ t, occ_tol)
    return np.where(np.isnan(e12), e21, np.where(np.isnan(e21), e12, np.maximum(e12, e21))).astype(np.float64)


def bilinear(values: np.ndarray, pts: np.ndarray) -> np.ndarray:
    """Bilinear interpolation of a map at (N, 2) sub-pixel points (pixel centres at integers);
    NaN unless all 4 neighbouring pixels are inside and known (finite)."""
    H, W = values.shape
    x, y = pts[:, 0].astype(np.float64), pts[:, 1].astype(np.float64)
    x0, y0 = np.floor(x).astype(np.int64), np.floor(y).astype(np.int64)
    inside = (x0 >= 0) & (y0 >= 0) & (x0 + 1 < W) & (y0 + 1 < H)
    out = np.full(len(pts), np.nan)
    if not inside.any():
        return out
    xi, yi, fx, fy = x0[inside], y0[inside], (x - x0)[inside], (y - y0)[inside]
    v = values.astype(np.float64)
    a, b, c, d = v[yi, xi], v[yi, xi + 1], v[yi + 1, xi], v[yi + 1, xi + 1]
    out[inside] = (a * (1 - fx) + b * fx) * (1 - fy) + (c * (1 - fx) + d * fx) * fy  # NaN if any is NaN
    return out


def disparity_error(corr: np.ndarray, disparity: np.ndarray) -> np.ndarray:
    """Rectified pair: the right point of left pixel (x, y) is (x − d, y), d bilinear. NaN where d is unknown."""
    d = bilinear(disparity, corr[:, :2])
    return np.hypot(corr[:, 2] - (corr[:, 0] - d), corr[:, 3] - corr[:, 1])


def homography_error(corr: np.ndarray, H: np.ndarray) -> np.ndarray:
    """Transfer error |H x1 − x2| in pixels."""
    h1 = np.concatenate([corr[:, :2].astype(np.float64), np.ones((len(corr), 1))], 1) @ H.T
    return np.linalg.norm(h1[:, :2] / h1[:, 2:3] - corr[:, 2:], axis=1)


@dataclass
class Labels:
    kind: str  # 'reprojection' | 'epipolar' | 'homography' | 'disparity'
    err: np.ndarray  # (N,) error of `kind` (NaN = unlabelled)
    inlier: np.ndarray  # (N,) bool
    labelled: np.ndarray  # (N,) bool
    epi: np.ndarray | None  # (N,) symmetric epipolar distance (when pose known)


def label_pair(corr, f0, f1) -> tuple[Labels | None, dict]:
    """Labels from what both frames know. Returns (labels or None, geometry for meta)."""
    if f0.disparity is not None:
        err = disparity_error(corr, f0.disparity)
        lab = ~np.isnan(err)
        return Labels("disparity", err, lab & (err < PX_TH), lab, None), {}
    if f0.extra.get("H") is not None and f1.extra.get("H") is not None and (f0.pose is None or f1.pose is None):
        H = f1.extra["H"] @ np.linalg.inv(f0.extra["H"])  # frame 0 → reference → frame 1
        H = H / H[2, 2] if abs(H[2, 2]) > 1e-12 else H
        err = homography_error(corr, H)
        return Labels("homography", err, err < PX_TH, np.ones(len(err), bool), None), {"H": H.tolist()}
    if f0.pose is None or f1.pose is None or f0.K is None or f1.K is None:
        return None, {}
    R, t = relative_pose(f0.pose, f1.pose)
    geo = {"R": R.tolist(), "t": t.tolist()}
    tn = np.linalg.norm(t)
    epi = epipolar_error(corr, f0.K, f1.K, R, t, f0.dist, f1.dist) if tn > 1e-5 else None
    if f0.depth is not None and f1.depth is not None:
        err = reprojection_error(corr, f0.K, f1.K, R, t, f0.depth, f1.depth, dist1=f0.dist, dist2=f1.dist,
                                 depth_K1=f0.depth_K, depth_K2=f1.depth_K)
        labelled = ~np.isnan(err)
        return Labels("reprojection", err, labelled & (err < REPROJ_TH_PX), labelled, epi), geo
    if epi is None:  # pure rotation: the epipolar label is undefined
        return None, geo
    return Labels("epipolar", epi, epi < EPI_TH, np.ones(len(epi), bool), epi), geo
