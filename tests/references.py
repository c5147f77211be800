"""The reference procedures, written here from each project's code (read, not copied) with exactly
their library calls, arguments and dtypes, so that dcorr's protocols are held against them on
identical inputs (tests/test_conformance.py).

    superglue   magicleap/SuperGluePretrainedNetwork models/utils.py: estimate_pose, compute_pose_error
    loftr       zju3dv/LoFTR src/utils/metrics.py: estimate_pose, relative_pose_error (float32 K, keypoints)
    oanet       zjhthu/OANet core/evaluation.py: eval_decompose, evaluate_R_t (quaternions of
                transformations.quaternion_from_matrix, the eigen-decomposition branch)
    gluefactory cvg/glue-factory robust_estimators/relative_pose/poselib.py (PoseLib with the cameras)

Each returns per pair (err_R, err_t) in degrees, or None for the reference's failure (inf).
"""
from __future__ import annotations

import cv2
import numpy as np


def superglue_like(kpts0, kpts1, K0, K1, thresh: float, conf: float = 0.99999):
    """estimate_pose of SuperGlue and LoFTR: the two differ only in the dtypes their callers pass."""
    if len(kpts0) < 5:
        return None
    f_mean = np.mean([K0[0, 0], K1[1, 1], K0[0, 0], K1[1, 1]])
    norm_thresh = thresh / f_mean
    kpts0 = (kpts0 - K0[[0, 1], [2, 2]][None]) / K0[[0, 1], [0, 1]][None]
    kpts1 = (kpts1 - K1[[0, 1], [2, 2]][None]) / K1[[0, 1], [0, 1]][None]
    E, mask = cv2.findEssentialMat(kpts0, kpts1, np.eye(3), threshold=norm_thresh, prob=conf, method=cv2.RANSAC)
    if E is None:
        return None
    best_num_inliers, ret = 0, None
    for _E in np.split(E, len(E) / 3):
        n, R, t, _ = cv2.recoverPose(_E, kpts0, kpts1, np.eye(3), 1e9, mask=mask)
        if n > best_num_inliers:
            best_num_inliers, ret = n, (R, t[:, 0])
    return ret


def angle_errors(R_gt, t_gt, R, t) -> tuple[float, float]:
    """SuperGlue's compute_pose_error / LoFTR's relative_pose_error: (err_R, err_t) in degrees."""
    n = np.linalg.norm(t) * np.linalg.norm(t_gt)
    err_t = np.rad2deg(np.arccos(np.clip(np.dot(t, t_gt) / n, -1.0, 1.0)))
    err_t = np.minimum(err_t, 180 - err_t)
    cos = np.clip((np.trace(np.dot(R.T, R_gt)) - 1) / 2, -1.0, 1.0)
    return float(np.rad2deg(np.abs(np.arccos(cos)))), float(err_t)


def superglue(p0, p1, K0, K1, R_gt, t_gt):
    """match_pairs.py: keypoints of the resized image (float32 from the network; here as given),
    K scaled to it (float64), thresh = 1 px."""
    ret = superglue_like(p0, p1, np.asarray(K0, np.float64), np.asarray(K1, np.float64), 1.0)
    return None if ret is None else angle_errors(R_gt, t_gt, *ret)


def loftr(p0, p1, K0, K1, R_gt, t_gt):
    """compute_pose_errors: mkpts (float32, original pixels), K float32, RANSAC_PIXEL_THR 0.5."""
    ret = superglue_like(np.asarray(p0, np.float32), np.asarray(p1, np.float32), np.asarray(K0, np.float32),
                         np.asarray(K1, np.float32), 0.5)
    return None if ret is None else angle_errors(R_gt, t_gt, *ret)


def quaternion_from_matrix(R) -> np.ndarray:
    """transformations.py's quaternion_from_matrix(isprecise=False): the eigenvector of the largest
    eigenvalue of the symmetric 4 × 4 matrix of R (Bar-Itzhack), as [w, x, y, z], w ≥ 0."""
    m = np.asarray(R, np.float64)[:3, :3]
    (m00, m01, m02), (m10, m11, m12), (m20, m21, m22) = m
    K = np.array([[m00 - m11 - m22, 0.0, 0.0, 0.0],
                  [m01 + m10, m11 - m00 - m22, 0.0, 0.0],
                  [m02 + m20, m12 + m21, m22 - m00 - m11, 0.0],
                  [m21 - m12, m02 - m20, m10 - m01, m00 + m11 + m22]]) / 3.0
    w, V = np.linalg.eigh(K)
    q = V[[3, 0, 1, 2], np.argmax(w)]
    return -q if q[0] < 0.0 else q


def oanet_errors(R_gt, t_gt, R, t) -> tuple[float, float]:
    """evaluate_R_t in degrees."""
    eps = 1e-15
    t, t_gt = np.ravel(t), np.ravel(t_gt)
    q_gt, q = quaternion_from_matrix(R_gt), quaternion_from_matrix(R)
    q, q_gt = q / (np.linalg.norm(q) + eps), q_gt / (np.linalg.norm(q_gt) + eps)
    err_q = np.arccos(1 - 2 * np.maximum(eps, 1.0 - np.sum(q * q_gt) ** 2))
    t, t_gt = t / (np.linalg.norm(t) + eps), t_gt / (np.linalg.norm(t_gt) + eps)
    err_t = np.arccos(np.sqrt(1 - np.maximum(eps, 1.0 - np.sum(t * t_gt) ** 2)))
    return float(np.degrees(err_q)), float(np.degrees(err_t))


def oanet(x1, x2, R_gt, t_gt, mask=None):
    """eval_decompose(p1s, p2s, dR, dt, mask, method=cv2.RANSAC) on normalised float64 points; None
    stands for its failure (errors π and π/2)."""
    x1, x2 = np.asarray(x1, np.float64), np.asarray(x2, np.float64)
    mask = np.ones(len(x1), bool) if mask is None else np.asarray(mask, bool)
    p1s_good, p2s_good = x1[mask], x2[mask]
    if p1s_good.shape[0] < 5:
        return None
    E, mask_new = cv2.findEssentialMat(p1s_good, p2s_good, method=cv2.RANSAC, threshold=0.001)
    if E is None:
        return None
    num_inlier, best = 0, None
    for _E in np.split(E, len(E) / 3):
        _num_inlier, _R, _t, _ = cv2.recoverPose(_E, p1s_good, p2s_good, mask=mask_new)
        if _num_inlier > num_inlier:
            num_inlier, best = _num_inlier, (_R, _t)
    return None if best is None else oanet_errors(R_gt, t_gt, *best)


def gluefactory_pose(p0, p1, K0, K1, size0, size1, th: float = 1.0):
    """PoseLibRelativePoseEstimator: float32 pixel matches, Camera.to_cameradict() of the scaled
    cameras (float32 tensors' items), {"max_epipolar_error": th}. Returns (R, t) or None."""
    import poselib

    def cam(K, size):
        K = np.asarray(K, np.float32)
        return {"model": "PINHOLE", "width": int(size[0]), "height": int(size[1]),
                "params": [float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2])]}

    M, info = poselib.estimate_relative_pose(np.asarray(p0, np.float32), np.asarray(p1, np.float32), cam(K0, size0),
                                             cam(K1, size1), {"max_epipolar_error": th})
    return None if M is None else (np.asarray(M.R), np.asarray(M.t))
