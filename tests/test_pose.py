"""The pose estimator (model/pose.py): failures are recorded outcomes with reasons, several E candidates
are resolved as the reference code does, the estimators recover a known pose, and OANet's mAP bins."""
from __future__ import annotations

import cv2
import numpy as np
import pytest

from dcorr.model import pose
from dcorr.model.conf import PoseConf
from dcorr.model.metrics import oanet_map, pose_auc, pose_error, summarise


def scene(seed: int = 0, n: int = 200, noise: float = 1e-4, baseline: float = 1.0):
    """Normalised matches of random points 4–8 m away seen by two cameras (R, unit t)."""
    rng = np.random.default_rng(seed)
    X = rng.uniform([-2, -2, 4], [2, 2, 8], (n, 3))
    R = cv2.Rodrigues(np.array([0.05, 0.1, 0.02]))[0]
    t = np.array([1.0, 0.1, 0.05])
    t = baseline * t / np.linalg.norm(t)
    Y = X @ R.T + t
    x1, x2 = X[:, :2] / X[:, 2:], Y[:, :2] / Y[:, 2:]
    return x1 + rng.normal(0, noise, x1.shape), x2 + rng.normal(0, noise, x2.shape), R, t / np.linalg.norm(t)


def skew(v):
    return np.array([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0]])


@pytest.mark.parametrize("estimator", ["opencv-usac", "opencv-ransac"])
def test_estimators_recover_a_known_pose(estimator):
    x1, x2, R, t = scene()
    est = pose.estimate(x1, x2, PoseConf(estimator=estimator))
    assert est.ok and est.inliers > 190
    assert pose_error(R, t, est) < 1.0


@pytest.mark.extras
def test_poselib_recovers_a_known_pose():
    pytest.importorskip("poselib")
    x1, x2, R, t = scene()
    est = pose.estimate(x1, x2, PoseConf(estimator="poselib"))
    assert est.ok and pose_error(R, t, est) < 1.0


def test_an_opencv_exception_is_a_failure_with_its_message_and_usac_scores_the_pair(monkeypatch):
    """OpenCV 5.1's RANSAC raises `solvePoly: Assertion coeffs[n] > DBL_EPSILON` on many real pairs;
    the old code turned that into an uncounted inf. Now it is a counted failure naming the message,
    and the default estimator (MAGSAC++) still scores the same pair."""
    x1, x2, R, t = scene(1)
    real = cv2.findEssentialMat

    def raising(*a, **kw):
        if kw.get("method") == cv2.RANSAC:
            raise cv2.error("OpenCV(5.1.0) /io/opencv/modules/core/src/mathfuncs.cpp:1594: error: (-215:Assertion "
                            "failed) fabs(coeffs[n]) > DBL_EPSILON in function 'solvePoly'")
        return real(*a, **kw)

    monkeypatch.setattr(cv2, "findEssentialMat", raising)
    bad = pose.estimate(x1, x2, PoseConf(estimator="opencv-ransac"))
    assert not bad.ok and "solvePoly" in bad.failure and bad.failure.startswith("opencv: ")
    good = pose.estimate(x1, x2, PoseConf())
    assert good.ok and pose_error(R, t, good) < 1.0
    pairs = [{"err_dlt": 1.0, "err_ransac": pose_error(R, t, bad), "fail_dlt": None, "fail_ransac": bad.failure,
              "p": 1, "r": 1, "f": 1, "ap": 1.0}] * 3
    s = summarise(pairs)
    assert s["failures_ransac"] == 3 and s["failures_dlt"] == 0
    assert list(s["failure_reasons"]["ransac"].values()) == [3]


def reference_candidates(E, x1, x2, mask):
    """SuperGlue's / LoFTR's loop (models/utils.py estimate_pose), as written there: one mask array
    passed to every recoverPose, which narrows it in place; the most inliers wins."""
    best_num_inliers, ret = 0, None
    for _E in np.split(E, len(E) / 3):
        n, R, t, _ = cv2.recoverPose(_E, x1, x2, np.eye(3), 1e9, mask=mask)
        if n > best_num_inliers:
            best_num_inliers, ret = n, (R, t[:, 0])
    return best_num_inliers, ret


def test_candidates_are_resolved_with_the_references_one_narrowing_mask():
    """Two E candidates stacked as the five-point solver returns them: a wrong one first, the true one
    second. The references pass one mask array to every recoverPose; the first call narrows it to the
    wrong candidate's 100 cheirality inliers, so the true candidate counts 100 too and the first one
    stays (a fresh mask per candidate, dcorr's old call, picked the true one). dcorr now does what
    the references do, candidate for candidate; no candidate with a point in front is a failure."""
    x1, x2, R, t = scene(2, noise=0)
    E_true = skew(t) @ R
    R_w = cv2.Rodrigues(np.array([-1.16, -0.11, -0.62]))[0]
    E_wrong = skew(np.array([-0.73, -0.54, -0.32])) @ R_w
    stack = np.vstack([E_wrong / np.linalg.norm(E_wrong), E_true / np.linalg.norm(E_true)])
    n_wrong = cv2.recoverPose(stack[:3], x1, x2, np.eye(3), distanceThresh=50.0)[0]
    n_true = cv2.recoverPose(stack[3:], x1, x2, np.eye(3), distanceThresh=50.0)[0]
    assert n_true == len(x1) == 200 and n_wrong == 100  # the hand case
    n_ref, (R_ref, t_ref) = reference_candidates(stack, x1, x2, np.ones((len(x1), 1), np.uint8))
    best = pose.best_candidate(stack, x1, x2, None)
    assert best.ok and best.inliers == n_ref == 100
    np.testing.assert_array_equal(best.R, R_ref)
    np.testing.assert_array_equal(best.t, t_ref)
    assert pose_error(R, t, best) > 30  # the references' result here is the wrong candidate
    true_first = pose.best_candidate(stack[[3, 4, 5, 0, 1, 2]], x1, x2, None)
    assert true_first.inliers == 200 and pose_error(R, t, true_first) < 1e-6
    none = pose.best_candidate(stack, x1, x2, None, distance=1e-3)  # every point beyond the cut-off
    assert not none.ok and "in front of both cameras" in none.failure


def test_a_video_like_baseline_is_a_failure_under_the_reference_cutoff():
    """Depth > 50 baselines: OpenCV's recoverPose (OANet's call) counts no point, so the reference
    returns a failure where the first candidate's pose was returned before."""
    x1, x2, R, t = scene(3, noise=0, baseline=0.05)  # points 4–8 m away, 5 cm baseline: > 80 baselines
    E = skew(t) @ R
    assert not pose.from_essential(E, x1, x2, distance=50.0).ok
    assert pose.from_essential(E, x1, x2, distance=1e9).ok  # a larger cut-off counts them


def test_a_positional_cutoff_binds_to_the_overload_without_one():
    """Why every protocol uses the cut-off 50: SuperGlue's / LoFTR's `recoverPose(E, p0, p1, I, 1e9,
    mask=…)` with `n, R, t, _ =` gets the 4-result overload, whose cut-off is OpenCV's default."""
    x1, x2, R, t = scene(3, noise=0, baseline=0.05)
    E = skew(t) @ R
    positional = cv2.recoverPose(E, x1, x2, np.eye(3), 1e9)
    assert len(positional) == 4 and positional[0] == 0  # as with the default cut-off: nothing counted
    assert cv2.recoverPose(E, x1, x2, np.eye(3), distanceThresh=1e9)[0] == len(x1)


def test_few_matches_and_non_finite_input_are_failures_not_exceptions():
    x1, x2, _, _ = scene(4)
    assert pose.estimate(x1[:4], x2[:4]).failure == "fewer than 5 matches (4)"
    x1[0, 0] = np.nan
    assert pose.estimate(x1, x2).failure == "non-finite matches"
    assert pose.from_essential(np.full((3, 3), np.nan), x1[1:], x2[1:]).failure == "non-finite essential matrix"


def test_oanet_map_bins_are_half_open_an_error_of_exactly_20_does_not_count():
    """OANet's dump_res: np.histogram over edges 0, 5, …, 30: [15, 20) holds 19.99, 20.0 lands in
    [20, 25). Hand computation for errors (20.0, 19.99, 4.0, inf): cumulated accuracy per bin
    [.25, .25, .25, .5], mAP@20 = mean = 0.3125 (the old closed last bin counted 20.0: 0.375)."""
    errs = [20.0, 19.99, 4.0, float("inf")]
    assert oanet_map(errs)[2] == pytest.approx(0.3125)
    assert oanet_map([5.0])[0] == 0.0 and oanet_map([4.999])[0] == 1.0
    assert pose_auc([20.0])[2] == pytest.approx(0.0)  # the AUC's curve reaches recall 1 only at 20°


def test_a_pixel_threshold_is_divided_by_the_protocols_focal():
    conf = PoseConf(threshold_px=1.0, focal_rule="fx0fy1")
    assert conf.threshold_for((500.0, 999.0, 999.0, 600.0)) == pytest.approx(1 / 550)  # SuperGlue: fx0, fy1
    assert PoseConf(threshold_px=1.0).threshold_for((500.0, 520.0, 540.0, 560.0)) == pytest.approx(1 / 530)
    assert PoseConf(threshold=2e-3).threshold_for((500.0, 500.0, 500.0, 500.0)) == 2e-3  # normalised rule


def test_a_51_opencv_is_named_once_in_one_line(capsys):
    """pyproject excludes opencv 5.1.*; installed anyway, the first RANSAC call says so once."""
    pose._WARNED.clear()
    assert pose.warn_broken_opencv("5.1.0") and not pose.warn_broken_opencv("5.1.0")
    assert not pose.warn_broken_opencv("5.0.0") and not pose.warn_broken_opencv("4.12.0")
    err = capsys.readouterr().err
    assert len(err.strip().splitlines()) == 1 and "opencv-contrib-python-headless!=5.1.*" in err


def test_the_pinned_range_excludes_51():
    import tomllib

    from helpers import REPO

    deps = tomllib.loads((REPO / "pyproject.toml").read_text())["project"]["dependencies"]
    assert any(d.startswith("opencv-contrib-python-headless") and "!=5.1.*" in d for d in deps)
    assert not cv2.__version__.startswith("5.1.")
