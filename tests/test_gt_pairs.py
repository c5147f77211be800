"""Ground truth decides where it exists (the gate), pairs chosen by overlap, MegaDepth-shaped imports,
and the disparity label's documented interpolation — each checked against the test's own geometry."""
from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from dcorr.datagen.sources import synthetic
from helpers import colmap_scene, dcorr, manifest, read_samples


def _look_at(c: np.ndarray, target: np.ndarray) -> np.ndarray:
    fwd = target - c
    fwd /= np.linalg.norm(fwd)
    right = np.cross([0.0, 1.0, 0.0], fwd)
    right /= np.linalg.norm(right)
    T = np.eye(4)
    T[:3, :3] = np.stack([right, np.cross(fwd, right), fwd])
    T[:3, 3] = -T[:3, :3] @ c
    return T


def _hard_posed(folder: Path) -> Path:
    """A posed sequence of wide baselines (30–55° around the scene) under heavy sensor noise: the
    pruning-dataset case where MAGSAC finds few inliers though true matches exist."""
    sc = synthetic.SCENES["small"]
    K = synthetic.intrinsics(sc)
    target, rng, frames = np.array([0.0, 0.3, 4.5]), np.random.default_rng(0), []
    for k, (yaw, noise) in enumerate([(0, 0), (30, 30), (50, 60), (55, 65), (45, 80)]):
        a = np.radians(yaw)
        T = _look_at(target + np.array([3.5 * np.sin(a), -0.3, -3.5 * np.cos(a)]), target)
        img, depth = synthetic.render(sc, T, 0, k)
        img = np.clip(img + rng.normal(0, noise, img.shape), 0, 255).astype(np.uint8)
        cv2.imwrite(str(folder / f"{k}.png"), img[..., ::-1])
        cv2.imwrite(str(folder / f"{k}_d.png"), np.nan_to_num(depth * 1000).astype(np.uint16))
        frames.append({"image": f"{k}.png", "K": K.tolist(), "T_cw": T.tolist(), "depth": f"{k}_d.png",
                       "depth_scale": 1000})
    doc = {"format": "dcorr-posed/1", "frames": frames, "pairs": [[0, k] for k in range(1, 5)]}
    (folder / "hard.json").write_text(json.dumps(doc))
    return folder / "hard.json"


@pytest.mark.slow
def test_wide_baseline_pairs_with_true_matches_are_kept_by_the_gt_gate(tmp_path):
    """Regression: MAGSAC's < 30 inliers used to drop these pairs (too_few_matches) although GT-true
    matches exist; the GT now decides (gate gt) and the filter's result is only recorded."""
    out = tmp_path / "wide"
    dcorr("build", "--source", str(_hard_posed(tmp_path)), "--out", str(out), "--quiet", "--workers", "1")
    rows = manifest(out)
    hard = [r for r in rows if r["n_kept"] < 30]  # what the estimated gate (--min-matches 30) would have dropped
    assert len(hard) >= 2, [(r["n_kept"], r["n_gt_inliers"]) for r in rows]
    assert all(r["gate"] == "gt" and r["status"] == "ok" and r["n_gt_inliers"] >= 5 for r in rows)
    s = read_samples(out)
    for r in hard:  # the true matches are really there, by the stored label
        assert int(np.sum(s[r["pair_key"]]["gt_reproj"] < 3)) == r["n_gt_inliers"]
    st = json.loads(dcorr("stats", str(out), "--json").stdout)
    assert st["overall"]["gate"] == {"gt": len(rows)}
    few = tmp_path / "few"  # below --min-gt-inliers a GT pair is skipped, with the count in the reason
    dcorr("build", "--source", str(tmp_path / "hard.json"), "--out", str(few), "--quiet", "--min-gt-inliers", "60")
    for r in manifest(few):
        assert (r["status"] == "ok") == (r["n_gt_inliers"] >= 60)
        if r["status"] != "ok":
            assert r["status"] == "too_few_matches" and f"{r['n_gt_inliers']} GT-true putatives" in r["error"]


def test_videos_without_gt_keep_the_estimated_gate(plane_video, tmp_path):
    out = tmp_path / "v"
    dcorr("build", "--source", str(plane_video), "--out", str(out), "--quiet", "--max-pairs", "3")
    assert {r["gate"] for r in manifest(out)} == {"estimated"}


def _overlap_reference(sc, Ti, Tj, di, dj, step=8) -> float:
    """The test's own rule: frame-i grid (every 8 px from 4), z from the rendered depth at the pixel,
    lift, project into j; consistent when inside and j's rendered depth at the nearest pixel is
    within 3 %; share of grid pixels with known depth."""
    K = synthetic.intrinsics(sc)
    xs, ys = np.meshgrid(np.arange(step // 2, sc.width, step), np.arange(step // 2, sc.height, step))
    p = np.c_[xs.ravel(), ys.ravel()].astype(float)
    z = di[p[:, 1].astype(int), p[:, 0].astype(int)].astype(float)
    known = np.isfinite(z)
    Xc = np.c_[(p - K[:2, 2]) / K[0, 0], np.ones(len(p))] * z[:, None]
    Xw = (Xc - Ti[:3, 3]) @ Ti[:3, :3]
    Xj = Xw @ Tj[:3, :3].T + Tj[:3, 3]
    with np.errstate(invalid="ignore", divide="ignore"):
        q = Xj[:, :2] / Xj[:, 2:] * K[0, 0] + K[:2, 2]
        ok = known & (Xj[:, 2] > 0) & (q[:, 0] >= -0.5) & (q[:, 0] < sc.width - 0.5) & (q[:, 1] >= -0.5) & \
            (q[:, 1] < sc.height - 0.5)
    qi = np.rint(np.where(ok[:, None], q, 0)).astype(int)
    zj = dj[qi[:, 1], qi[:, 0]].astype(float)
    with np.errstate(invalid="ignore"):
        consistent = ok & (np.abs(Xj[:, 2] - zj) <= 0.03 * zj)
    return consistent.sum() / known.sum()


def test_pairs_by_overlap_are_exactly_those_in_range(tmp_path):
    sc = synthetic.scene("small")
    out = tmp_path / "ov"
    dcorr("build", "--source", "synthetic:small", "--out", str(out), "--pairs", "overlap", "--overlap", "0.4:0.8",
          "--stride", "6", "--filter", "none", "--quiet", "--workers", "2")
    frames = list(range(0, sc.n_frames, 6))
    depth = {k: synthetic.render(sc, synthetic.pose(sc, k, 0), 0, k)[1] for k in frames}
    want = {}
    for b, j in enumerate(frames):
        for i in frames[:b]:
            o = _overlap_reference(sc, synthetic.pose(sc, i, 0), synthetic.pose(sc, j, 0), depth[i], depth[j])
            if 0.4 <= o <= 0.8:
                want[(i, j)] = o
    rows = manifest(out)
    got = {(r["frame0"], r["frame1"]): r["overlap"] for r in rows}
    assert set(got) == set(want) and 5 <= len(want) < len(frames) * (len(frames) - 1) // 2
    for k, o in want.items():
        assert got[k] == pytest.approx(o, abs=1e-6)
    st = json.loads(dcorr("stats", str(out), "--by", "overlap", "--json").stdout)
    bins = {g["key"]["overlap"]: g["pairs_attempted"] for g in st["groups"]}
    assert sum(bins.values()) == len(want) and set(bins) <= {"0.4-0.5", "0.5-0.6", "0.6-0.7", "0.7-0.8", "0.8-0.9"}


def test_overlap_pairs_need_depth_and_poses(plane_video, tmp_path):
    out = tmp_path / "o"
    p = dcorr("build", "--source", str(plane_video), "--out", str(out), "--pairs", "overlap", "--quiet", check=False)
    assert p.returncode == 1 and "no pair was built" in p.stderr  # the one source failed for one reason
    (row,) = manifest(out)
    assert row["status"] == "error" and "--pairs overlap needs poses and depth" in row["error"]


def _megadepth_scene(root: Path, scene: str, name: str, frames: list[int]) -> dict:
    """A MegaDepth-shaped scene from a synthetic one: undistorted COLMAP text model (PINHOLE), images,
    h5 depth maps (helpers.colmap_scene)."""
    sfm = root / "Undistorted_SfM" / scene
    return colmap_scene(sfm / "sparse", sfm / "images", name, frames,
                        depth_dir=root / "MegaDepth_v1" / scene / "dense0" / "depths")


def test_megadepth_import_gives_poses_depth_and_overlap_pairs(tmp_path):
    frames = [0, 8, 16, 24, 32, 40]
    truth = {"A": _megadepth_scene(tmp_path, "A", "small", frames),
             "B": _megadepth_scene(tmp_path, "B", "small@5", frames[:4])}
    out = tmp_path.parent / f"{tmp_path.name}-A.json"  # beside the MegaDepth root, never inside it
    dcorr("import", "megadepth", str(tmp_path), "--scene", "A", "--out", str(out), "--overlap", "0.5:0.85",
          "--min-covisible", "20")
    doc = json.loads(out.read_text())
    assert len(doc["frames"]) == len(frames) and all(f["depth"].endswith(".h5") for f in doc["frames"])
    for f, k in zip(doc["frames"], frames, strict=False):
        np.testing.assert_allclose(np.array(f["T_cw"]), truth["A"]["poses"][k], atol=1e-6)
    want = {}
    for a in range(len(frames)):
        for b in range(a + 1, len(frames)):
            sa, sb = truth["A"]["seen"][frames[a]], truth["A"]["seen"][frames[b]]
            o = len(sa & sb) / max(len(sa), len(sb))
            if len(sa & sb) >= 20 and 0.5 <= o <= 0.85:
                want[(a, b)] = o
    got = {tuple(p): o for p, o in zip(doc["pairs"], doc["overlap"], strict=False)}
    assert set(got) == set(want) and want
    assert all(got[k] == pytest.approx(v, abs=1e-5) for k, v in want.items())
    ds = tmp_path / "dsA"
    dcorr("build", "--source", str(out), "--out", str(ds), "--quiet", "--filter", "none", "--workers", "2")
    rows = [r for r in manifest(ds) if r["status"] == "ok"]
    assert rows and all(r["label_kind"] == "reprojection" and r["gate"] == "gt" for r in rows)
    assert {(r["frame0"], r["frame1"]) for r in manifest(ds)} == set(want)
    assert all(0.05 < r["outlier_ratio_gt"] < 0.99 for r in rows)
    out_b = tmp_path.parent / f"{tmp_path.name}-B.json"
    dcorr("import", "megadepth", str(tmp_path), "--scene", "B", "--out", str(out_b), "--min-covisible", "20")
    assert len(json.loads(out_b.read_text())["frames"]) == 4
    p = dcorr("import", "megadepth", str(tmp_path), "--scene", "C", "--out", str(tmp_path.parent / "C.json"),
              check=False)
    assert p.returncode == 2 and "no such scene folder" in p.stderr


def test_disparity_label_is_bilinear_and_needs_all_four_neighbours():
    from dcorr.datagen.labels import disparity_error

    H, W = 20, 30
    yy, xx = np.mgrid[0:H, 0:W].astype(float)
    disp = 5 + 0.3 * xx + 0.1 * yy  # linear: bilinear interpolation is exact, nearest is not
    disp[10, 10] = np.nan
    x1 = np.array([[4.25, 3.5], [12.7, 6.2], [10.5, 9.5], [29.5, 5.0]])
    d_true = 5 + 0.3 * x1[:, 0] + 0.1 * x1[:, 1]
    corr = np.c_[x1, x1[:, 0] - d_true, x1[:, 1]]
    err = disparity_error(corr, disp)
    np.testing.assert_allclose(err[:2], 0.0, atol=1e-12)  # sub-pixel keypoints: exact under bilinear
    assert np.isnan(err[2])  # a neighbour (10, 10) is unknown → unlabelled
    assert np.isnan(err[3])  # the right neighbour is outside the map → unlabelled
    near = 5 + 0.3 * np.rint(x1[0, 0]) + 0.1 * np.rint(x1[0, 1])
    assert abs(near - d_true[0]) > 0.02  # the nearest-pixel rule would have been off here (0.025 px)
