"""glue-factory (Lindenberger et al.), `gluefactory/eval/megadepth1500.py`: the relative pose by
PoseLib's LO-RANSAC (`estimate_relative_pose`, max_epipolar_error 1 px with the two cameras, so
÷ the mean focal of both), AUC@5/10/20 of max(R, t) errors; MegaDepth-1500 resized to a long side
of 1600 (`posed_images` preprocessing). Needs PoseLib: pip install 'dcorr[poselib]'."""
from dcorr.model.conf import PoseConf

from .base import Protocol

PROTOCOL = Protocol(
    name="gluefactory",
    pose=PoseConf(estimator="poselib", threshold_px=1.0, focal_rule="mean"),
    resize=1600,
    table="auc",
    reference="cvg/glue-factory gluefactory/eval/megadepth1500.py, robust_estimators/relative_pose/poselib.py",
)
