"""The value rules of the sample contract: what the codec refuses besides wrong dtypes and shapes.
A NaN correspondence, a negative epipolar distance, a singular K or a rotation that is not one
would train or label silently wrong (NaN losses, every label flipped), so they never get past the
decoder (the loader counts them as refused samples, `verify` names key and member) nor the encoder.

    corr       finite; |x|, |y| ≤ LIMIT_SIDES × the frame's long side (keypoints are image pixels)
    score      finite
    kept       bool (dtype-checked by the codec)
    gt_err     finite, ≥ 0 (every putative has one when the pose is known)
    gt_reproj  ≥ 0, NaN (unlabelled: unknown depth) or +inf (occluded / out of view)
    gt_px      ≥ 0, NaN (unlabelled) or +inf
    meta       frame sizes integers in [1, MAX_SIDE]; K (when given) finite, fx, fy in [1e-3, 1e7] px,
               last row 0 0 1; distortion finite; gt.R a rotation (RRᵀ = I, det 1 within 1e-3); gt.t
               three finite numbers, with ‖t‖ > 1e-5 wherever gt_err (epipolar distances) is given;
               gt.H a finite invertible 3×3
"""
from __future__ import annotations

import numbers

import numpy as np

from .errors import SampleError

LIMIT_SIDES = 4.0
MIN_BASELINE = 1e-5  # ‖t‖ at or below it: no epipolar geometry (the field drops such pairs)
MAX_SIDE = 1 << 17


def _is_num(x) -> bool:
    return type(x) in (float, int) or (isinstance(x, numbers.Real) and not isinstance(x, bool))


def _num_matrix(v, shape: tuple[int, ...], what: str, key: str) -> np.ndarray:
    rows = v if len(shape) == 2 and isinstance(v, list) else [v]
    if not isinstance(v, list) or not all(isinstance(r, list) and all(_is_num(x) for x in r) for r in rows):
        raise SampleError(f"{key}: meta.json {what} is not a matrix of numbers")
    try:
        a = np.array(v, np.float64)
    except ValueError:  # ragged
        a = None
    if a is None or a.shape != shape or not np.isfinite(a).all():
        raise SampleError(f"{key}: meta.json {what} is not a finite {'×'.join(map(str, shape))} matrix")
    return a


MIN_FOCAL, MAX_FOCAL = 1e-3, 1e7  # focal lengths in pixels (normalised dumps carry 1; a 100 MP tele lens ~1e5)


def intrinsics_problem(K) -> str | None:
    """Why K (3 × 3) is not a camera's intrinsics, or None: finite, fx and fy in [1e-3, 1e7] px, the
    principal point within 1e7 px, last row 0 0 1, no skew row below the diagonal."""
    K = np.asarray(K, np.float64)
    if K.shape != (3, 3) or not np.isfinite(K).all():
        return "K is not a finite 3 × 3 matrix"
    if not (MIN_FOCAL <= K[0, 0] <= MAX_FOCAL and MIN_FOCAL <= K[1, 1] <= MAX_FOCAL):
        return f"K's focal lengths {K[0, 0]:g}, {K[1, 1]:g} are outside [{MIN_FOCAL:g}, {MAX_FOCAL:g}] px"
    if abs(K[0, 2]) > MAX_FOCAL or abs(K[1, 2]) > MAX_FOCAL or not np.allclose(K[2], [0, 0, 1]) or K[1, 0] or K[2, 0]:
        return "K is not an intrinsics matrix (principal point, last row 0 0 1)"
    return None


def rotation_problem(R) -> str | None:
    """Why R is not a rotation (to 1e-3: float32-stored ones are), or None."""
    R = np.asarray(R, np.float64)
    if R.shape != (3, 3) or not np.isfinite(R).all():
        return "R is not a finite 3 × 3 matrix"
    if np.abs(R @ R.T - np.eye(3)).max() > 1e-3 or abs(np.linalg.det(R) - 1) > 1e-3:
        return "R is not a rotation"
    return None


def translation_problem(t) -> str | None:
    """Why t cannot give a direction to score or an epipolar geometry (not finite, ‖t‖ ≤ 1e-5), or None."""
    t = np.asarray(t, np.float64).ravel()
    if t.shape != (3,) or not np.isfinite(t).all():
        return "t is not three finite numbers"
    if np.linalg.norm(t) <= MIN_BASELINE:
        return f"‖t‖ ≤ {MIN_BASELINE:g}: no baseline, no direction to score"
    return None


def check_pose_and_intrinsics(R, *Ks) -> str | None:
    """The first problem of a relative rotation and the intrinsics of its cameras, or None."""
    return rotation_problem(R) or next((p for p in map(intrinsics_problem, Ks) if p), None)


def check_frame(key: str, f: dict) -> None:
    size = f.get("size")
    if not (isinstance(size, list) and len(size) == 2 and all(isinstance(v, int) and not isinstance(v, bool)
                                                              and 0 < v <= MAX_SIDE for v in size)):
        raise SampleError(f"{key}: meta.json frame size {size!r} is not [width, height] in pixels")
    if f.get("K") is not None:
        why = intrinsics_problem(_num_matrix(f["K"], (3, 3), "frame K", key))
        if why:
            raise SampleError(f"{key}: meta.json frame {why}")
    if f.get("dist") is not None:
        d = f["dist"]
        if not isinstance(d, list) or not all(isinstance(x, numbers.Real) and np.isfinite(x) for x in d):
            raise SampleError(f"{key}: meta.json frame dist is not a list of finite numbers")


def check_gt(key: str, gt: dict) -> None:
    if gt.get("R") is not None:
        if rotation_problem(_num_matrix(gt["R"], (3, 3), "gt.R", key)):
            raise SampleError(f"{key}: meta.json gt.R is not a rotation")
    if gt.get("t") is not None:
        _num_matrix(gt["t"], (3,), "gt.t", key)
    if gt.get("H") is not None:
        H = _num_matrix(gt["H"], (3, 3), "gt.H", key)
        if abs(np.linalg.det(H)) < 1e-12:
            raise SampleError(f"{key}: meta.json gt.H is singular")


def check_meta(key: str, meta: dict) -> None:
    for f in meta["frames"]:
        check_frame(key, f)
    check_gt(key, meta["gt"])


def _fail(key: str, name: str, a: np.ndarray, bad: np.ndarray, what: str):
    i = int(np.flatnonzero(bad.ravel())[0])
    raise SampleError(f"{key}: {name}.npy: {int(bad.sum())} value(s) {what} (first: {float(a.ravel()[i])!r})")


def check_arrays(key: str, arrays: dict, meta: dict) -> None:
    """The value rules for the decoded arrays of one sample (meta already checked)."""
    corr = arrays["corr"]
    if not np.all(np.isfinite(corr)):
        _fail(key, "corr", corr, ~np.isfinite(corr), "not finite")
    side = max(max(f["size"]) for f in meta["frames"])
    far = np.abs(corr) > LIMIT_SIDES * side
    if far.any():
        _fail(key, "corr", corr, far, f"beyond {LIMIT_SIDES:g}× the image side")
    if "score" in arrays and not np.all(np.isfinite(arrays["score"])):
        _fail(key, "score", arrays["score"], ~np.isfinite(arrays["score"]), "not finite")
    with np.errstate(invalid="ignore"):
        if "gt_err" in arrays:
            e = arrays["gt_err"]
            bad = ~np.isfinite(e) | (e < 0)
            if bad.any():
                _fail(key, "gt_err", e, bad, "not a finite distance ≥ 0")
            t = (meta.get("gt") or {}).get("t")
            if t is None or float(np.linalg.norm(np.asarray(t, np.float64))) <= MIN_BASELINE:
                raise SampleError(f"{key}: gt_err.npy (epipolar distances) with gt.t {t!r}: no baseline, no epipolar "
                                  "geometry (E = [t]×R = 0)")
        for name in ("gt_reproj", "gt_px"):
            if name in arrays:
                e = arrays[name]
                bad = (e < 0) | np.isneginf(e)
                if bad.any():
                    _fail(key, name, e, bad, "negative (NaN = unlabelled, inf = occluded are the only others)")
