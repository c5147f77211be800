"""Relative pose from correspondences: the one estimator `eval`, `ablate` and `benchmark` use.

Every estimate is a `PoseEstimate`: R and t, or a failure with its reason (fewer than 5 matches,
no model, OpenCV's exception message, no E candidate with a point in front of both cameras, …).
A failure is an outcome that tables count, never an uncounted infinite error.

Estimators (points in normalised coordinates K⁻¹x, the threshold in the same units):
  opencv-usac    cv2.findEssentialMat with USAC_MAGSAC (MAGSAC++), the default
  opencv-ransac  cv2.findEssentialMat with RANSAC (the estimator OANet / CLNet / SuperGlue / LoFTR
                 evaluate with). OpenCV 5.1 raises `solvePoly: Assertion coeffs[n] > DBL_EPSILON`
                 on many real pairs with it: each such pair is a failure with that message
  poselib        PoseLib's LO-RANSAC (`estimate_relative_pose`, as glue-factory runs it), optional:
                 pip install 'dcorr[poselib]'. Given normalised points and identity cameras,
                 PoseLib's max_epipolar_error is in normalised units, as the others' thresholds

Several E candidates (the five-point solver returns up to 10 stacked as a (3k, 3) array) are
resolved as OANet / CLNet / SuperGlue do: recoverPose on each with the estimator's inlier mask,
keeping the one with the most points that pass the cheirality check, and a failure when none has
any. `distance` is recoverPose's triangulation cut-off (points farther than distance × baseline do
not count): OpenCV's default 50 for every protocol. SuperGlue's and LoFTR's code pass 1e9 as a
fifth positional argument, which OpenCV's Python binding takes as the R output of the overload
without a cut-off (their `n, R, t, _ =` unpacks its 4 results; the overload with distanceThresh
returns 5), so the cut-off in effect there is the default 50 too. Pass distanceThresh= by keyword.
"""
from __future__ import annotations

from dataclasses import dataclass, replace

import cv2
import numpy as np

from .conf import ESTIMATORS, PoseConf

MIN_MATCHES = 5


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


def best_candidate(E: np.ndarray, x1: np.ndarray, x2: np.ndarray, mask: np.ndarray | None,
                   distance: float = 50.0) -> PoseEstimate:
    """The E candidate (rows of a (3k, 3) stack) with the most cheirality inliers among `mask`."""
    if E is None or E.ndim != 2 or E.shape[1] != 3 or E.shape[0] < 3 or E.shape[0] % 3:
        return failed("no essential matrix")
    if not np.all(np.isfinite(E)):
        return failed("non-finite essential matrix")
    m = np.ones((len(x1), 1), np.uint8) if mask is None else (np.asarray(mask).reshape(-1, 1) > 0).astype(np.uint8)
    best = None
    for Ei in np.split(E.astype(np.float64), E.shape[0] // 3):
        try:
            n, R, t, _, _ = cv2.recoverPose(Ei, x1, x2, np.eye(3), distanceThresh=distance, mask=m.copy())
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


def _opencv(x1: np.ndarray, x2: np.ndarray, conf: PoseConf) -> PoseEstimate:
    method = cv2.USAC_MAGSAC if conf.estimator == "opencv-usac" else cv2.RANSAC
    try:
        E, mask = cv2.findEssentialMat(x1, x2, np.eye(3), method=method, prob=conf.prob, threshold=conf.threshold,
                                       maxIters=conf.max_iters)
    except cv2.error as e:
        return failed(_cv_message(e))
    if E is None:
        return failed("no essential matrix")
    return best_candidate(E, x1, x2, mask, conf.distance)


def _poselib(x1: np.ndarray, x2: np.ndarray, conf: PoseConf) -> PoseEstimate:
    try:
        import poselib
    except ImportError:
        from dcorr.manifests.errors import DcorrError

        raise DcorrError("--estimator poselib needs PoseLib: pip install 'dcorr[poselib]'") from None
    cam = {"model": "PINHOLE", "width": 2, "height": 2, "params": [1.0, 1.0, 0.0, 0.0]}
    pose, info = poselib.estimate_relative_pose(x1, x2, cam, cam, {"max_epipolar_error": conf.threshold}, {})
    n = int(info.get("num_inliers", 0))
    if pose is None or n == 0:
        return failed("poselib: no model")
    R, t = np.asarray(pose.R, np.float64), np.asarray(pose.t, np.float64).ravel()
    if not (np.all(np.isfinite(R)) and np.all(np.isfinite(t))) or np.linalg.norm(t) == 0:
        return failed("poselib: degenerate model")
    return PoseEstimate(R, t / np.linalg.norm(t), n)


def estimate(x1: np.ndarray, x2: np.ndarray, conf: PoseConf | None = None, focals=None) -> PoseEstimate:
    """Robust relative pose of normalised matches x1 ↔ x2 (N, 2); `focals` (fx0, fy0, fx1, fy1 in
    pixels) turn a pixel threshold (conf.threshold_px) into normalised units by conf.focal_rule."""
    conf = conf or PoseConf()
    conf = replace(conf, threshold=conf.threshold_for(focals), threshold_px=None)
    x1, x2 = np.ascontiguousarray(x1, np.float64).reshape(-1, 2), np.ascontiguousarray(x2, np.float64).reshape(-1, 2)
    if len(x1) < MIN_MATCHES:
        return failed(f"fewer than {MIN_MATCHES} matches ({len(x1)})")
    if not (np.all(np.isfinite(x1)) and np.all(np.isfinite(x2))):
        return failed("non-finite matches")
    if conf.estimator == "poselib":
        return _poselib(x1, x2, conf)
    if conf.estimator not in ESTIMATORS:
        raise ValueError(f"estimator {conf.estimator!r}")
    return _opencv(x1, x2, conf)


def rotation_error(R_gt: np.ndarray, R: np.ndarray) -> float:
    cos = (np.trace(R @ R_gt.T) - 1) / 2
    return float(np.degrees(np.arccos(np.clip(cos, -1.0, 1.0))))


def translation_error(t_gt: np.ndarray, t: np.ndarray) -> float:
    """Angle between the directions, min(e, 180 − e): the sign of t is not observable from E."""
    a, b = np.ravel(t).astype(np.float64), np.ravel(t_gt).astype(np.float64)
    e = float(np.degrees(np.arctan2(np.linalg.norm(np.cross(a, b)), np.dot(a, b))))
    return min(e, 180.0 - e)


def errors(R_gt: np.ndarray, t_gt: np.ndarray, est: PoseEstimate) -> tuple[float, float]:
    """(rotation error, translation-direction error) in degrees; (inf, inf) for a failure."""
    if not est.ok:
        return float("inf"), float("inf")
    return rotation_error(R_gt, est.R), translation_error(t_gt, est.t)


__all__ = ["ESTIMATORS", "PoseConf", "PoseEstimate", "best_candidate", "errors", "estimate", "failed",
           "from_essential", "rotation_error", "translation_error"]
