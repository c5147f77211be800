"""Real-data suite (../shared/data): enabled by `pytest --realdata` (run by .ci/run)."""
from __future__ import annotations

from collections import Counter

import pyarrow.dataset as ds
import pytest

from helpers import dcorr, read_samples

pytestmark = pytest.mark.realdata


def build(tmp_path, *sources, extra=()):
    out = tmp_path / "ds"
    args = ["build", "--out", str(out), "--quiet", "--workers", "2", *extra]
    for s in sources:
        args += ["--source", str(s)]
    dcorr(*args)
    rows = ds.dataset(str(out / "manifests"), format="parquet").to_table().to_pylist()
    return out, rows


def test_visp_cube_moving_camera_gives_many_pairs(shared_data, tmp_path):
    out, rows = build(tmp_path, shared_data / "videos" / "visp_cube.mp4")
    st = Counter(r["status"] for r in rows)
    # 80 frames, stride 10, gaps 10/20/40 → 17 pairs; the first pair barely moves
    assert sum(st.values()) == 17 and st["ok"] >= 14, st
    ok = [r for r in rows if r["status"] == "ok"]
    assert all(r["n_putative"] > 1000 and r["median_motion_px"] >= 2.0 for r in ok)
    assert dcorr("verify", str(out)).returncode == 0


def test_static_camera_yields_no_pairs(shared_data, tmp_path):
    _, rows = build(tmp_path, shared_data / "videos" / "vtest_static.mp4")
    assert len(rows) > 20 and {r["status"] for r in rows} == {"static"}
    assert max(r["median_motion_px"] for r in rows) < 2.0


def test_megamind_cuts_are_rejected(shared_data, tmp_path):
    _, rows = build(tmp_path, shared_data / "videos" / "Megamind.avi")
    st = Counter(r["status"] for r in rows)
    assert st["ok"] >= 30, st
    assert st["too_few_matches"] + st["filter_error"] >= 2, st  # pairs across cuts / black frames
    ok = [r for r in rows if r["status"] == "ok"]
    assert min(r["n_kept"] for r in ok) >= 30


def test_chessboard_folder_builds_as_sequence_and_exhaustive(shared_data, tmp_path):
    folder = shared_data / "stereo_chessboard"
    _, rows = build(tmp_path / "seq", folder)
    assert len(rows) == 26 * 3 - 7  # 26 images, gaps 1/2/4
    _, rows = build(tmp_path / "exh", folder, extra=["--pairs", "exhaustive", "--max-pairs", "40"])
    assert len(rows) == 40 and len({r["pair_key"] for r in rows}) == 40


# --- ground truth on real data (issue 3) ---------------------------------------------------------

def _chessboard_reference(corr, gt):
    """The test's own epipolar check: cv2.undistortPoints (not dcorr's code), E = [t]x R, float64."""
    import cv2
    import numpy as np

    def und(p, K, D):
        return cv2.undistortPoints(p.reshape(-1, 1, 2).astype(np.float64), np.array(K), np.array(D)).reshape(-1, 2)

    x1 = np.c_[und(corr[:, :2], gt["K1"], gt["D1"]), np.ones(len(corr))]
    x2 = np.c_[und(corr[:, 2:], gt["K2"], gt["D2"]), np.ones(len(corr))]
    t = np.array(gt["t_1to2_m"]) / np.linalg.norm(gt["t_1to2_m"])
    E = np.array([[0, -t[2], t[1]], [t[2], 0, -t[0]], [-t[1], t[0], 0]]) @ np.array(gt["R_1to2"])
    Ex1, Etx2 = x1 @ E.T, x2 @ E
    num = np.sum(x2 * Ex1, 1) ** 2
    return num * (1 / (Ex1[:, 0] ** 2 + Ex1[:, 1] ** 2) + 1 / (Etx2[:, 0] ** 2 + Etx2[:, 1] ** 2))


@pytest.mark.parametrize("matcher", ["sift-nn", "sift-ratio"])
def test_chessboard_rig_outlier_ratio_matches_reference(shared_data, tmp_path, matcher):
    import json

    import numpy as np

    folder = shared_data / "stereo_chessboard"
    gt = json.loads((folder / "gt.json").read_text())
    posed = tmp_path / "rig.json"
    dcorr("import", "stereo", str(folder / "gt.json"), "--out", str(posed))
    out, rows = build(tmp_path, posed, extra=["--matcher", matcher])
    ok = [r for r in rows if r["status"] == "ok"]
    assert len(ok) >= 10, Counter(r["status"] for r in rows)
    # the GT decides: no pair with enough GT-true putatives is dropped (MAGSAC's count no longer matters)
    assert all(r["gate"] == "gt" for r in rows)
    assert all(r["n_gt_inliers"] < 5 for r in rows if r["status"] != "ok"), [r for r in rows if r["status"] != "ok"]
    smp = read_samples(out)
    ratios, precs = [], []
    for r in ok:
        s = smp[r["pair_key"]]
        ref = _chessboard_reference(s["corr"].astype(np.float64), gt)
        assert r["label_kind"] == "epipolar" and r["n_labelled"] == len(ref)
        np.testing.assert_allclose(s["gt_err"], ref, rtol=1e-3, atol=1e-9)
        assert r["outlier_ratio_gt"] == pytest.approx(float(np.mean(ref >= 1e-4)), abs=1e-6)
        kept = s["kept"]
        assert r["kept_precision_gt"] == pytest.approx(float(np.mean(ref[kept] < 1e-4)), abs=1e-6)
        ratios.append(r["outlier_ratio_gt"])
        precs.append(r["kept_precision_gt"])
    # measured: sift-nn ≈ 0.81 true outliers, sift-ratio far fewer; MAGSAC's kept set is mostly right
    if matcher == "sift-nn":
        assert np.mean(ratios) > 0.6
    else:
        assert np.mean(ratios) < 0.6
    assert np.median(precs) > 0.7, precs


def test_aloe_disparity_outlier_ratio_matches_reference(shared_data, tmp_path):
    import cv2
    import numpy as np

    d = shared_data / "aloe"
    posed = tmp_path / "aloe.json"
    dcorr("import", "disparity", str(d / "aloeL.jpg"), str(d / "aloeR.jpg"), str(d / "aloeGT.png"), "--out", str(posed))
    res = {}
    for matcher in ("sift-nn", "sift-ratio"):
        out, rows = build(tmp_path / matcher, posed, extra=["--matcher", matcher])
        (r,) = [r for r in rows if r["status"] == "ok"]
        (s,) = read_samples(out).values()
        disp = cv2.imread(str(d / "aloeGT.png"), cv2.IMREAD_UNCHANGED).astype(np.float64)
        c = s["corr"].astype(np.float64)
        xi, yi = np.rint(c[:, 0]).astype(int), np.rint(c[:, 1]).astype(int)
        dv = disp[yi.clip(0, disp.shape[0] - 1), xi.clip(0, disp.shape[1] - 1)]
        known = dv > 0
        err = np.hypot(c[:, 2] - (c[:, 0] - dv), c[:, 3] - c[:, 1])
        ref = float(np.mean(err[known] > 3.0))  # dcorr's disparity threshold: 3 px
        # dcorr interpolates d bilinearly and labels only where all 4 neighbours are known
        assert r["label_kind"] == "disparity" and 0.97 * known.sum() <= r["n_labelled"] <= known.sum()
        assert r["outlier_ratio_gt"] == pytest.approx(ref, abs=0.02)
        res[matcher] = r
    assert res["sift-nn"]["outlier_ratio_gt"] > res["sift-ratio"]["outlier_ratio_gt"] + 0.1
    assert 0.25 < res["sift-ratio"]["outlier_ratio_gt"] < 0.6  # data README: ≈ 36 % of ratio matches wrong
    assert res["sift-ratio"]["kept_precision_gt"] > 0.9


def test_pycolmap_registers_megamind_frames(shared_data, tmp_path):
    from dcorr.datagen.importers import run_sfm, video_frames

    frames = video_frames(shared_data / "videos" / "Megamind.avi", tmp_path / "frames", stride=6)[:24]
    _, _, st = run_sfm(frames, tmp_path / "sfm", sequential=True, quiet=True)
    # one shared camera for video frames: 16 of 24 registered (the frames before the first cut);
    # with COLMAP's per-image cameras the count wandered between 2 and 16 from run to run
    assert st["single_camera"] and st["registered"] >= 12, st
    assert 0 < st["mean_reprojection_error_px"] < 2.0, st
    _, _, again = run_sfm(frames, tmp_path / "sfm2", sequential=True, quiet=True)
    assert again == st  # same seed, same model (one-threaded mapper)


def test_learned_matchers_on_the_chessboard_rig(shared_data, tmp_path):
    """Real weights (`dcorr weights install`, run by .ci/run). Measured on 4 pairs: sift-nn 0.80 true
    outliers, sift-ratio 0.44 (428 matches), xfeat-lighterglue 0.10 (787), lightglue-disk 0.04 (880)."""
    import numpy as np

    from dcorr.datagen import weights as W

    for m in ("xfeat-lighterglue", "lightglue-disk"):
        try:
            W.resolve(m)
        except W.MissingWeights as e:
            pytest.skip(str(e))
    posed = tmp_path / "rig.json"
    dcorr("import", "stereo", str(shared_data / "stereo_chessboard" / "gt.json"), "--out", str(posed))
    res = {}
    for m in ("sift-nn", "sift-ratio", "xfeat-lighterglue", "lightglue-disk"):
        _, rows = build(tmp_path / m, posed, extra=["--matcher", m, "--max-pairs", "3"])
        ok = [r for r in rows if r["status"] == "ok"]
        assert len(ok) == 3, Counter(r["status"] for r in rows)
        res[m] = (np.mean([r["outlier_ratio_gt"] for r in ok]), np.mean([r["n_putative"] for r in ok]))
    for m in ("xfeat-lighterglue", "lightglue-disk"):
        assert res[m][0] < 0.2 and res[m][0] < res["sift-ratio"][0] - 0.2 < res["sift-nn"][0] - 0.4, res
        assert res[m][1] > res["sift-ratio"][1], res


def test_sfm_build_labels_a_real_video_and_resumes(shared_data, tmp_path):
    """`--sfm` on visp_cube: pycolmap registers the sampled frames; pairs get epipolar GT from it.
    Measured: 8/8 registered, 0.24 px mean reprojection error (one shared camera; 0.21 px with
    per-frame cameras), sift-nn GT outliers ≈ 0.57, MAGSAC kept
    precision ≈ 0.98."""
    import json

    import numpy as np

    src = shared_data / "videos" / "visp_cube.mp4"
    out, rows = build(tmp_path, src, extra=["--sfm"])
    (model,) = (out / "sfm").glob("*/model.json")
    st = json.loads(model.read_text())
    assert st["registered"] >= 6 and st["mean_reprojection_error_px"] < 1.0, st
    ok = [r for r in rows if r["status"] == "ok"]
    assert len(ok) >= 20 and all(r["label_kind"] == "epipolar" for r in ok)
    gt_rows = [r for r in rows if r["gate"] == "gt"]
    # no pair with enough GT-true putatives is dropped for too few matches; a pair may still be static
    # (frames 0 → 1 of visp_cube barely move: true motion 0.05 px)
    assert gt_rows and all(r["n_gt_inliers"] < 5 for r in gt_rows if r["status"] == "too_few_matches")
    assert all(r["median_motion_px"] < 2.0 for r in gt_rows if r["status"] == "static")
    assert 0.3 < np.mean([r["outlier_ratio_gt"] for r in ok]) < 0.9
    assert np.median([r["kept_precision_gt"] for r in ok]) > 0.9
    _, again = build(tmp_path, src, extra=["--sfm"])  # resume: reuses the reconstruction
    assert sorted(r["pair_key"] for r in again) == sorted(r["pair_key"] for r in rows)


def test_image_folder_intrinsics_are_picked_up(shared_data, tmp_path):
    """leuven/K.txt (one 3×3 matrix beside the images): the filter estimates E, samples carry K."""
    out, rows = build(tmp_path, shared_data / "leuven")
    (r,) = rows
    assert r["status"] == "ok" and r["gate"] == "estimated"
    (s,) = read_samples(out).values()
    import numpy as np

    K = np.loadtxt(shared_data / "leuven" / "K.txt")
    assert s["meta"]["filter_model_kind"] == "E" and s["meta"]["normalisation"]["kind"] == "intrinsics"
    assert np.allclose(s["meta"]["frames"][0]["K"], K) and np.allclose(s["meta"]["frames"][1]["K"], K)


@pytest.fixture(scope="module")
def rig_pairs(shared_data, tmp_path_factory) -> dict[str, dict]:
    """The 13 real stereo pairs of the chessboard rig, SIFT ratio matches, every sample decoded."""
    tmp = tmp_path_factory.mktemp("rig")
    posed = tmp / "rig.json"
    dcorr("import", "stereo", str(shared_data / "stereo_chessboard" / "gt.json"), "--out", str(posed))
    out, _ = build(tmp, posed, extra=["--matcher", "sift-ratio"])
    return read_samples(out)


def test_opencv_ransac_solves_every_real_pair_under_the_reference_call(rig_pairs):
    """OpenCV 5.1's five-point RANSAC raises `solvePoly: Assertion … > DBL_EPSILON` on most of these
    real stereo pairs (SIFT ratio matches, SuperGlue's call: K-normalised float64, 1 px, prob 0.99999,
    OpenCV's 1 000 iterations); 5.0, 4.x and 3.4 raise on none. pyproject excludes 5.1.*, so under
    the installed OpenCV every pair is estimated, by the direct cv2 call (independent truth) and by
    dcorr's superglue protocol alike. This test fails on OpenCV 5.1.0 (measured: 1 of 13 raises)."""
    import cv2
    import numpy as np

    from dcorr.model import pose
    from dcorr.model.transforms import pose_inputs
    from dcorr.pipelines.benchmarks import protocol

    raised, failures = [], []
    for key, s in sorted(rig_pairs.items()):
        inp = pose_inputs(s["meta"])
        p0, p1, K0, K1 = pose.protocol_frames(s["corr"], inp["K"], inp["scales"], protocol("superglue").pose)
        x0, x1 = pose.normalise(p0, K0, np.float64), pose.normalise(p1, K1, np.float64)
        th = 1.0 / np.mean([K0[0, 0], K1[1, 1], K0[0, 0], K1[1, 1]])
        try:
            cv2.findEssentialMat(x0, x1, np.eye(3), threshold=th, prob=0.99999, method=cv2.RANSAC)
        except cv2.error:
            raised.append(key)
        est = pose.estimate_pixels(s["corr"], inp["K"], protocol("superglue").pose, inp["scales"], inp["sizes"])
        if est.failure and est.failure.startswith("opencv:"):
            failures.append(key)
    print(f"OpenCV {cv2.__version__}: cv2.RANSAC raised on {len(raised)} of {len(rig_pairs)} real pairs")
    assert len(rig_pairs) == 13
    assert raised == [] and failures == [], f"OpenCV {cv2.__version__} raised on {raised}"


@pytest.mark.parametrize("name", ["superglue", "loftr", "oanet"])
def test_each_protocol_equals_its_reference_code_on_real_pairs(rig_pairs, name):
    """Issue 36's "on real pairs": the 13 real rig pairs (2 000-odd SIFT ratio putatives each, every
    one to the estimator) scored by dcorr's protocol and by the reference procedure written out in
    tests/references.py from the stored pixels, K and GT (R, t): per-pair errors to 1e-6°, failures
    identical."""
    import numpy as np

    import references as ref
    from dcorr.model import pose
    from dcorr.model.transforms import pose_inputs
    from dcorr.pipelines.benchmarks import protocol

    conf = protocol(name).pose
    ours, theirs = [], []
    for _, s in sorted(rig_pairs.items()):
        inp, gt = pose_inputs(s["meta"]), s["meta"]["gt"]
        R, t = np.asarray(gt["R"], np.float64), np.asarray(gt["t"], np.float64)
        est = pose.estimate_pixels(s["corr"], inp["K"], conf, inp["scales"], inp["sizes"])
        ours.append(pose.errors(R, t, est, conf.error_rule) if est.ok else None)
        c, (K0, K1) = np.asarray(s["corr"]), inp["K"]
        if name == "superglue":
            (sx0, sy0), (sx1, sy1) = inp["scales"] or ((1.0, 1.0), (1.0, 1.0))
            theirs.append(ref.superglue(c[:, :2] * [sx0, sy0], c[:, 2:] * [sx1, sy1], np.diag([sx0, sy0, 1]) @ K0,
                                        np.diag([sx1, sy1, 1]) @ K1, R, t))
        elif name == "loftr":
            theirs.append(ref.loftr(c[:, :2], c[:, 2:], K0, K1, R, t))
        else:
            x = c.astype(np.float64)
            theirs.append(ref.oanet((x[:, :2] - K0[[0, 1], [2, 2]]) / K0[[0, 1], [0, 1]],
                                    (x[:, 2:] - K1[[0, 1], [2, 2]]) / K1[[0, 1], [0, 1]], R, t))
    assert len(ours) == 13
    assert [o is None for o in ours] == [r is None for r in theirs]
    diff = max((abs(a - b) for o, r in zip(ours, theirs, strict=True) if o is not None
                for a, b in zip(o, r, strict=True)), default=0.0)
    print(f"{name}: {sum(o is not None for o in ours)} of 13 real pairs estimated, max |Δ error| {diff:.2e}°")
    assert diff < 1e-6, diff
