"""LoFTR (Sun et al. 2021), `src/utils/metrics.py` + its test loaders, line by line:
- images: MegaDepth-1500 resized to a long side of 840 (`get_resized_wh`, enlarging smaller ones;
  sides floored to multiples of 8), ScanNet-1500 at 640 × 480; matches are scaled back to the
  original image (`* scale0`) and K is the original's, so the 0.5 px threshold
  (`RANSAC_PIXEL_THR`) counts original pixels.
- `estimate_pose`: keypoints and K are float32 tensors' arrays, so the normalisation
  `(kpts − K[[0, 1], [2, 2]]) / K[[0, 1], [0, 1]]` runs in float32; `ransac_thr = 0.5 / np.mean([K0[0, 0],
  K1[1, 1], K0[0, 0], K1[1, 1]])`; `cv2.findEssentialMat(…, np.eye(3), threshold=ransac_thr,
  prob=0.99999, method=cv2.RANSAC)` — no maxIters (`RANSAC_MAX_ITERS` is read nowhere): OpenCV's
  1 000; `recoverPose(_E, …, np.eye(3), 1e9, mask=mask)` per candidate with the one mask array,
  the most inliers wins; E None or fewer than 5 matches: inf.
- errors: `relative_pose_error` (the same formulas as SuperGlue's), `error_auc` (trapezoid)."""
from dcorr.model.conf import PoseConf

from .base import Protocol

PROTOCOL = Protocol(
    name="loftr",
    pose=PoseConf(estimator="opencv-ransac", threshold_px=0.5, prob=0.99999, max_iters=0, distance=50.0,
                  focal_rule="fx0fy1", precision="float32", px_units="original"),
    resize=840,  # MegaDepth-1500 (ScanNet-1500: --resize 640, imported at 640 × 480)
    upscale=True,
    resize_interp="linear",
    table="auc",
    reference="zju3dv/LoFTR src/utils/metrics.py estimate_pose, relative_pose_error, error_auc",
    matcher_side={"loftr-outdoor": 840, "loftr-indoor": 840},  # LoFTR's MegaDepth test size
)
