"""Relative pose from correspondences: the one estimator `eval`, `ablate` and `benchmark` use.

Every estimate is a `PoseEstimate`: R and t, or a failure with its reason (fewer than 5 matches,
no model, OpenCV's exception message, no E candidate with a point in front of both cameras, …).
A failure is an outcome that tables count, never an uncounted infinite error.

`estimate_pixels` is the call a protocol's reference code makes, from pixels: the matches and K are
taken into the threshold's pixels (`px_units`: the protocol's resized image, or the original),
normalised as the references do, `(x − c) / f` in `precision` (float64; LoFTR float32), and handed to

  opencv-usac    cv2.findEssentialMat with USAC_MAGSAC (MAGSAC++): dcorr's default for eval / ablate
  opencv-ransac  cv2.findEssentialMat with RANSAC, as OANet / CLNet / SuperGlue / LoFTR call it:
                 the normalised threshold, `prob`, and `maxIters` only when max_iters > 0 (the
                 references pass none: OpenCV's default 1 000). OpenCV 5.1's five-point solver
                 raises `solvePoly: Assertion coeffs[n] > DBL_EPSILON` on many real pairs (pyproject
                 excludes 5.1.*; a warning names it when installed anyway); each such pair is a failure
  poselib        PoseLib's LO-RANSAC (`estimate_relative_pose`), optional: pip install 'dcorr[poselib]'.
                 A pixel threshold goes to it as glue-factory passes it: pixel matches, the two PINHOLE
                 cameras, max_epipolar_error in pixels (PoseLib scales it by its cameras' focals); a
                 normalised threshold with identity cameras

Several E candidates (the five-point solver returns up to 10 stacked as a (3k, 3) array) are
resolved as OANet / CLNet / SuperGlue / LoFTR do: recoverPose on each with the estimator's inlier
mask, the same mask array every time (recoverPose narrows it in place to the previous candidate's
cheirality inliers, and the next candidate is counted within it), keeping the candidate with the
most points in front of both cameras; none with any is a failure. `distance` is recoverPose's
triangulation cut-off: OpenCV's default 50 for every protocol (SuperGlue's and LoFTR's positional
1e9 binds to the overload without one; test_pose shows the binding).
"""
from __future__ import annotations

import sys
from dataclasses import dataclass

import cv2
import numpy as np

from .conf import ESTIMATORS, PoseConf

MIN_MATCHES = 5
_WARNED: set[str] = set()


@dataclass(frozen=True)
class PoseEstimate:
    R: np.ndarray | None = None
    t: np.ndarray | None = None
    inliers: int = 0  # matches supporting the chosen candidate (cheirality inliers)
    failure: str | None = None  # why there is no pose; None when R, t are set

    @property
    def ok(self) -> bool:
        return self.failure is None


def failed(reason: str) -> PoseEstimate:
    return PoseEstimate(failure=reason)


def _cv_message(e: cv2.error) -> str:
    """The one informative line of an OpenCV exception (its `error: (-215:…) …` line)."""
    lines = [ln.strip() for ln in str(e).splitlines() if ln.strip()]
    return "opencv: " + (next((ln for ln in lines if "error:" in ln), lines[-1] if lines else "error")[:200])


def warn_broken_opencv(version: str = cv2.__version__) -> bool:
    """One line on stderr, once, when the installed OpenCV is a 5.1 release (its RANSAC five-point
    solver raises on most real pairs that every other release solves)."""
    if not version.startswith("5.1.") or version in _WARNED:
        return False
    _WARNED.add(version)
    print(f"warning: OpenCV {version}'s RANSAC five-point solver raises `solvePoly … > DBL_EPSILON` on many real "
          "pairs (each becomes a counted failure); install opencv-contrib-python-headless!=5.1.* (dcorr's pyproject "
          "excludes it)", file=sys.stderr)
    return True


def best_candidate(E: np.ndarray, x1: np.ndarray, x2: np.ndarray, mask: np.ndarray | None,
                   distance: float = 50.0) -> PoseEstimate:
    """The E candidate (rows of a (3k, 3) stack) with the most cheirality inliers, every candidate's
    recoverPose given the same mask array (narrowed in place, as the references pass theirs)."""
    if E is None or E.ndim != 2 or E.shape[1] != 3 or E.shape[0] < 3 or E.shape[0] % 3:
        return failed("no essential matrix")
    if not np.all(np.isfinite(E)):
        return failed("non-finite essential matrix")
    m = np.ones((len(x1), 1), np.uint8) if mask is None else np.ascontiguousarray((np.asarray(mask).reshape(-1, 1) > 0)
                                                                                  .astype(np.uint8))
    best = None
    for Ei in np.split(E.astype(np.float64), E.shape[0] // 3):
        try:
            n, R, t, _, _ = cv2.recoverPose(Ei, x1, x2, np.eye(3), distanceThresh=distance, mask=m)
        except cv2.error as e:
            return failed(_cv_message(e))
        if n > 0 and (best is None or n > best.inliers):
            best = PoseEstimate(R, t.ravel(), int(n))
    return best or failed("no E candidate has a point in front of both cameras")


def from_essential(E: np.ndarray | None, x1: np.ndarray, x2: np.ndarray, distance: float = 50.0) -> PoseEstimate:
    """Decompose a given Ê (the pruner's weighted eight-point, 'DLT') on the matches x1 ↔ x2 (N, 2)."""
    if len(x1) < MIN_MATCHES:
        return failed(f"fewer than {MIN_MATCHES} matches ({len(x1)})")
    return best_candidate(None if E is None else np.asarray(E, np.float64).reshape(3, 3),
                          np.asarray(x1, np.float64), np.asarray(x2, np.float64), None, distance)


def _opencv(x1: np.ndarray, x2: np.ndarray, threshold: float, conf: PoseConf) -> PoseEstimate:
    ransac = conf.estimator == "opencv-ransac"
    if ransac:
        warn_broken_opencv()
    kw = {"maxIters": conf.max_iters} if conf.max_iters > 0 else {}
    try:
        E, mask = cv2.findEssentialMat(x1, x2, np.eye(3), method=cv2.RANSAC if ransac else cv2.USAC_MAGSAC,
                                       prob=conf.prob, threshold=threshold, **kw)
    except cv2.error as e:
        return failed(_cv_message(e))
    if E is None:
        return failed("no essential matrix")
    return best_candidate(E, x1, x2, mask, conf.distance)


def _poselib_call(p0, p1, cams, threshold: float) -> PoseEstimate:
    try:
        import poselib
    except ImportError:
        from dcorr.manifests.errors import DcorrError

        raise DcorrError("--estimator poselib needs PoseLib: pip install 'dcorr[poselib]'") from None
    pose, info = poselib.estimate_relative_pose(p0, p1, cams[0], cams[1], {"max_epipolar_error": threshold}, {})
    n = int(info.get("num_inliers", 0))
    if pose is None or n == 0:
        return failed("poselib: no model")
    R, t = np.asarray(pose.R, np.float64), np.asarray(pose.t, np.float64).ravel()
    if not (np.all(np.isfinite(R)) and np.all(np.isfinite(t))) or np.linalg.norm(t) == 0:
        return failed("poselib: degenerate model")
    return PoseEstimate(R, t / np.linalg.norm(t), n)


def _camera(K: np.ndarray, size) -> dict:
    """glue-factory's `Camera.to_cameradict()` of a pinhole camera."""
    return {"model": "PINHOLE", "width": int(size[0]), "height": int(size[1]),
            "params": [float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2])]}


IDENTITY_CAM = {"model": "PINHOLE", "width": 2, "height": 2, "params": [1.0, 1.0, 0.0, 0.0]}


def _checked(x1: np.ndarray, x2: np.ndarray) -> PoseEstimate | None:
    if len(x1) < MIN_MATCHES:
        return failed(f"fewer than {MIN_MATCHES} matches ({len(x1)})")
    if not (np.all(np.isfinite(x1)) and np.all(np.isfinite(x2))):
        return failed("non-finite matches")
    return None


def estimate(x1: np.ndarray, x2: np.ndarray, conf: PoseConf | None = None, focals=None) -> PoseEstimate:
    """Robust relative pose of *normalised* matches x1 ↔ x2 (N, 2), float64; `focals` (fx0, fy0,
    fx1, fy1 in pixels) turn a pixel threshold into normalised units by conf.focal_rule. The
    protocols' path is `estimate_pixels`."""
    conf = conf or PoseConf()
    x1, x2 = np.ascontiguousarray(x1, np.float64).reshape(-1, 2), np.ascontiguousarray(x2, np.float64).reshape(-1, 2)
    bad = _checked(x1, x2)
    if bad is not None:
        return bad
    if conf.estimator not in ESTIMATORS:
        raise ValueError(f"estimator {conf.estimator!r}")
    th = conf.threshold_for(focals)
    if conf.estimator == "poselib":
        return _poselib_call(x1, x2, (IDENTITY_CAM, IDENTITY_CAM), th)
    return _opencv(x1, x2, th, conf)


def protocol_frames(corr: np.ndarray, K, scales=None, conf: PoseConf | None = None):
    """Stored matches (N, 4) in original pixels and their K (2 × (3, 3)) → the pixels and K the
    threshold counts in: the protocol's image (× scales = (sx, sy) per frame, K scaled as SuperGlue's
    scale_intrinsics) or the original (px_units "original"). Returns (p0, p1, K0, K1) in float64."""
    conf = conf or PoseConf()
    p = np.asarray(corr, np.float64).reshape(-1, 4)
    K0, K1 = (np.asarray(k, np.float64).reshape(3, 3) for k in K)
    if scales is None or conf.px_units == "original":
        return p[:, :2], p[:, 2:], K0, K1
    (sx0, sy0), (sx1, sy1) = scales
    return (p[:, :2] * [sx0, sy0], p[:, 2:] * [sx1, sy1], np.diag([sx0, sy0, 1.0]) @ K0, np.diag([sx1, sy1, 1.0]) @ K1)


def normalise(p: np.ndarray, K: np.ndarray, dtype) -> np.ndarray:
    """(x − c) / f, the references' normalisation, in `dtype` (their keypoints' and K's)."""
    p, K = np.asarray(p, dtype), np.asarray(K, dtype)
    return (p - K[[0, 1], [2, 2]][None]) / K[[0, 1], [0, 1]][None]


def estimate_pixels(corr: np.ndarray, K, conf: PoseConf | None = None, scales=None, sizes=None) -> PoseEstimate:
    """The relative pose of pixel matches (N, 4) with intrinsics K (2 × (3, 3)), both of the original
    images, as a protocol's reference code estimates it (module docstring). scales: per frame (sx, sy),
    the protocol's image px per original px; sizes: per frame (w, h) of the original images
    (PoseLib's camera dicts)."""
    conf = conf or PoseConf()
    if conf.estimator not in ESTIMATORS:
        raise ValueError(f"estimator {conf.estimator!r}")
    p0, p1, K0, K1 = protocol_frames(corr, K, scales, conf)
    dtype = np.float32 if conf.precision == "float32" else np.float64
    x1 = np.ascontiguousarray(normalise(p0, K0, dtype))
    x2 = np.ascontiguousarray(normalise(p1, K1, dtype))
    bad = _checked(x1, x2)
    if bad is not None:
        return bad
    if conf.estimator == "poselib" and conf.threshold_px is not None:
        sz = _sizes(sizes, scales if conf.px_units == "input" else None)
        return _poselib_call(np.ascontiguousarray(p0, dtype), np.ascontiguousarray(p1, dtype),
                             (_camera(K0.astype(dtype), sz[0]), _camera(K1.astype(dtype), sz[1])), conf.threshold_px)
    focals = None
    if conf.threshold_px is not None:
        K0d, K1d = K0.astype(dtype), K1.astype(dtype)
        focals = (K0d[0, 0], K0d[1, 1], K1d[0, 0], K1d[1, 1])
    if conf.estimator == "poselib":
        return _poselib_call(x1.astype(np.float64), x2.astype(np.float64), (IDENTITY_CAM, IDENTITY_CAM),
                             conf.threshold)
    return _opencv(x1, x2, _threshold(conf, focals, dtype), conf)


def _threshold(conf: PoseConf, focals, dtype) -> float:
    """The normalised threshold as the references compute it: thresh / np.mean([fx0, fy1, fx0, fy1])
    (SuperGlue, LoFTR; the mean taken in the K's dtype), or the normalised threshold itself."""
    if focals is None:
        return conf.threshold
    fx0, fy0, fx1, fy1 = focals
    group = [fx0, fy1, fx0, fy1] if conf.focal_rule == "fx0fy1" else [fx0, fy0, fx1, fy1]
    return float(conf.threshold_px / np.mean(np.asarray(group, dtype)))


def _sizes(sizes, scales) -> list[tuple[int, int]]:
    sizes = sizes or ((2, 2), (2, 2))
    if scales is None:
        return [tuple(int(v) for v in s) for s in sizes]
    return [(int(round(w * sx)), int(round(h * sy))) for (w, h), (sx, sy) in zip(sizes, scales, strict=True)]


def rotation_error(R_gt: np.ndarray, R: np.ndarray) -> float:
    """SuperGlue's / LoFTR's angle_error_mat: arccos((tr(Rᵀ R_gt) − 1) / 2), clipped, in degrees."""
    cos = (np.trace(np.dot(R.T, R_gt)) - 1) / 2
    return float(np.rad2deg(np.abs(np.arccos(np.clip(cos, -1.0, 1.0)))))


def translation_error(t_gt: np.ndarray, t: np.ndarray) -> float:
    """SuperGlue's angle_error_vec with min(e, 180 − e): the sign of t is not observable from E."""
    a, b = np.ravel(t).astype(np.float64), np.ravel(t_gt).astype(np.float64)
    n = np.linalg.norm(a) * np.linalg.norm(b)
    e = float(np.rad2deg(np.arccos(np.clip(np.dot(a, b) / n, -1.0, 1.0))))
    return min(e, 180.0 - e)


def _quaternion(R: np.ndarray) -> np.ndarray:
    """[w, x, y, z] of R by Bar-Itzhack's method (OANet's transformations.quaternion_from_matrix with
    isprecise=False): the top eigenvector of a symmetric 4 × 4 matrix, so a matrix that is a rotation
    only to float32 precision (the dumps' Rs) still has a quaternion. w ≥ 0."""
    m = np.asarray(R, np.float64)
    tr = np.trace(m)
    sym = np.empty((4, 4))
    sym[0, 0] = tr
    sym[1:, 1:] = m + m.T - tr * np.eye(3)
    sym[0, 1:] = sym[1:, 0] = [m[2, 1] - m[1, 2], m[0, 2] - m[2, 0], m[1, 0] - m[0, 1]]
    w, v = np.linalg.eigh(sym / 3.0)
    q = v[:, np.argmax(w)]
    return -q if q[0] < 0 else q


def quaternion_errors(R_gt: np.ndarray, t_gt: np.ndarray, R: np.ndarray, t: np.ndarray, eps: float = 1e-15):
    """OANet's evaluate_R_t in degrees: 1 − (q·q_gt)² and 1 − (t̂·t̂_gt)², each floored at eps."""
    q, q_gt = _quaternion(R), _quaternion(R_gt)
    q, q_gt = q / (np.linalg.norm(q) + eps), q_gt / (np.linalg.norm(q_gt) + eps)
    a, b = np.ravel(t).astype(np.float64), np.ravel(t_gt).astype(np.float64)
    a, b = a / (np.linalg.norm(a) + eps), b / (np.linalg.norm(b) + eps)
    err_q = np.arccos(1 - 2 * max(eps, 1.0 - float(q @ q_gt) ** 2))
    err_t = np.arccos(np.sqrt(1 - max(eps, 1.0 - float(a @ b) ** 2)))
    return float(np.degrees(err_q)), float(np.degrees(err_t))


def errors(R_gt: np.ndarray, t_gt: np.ndarray, est: PoseEstimate, rule: str = "angle") -> tuple[float, float]:
    """(rotation error, translation-direction error) in degrees by the protocol's formulas ("angle":
    SuperGlue / LoFTR / glue-factory; "quaternion": OANet); (inf, inf) for a failure."""
    if not est.ok:
        return float("inf"), float("inf")
    if rule == "quaternion":
        return quaternion_errors(R_gt, t_gt, est.R, est.t)
    return rotation_error(R_gt, est.R), translation_error(t_gt, est.t)


__all__ = ["ESTIMATORS", "PoseConf", "PoseEstimate", "best_candidate", "errors", "estimate", "estimate_pixels",
           "failed", "from_essential", "normalise", "protocol_frames", "rotation_error", "translation_error",
           "warn_broken_opencv"]
