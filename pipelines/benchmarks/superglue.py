"""SuperGlue (Sarlin et al. 2020), `match_pairs.py` + `models/utils.py`, line by line:
- images: `read_image` resizes with `process_resize` (one number: the long side to it, enlarging
  smaller images; `--resize 1600` on YFCC, `--resize 640 480` on ScanNet) and scales K by
  `scale_intrinsics`; the threshold is 1 px of that resized image (`thresh = 1.`).
- `estimate_pose`: keypoints (float32) minus K's c over K's f (float64 K: float64 result);
  `norm_thresh = thresh / np.mean([K0[0, 0], K1[1, 1], K0[0, 0], K1[1, 1]])`;
  `cv2.findEssentialMat(kpts0, kpts1, np.eye(3), threshold=norm_thresh, prob=0.99999,
  method=cv2.RANSAC)` — no maxIters: OpenCV's 1 000; `recoverPose(_E, kpts0, kpts1, np.eye(3), 1e9,
  mask=mask)` on every candidate with the one mask array (1e9 binds to the overload without a
  cut-off: OpenCV's 50), the most inliers wins; fewer than 5 matches or no candidate: inf.
- errors: `angle_error_mat` (arccos of (tr(Rᵀ R_gt) − 1) / 2) and `angle_error_vec` with
  min(e, 180 − e); `pose_auc` (trapezoid) at 5 / 10 / 20°."""
from dcorr.model.conf import PoseConf

from .base import Protocol

PROTOCOL = Protocol(
    name="superglue",
    pose=PoseConf(estimator="opencv-ransac", threshold_px=1.0, prob=0.99999, max_iters=0, distance=50.0,
                  focal_rule="fx0fy1", precision="float64", px_units="input"),
    resize=1600,  # YFCC (ScanNet: --resize 640, its images imported at 640 × 480)
    upscale=True,
    resize_interp="linear",
    table="auc",
    reference="magicleap/SuperGluePretrainedNetwork match_pairs.py, models/utils.py estimate_pose, pose_auc",
)
