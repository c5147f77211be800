"""LoFTR (Sun et al. 2021), `src/utils/metrics.py`: `estimate_pose` with cv2.findEssentialMat(RANSAC,
prob 0.99999) at 0.5 px ÷ mean(fx₀, fy₁, fx₀, fy₁), recoverPose on each E candidate, most inliers
wins (OpenCV's default cut-off 50 in effect, as in SuperGlue's code: see model/pose.py);
AUC@5/10/20 by the trapezoid rule. ScanNet-1500 at 640 × 480; MegaDepth-1500 at a long side of 840
(LoFTR's test config)."""
from dcorr.model.conf import PoseConf

from .base import Protocol

PROTOCOL = Protocol(
    name="loftr",
    pose=PoseConf(estimator="opencv-ransac", threshold_px=0.5, prob=0.99999, distance=50.0, focal_rule="fx0fy1"),
    resize=840,  # MegaDepth-1500 (ScanNet-1500: imported at 640 × 480, below it)
    table="auc",
    reference="zju3dv/LoFTR src/utils/metrics.py estimate_pose, error_auc",
)
