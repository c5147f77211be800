"""SuperGlue (Sarlin et al. 2020), `match_pairs.py` / `models/utils.py`: `estimate_pose` runs
cv2.findEssentialMat(RANSAC, prob 0.99999) on K-normalised keypoints at 1 px ÷ mean(fx₀, fy₁, fx₀,
fy₁), then recoverPose on every E candidate, keeping the one with the most inliers (their
positional 1e9 binds to the overload without a cut-off, so OpenCV's default 50 applies: see
model/pose.py); `pose_auc` integrates the recall curve (trapezoid). ScanNet at 640 × 480, YFCC at
a long side of 1600 (`--resize` on `dcorr import pairs`)."""
from dcorr.model.conf import PoseConf

from .base import Protocol

PROTOCOL = Protocol(
    name="superglue",
    pose=PoseConf(estimator="opencv-ransac", threshold_px=1.0, prob=0.99999, distance=50.0, focal_rule="fx0fy1"),
    resize=1600,  # YFCC: --resize 1600 (ScanNet: imported at 640 × 480 with `import pairs --resize`, below it)
    table="auc",
    reference="magicleap/SuperGluePretrainedNetwork models/utils.py estimate_pose, pose_auc",
)
