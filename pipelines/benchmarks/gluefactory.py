"""glue-factory (Lindenberger et al.), `gluefactory/eval/megadepth1500.py`, line by line:
- images: `posed_images` preprocessing resizes the long side to 1600 (the LightGlue configs'
  `preprocessing.resize: 1600`, enlarging smaller images) and scales the camera with it
  (`Camera.scale`); the matcher runs at that size.
- `eval_relative_pose_robust` → `PoseLibRelativePoseEstimator`: `poselib.estimate_relative_pose(
  pts0, pts1, camera0.to_cameradict(), camera1.to_cameradict(), {"max_epipolar_error": 1.0})` —
  float32 pixel matches of the resized images, PINHOLE cameras [fx, fy, cx, cy]; PoseLib itself
  divides the pixel threshold by its cameras' focals; every other option PoseLib's default;
  `success = M is not None`, a failure: inf.
- errors: `relative_pose_error` (SuperGlue's formulas; glue-factory evaluates them in float32 torch,
  dcorr in float64: equal to ~1e-5° except for errors under ~0.02°, where float32's arccos steps);
  AUC (trapezoid) at 5 / 10 / 20°. Needs PoseLib: pip install 'dcorr[poselib]'."""
from dcorr.model.conf import PoseConf

from .base import Protocol

PROTOCOL = Protocol(
    name="gluefactory",
    pose=PoseConf(estimator="poselib", threshold_px=1.0, focal_rule="mean", precision="float32", px_units="input"),
    resize=1600,
    upscale=True,
    table="auc",
    reference="cvg/glue-factory gluefactory/eval/megadepth1500.py, eval/utils.py eval_relative_pose_robust, "
              "robust_estimators/relative_pose/poselib.py",
    matcher_side={"lightglue-disk": 1600, "lightglue-aliked": 1600},  # glue-factory runs them at 1600
)
