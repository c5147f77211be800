"""OANet (Zhang et al. 2019), `core/test.py` + `core/evaluation.py`: `eval_decompose` calls
cv2.findEssentialMat(method=RANSAC, threshold=0.001) on the predicted inliers (normalised
coordinates, OpenCV's default prob 0.999), recoverPose on each E candidate with OpenCV's default
cut-off (50 baselines), the candidate with the most inliers wins and none is a failure (errors π and
π/2); `dump_res` reports the mean of the cumulated 5° histogram up to t ("mAP"), bins half-open.
The dumps carry 2000 SIFT matches of the original images: no resize."""
from dcorr.model.conf import PoseConf

from .base import Protocol

PROTOCOL = Protocol(
    name="oanet",
    pose=PoseConf(estimator="opencv-ransac", threshold=1e-3, threshold_px=None, prob=0.999, distance=50.0),
    resize=0,
    table="map",
    reference="zjhthu/OANet core/evaluation.py eval_decompose, core/test.py dump_res",
)
