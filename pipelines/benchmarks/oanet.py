"""OANet (Zhang et al. 2019), `core/test.py` + `core/evaluation.py`, line by line:
- inputs: the dumps' normalised `xs` cast to float64 (`test_sample`); the predicted inliers
  (`_mask_before`) go to `eval_decompose`.
- `eval_decompose`: fewer than 5: a failure; `cv2.findEssentialMat(p1s_good, p2s_good,
  method=cv2.RANSAC, threshold=0.001)` — focal 1, principal point 0 (the identity camera), OpenCV's
  default prob 0.999 and 1 000 iterations; `recoverPose(_E, p1s_good, p2s_good, mask=mask_new)` per
  candidate with the one mask array (OpenCV's cut-off 50), the most inliers wins; none: errors
  π and π/2 (a failure, counted as a miss like dcorr's inf).
- `evaluate_R_t`: quaternions by transformations.quaternion_from_matrix's eigenvector method, eps
  floors of 1e-15 (`error_rule="quaternion"`; on the dumps' float32 Rs it differs from SuperGlue's
  trace formula by up to ~1e-3°, Rs being a rotation only to float32 precision).
- `dump_res`: the mean of the cumulated 5° histogram up to t ("mAP"), bins half-open. The dumps
  carry 2000 SIFT matches of the original images: no resize."""
from dcorr.model.conf import PoseConf

from .base import Protocol

PROTOCOL = Protocol(
    name="oanet",
    pose=PoseConf(estimator="opencv-ransac", threshold=1e-3, threshold_px=None, prob=0.999, max_iters=0,
                  distance=50.0, precision="float64", error_rule="quaternion"),
    resize=0,
    table="map",
    reference="zjhthu/OANet core/test.py test_sample, dump_res; core/evaluation.py eval_decompose",
)
