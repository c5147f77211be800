"""Ground truth: labels from the renderer against an independent ray-cast check; posed / TUM /
ScanNet / HDF5 paths; bad geometry gives no label, never a wrong one."""
from __future__ import annotations

import json
from pathlib import Path

import cv2
import h5py
import numpy as np
import pyarrow.dataset as ds
import pytest

from dcorr.datagen import labels
from dcorr.datagen.sources import synthetic
from helpers import dcorr, read_samples, rot_to_quat


def rows(root: Path) -> list[dict]:
    return ds.dataset(str(root / "manifests")).to_table().to_pylist()


samples = read_samples


def true_and_planted(scene_name: str, i: int, j: int, n: int = 600, seed: int = 0):
    """Correspondences from exact ray-casting (visible in both views) + planted wrong ones."""
    sc = synthetic.SCENES[scene_name]
    Ti, Tj = synthetic.pose(sc, i, seed), synthetic.pose(sc, j, seed)
    K = synthetic.intrinsics(sc)
    rng = np.random.default_rng(1)
    p1 = rng.uniform([20, 20], [sc.width - 20, sc.height - 20], (n, 2))
    z1 = synthetic.raycast_depth(sc, Ti, p1)
    X = (np.c_[(p1 - K[:2, 2]) / K[0, 0], np.ones(n)] * z1[:, None] - Ti[:3, 3]) @ Ti[:3, :3]  # world points
    Xc = X @ Tj[:3, :3].T + Tj[:3, 3]
    p2 = Xc[:, :2] / Xc[:, 2:] * K[0, 0] + K[:2, 2]
    inside = (p2[:, 0] > 2) & (p2[:, 0] < sc.width - 3) & (p2[:, 1] > 2) & (p2[:, 1] < sc.height - 3)
    z2 = synthetic.raycast_depth(sc, Tj, np.where(inside[:, None], p2, 0))
    visible = np.isfinite(z1) & inside & (np.abs(z2 - Xc[:, 2]) < 1e-6 * Xc[:, 2] + 1e-9)
    true = np.c_[p1, p2][visible]
    ang = rng.uniform(0, 2 * np.pi, len(true))
    wrong = true.copy()
    wrong[:, 2:] += np.c_[np.cos(ang), np.sin(ang)] * rng.uniform(15, 40, (len(true), 1))
    return true, wrong, (sc, Ti, Tj, K)


def frame_of(sc, T, K, k, seed=0):
    from dcorr.datagen.frames import make_frame

    img, depth = synthetic.render(sc, T, seed, k)
    return make_frame(k, img, None, K=K, pose=T, depth=depth)


def test_renderer_labels_agree_with_independent_raycast():
    true, wrong, (sc, Ti, Tj, K) = true_and_planted("default", 30, 60)
    assert len(true) > 300
    f0, f1 = frame_of(sc, Ti, K, 30), frame_of(sc, Tj, K, 60)
    lab_t, geo = labels.label_pair(true.astype(np.float32), f0, f1)
    lab_w, _ = labels.label_pair(wrong.astype(np.float32), f0, f1)
    assert lab_t.kind == "reprojection"
    # every rendered-true match is an inlier where labelled (NaN only on depth edges), and most are labelled
    assert lab_t.labelled.mean() > 0.9 and lab_t.inlier[lab_t.labelled].all()
    assert np.nanmax(lab_t.err[lab_t.labelled]) < 1.0
    assert (lab_t.epi < 1e-4).all() and (lab_t.epi < 1e-8).mean() > 0.95
    # every planted wrong match is an outlier where labelled (15–40 px off)
    assert lab_w.labelled.mean() > 0.85 and not lab_w.inlier.any()


def test_occluded_points_are_outliers_not_inliers():
    """A match to the pixel that hides the true point is wrong even if it is near the epipolar line."""
    sc = synthetic.SCENES["default"]
    K = synthetic.intrinsics(sc)
    Ti, Tj = synthetic.pose(sc, 0, 0), synthetic.pose(sc, 120, 0)
    f0, f1 = frame_of(sc, Ti, K, 0), frame_of(sc, Tj, K, 120)
    rng = np.random.default_rng(0)
    p1 = rng.uniform([10, 10], [630, 470], (3000, 2))
    z1 = synthetic.raycast_depth(sc, Ti, p1)
    X = (np.c_[(p1 - K[:2, 2]) / K[0, 0], np.ones(len(p1))] * z1[:, None] - Ti[:3, 3]) @ Ti[:3, :3]
    Xc = X @ Tj[:3, :3].T + Tj[:3, 3]
    p2 = Xc[:, :2] / Xc[:, 2:] * K[0, 0] + K[:2, 2]
    inside = (p2 > 5).all(1) & (p2[:, 0] < 634) & (p2[:, 1] < 474) & np.isfinite(z1)
    z2 = synthetic.raycast_depth(sc, Tj, np.where(inside[:, None], p2, 0))
    hidden = inside & (z2 < Xc[:, 2] * 0.9)  # something closer covers the true point in view 2
    assert hidden.sum() > 20
    err = labels.reprojection_error(np.c_[p1, p2][hidden], K, K, *labels.relative_pose(Ti, Tj), f0.depth, f1.depth)
    labelled = ~np.isnan(err)
    # never an inlier; mostly flagged as occluded (inf) — from view 2 the occluder's depth lifts p2 elsewhere
    assert labelled.mean() > 0.8 and (err[labelled] > labels.REPROJ_TH_PX).all()
    assert np.isinf(err[labelled]).mean() > 0.9


def test_synthetic_build_gt_matches_homography_on_the_plane_scene(tmp_path):
    """dcorr's depth-based outlier ratio equals an exact-homography computation on a planar scene."""
    out = tmp_path / "ds"
    dcorr("build", "--source", "synthetic:plane", "--out", str(out), "--quiet", "--max-pairs", "5", "--filter", "none")
    sc = synthetic.SCENES["plane"]
    K = synthetic.intrinsics(sc)
    r = {x["pair_key"]: x for x in rows(out)}
    s = samples(out)
    assert len(s) == 5
    for key, smp in s.items():
        i, j = (f["index"] for f in smp["meta"]["frames"])
        Ti, Tj = synthetic.pose(sc, i, 0), synthetic.pose(sc, j, 0)
        R, t = labels.relative_pose(Ti, Tj)
        n_c = Ti[:3, :3] @ np.array([0, 0, 1.0])
        d_c = 5.0 + n_c @ Ti[:3, 3]
        H = K @ (R + np.outer(t, n_c) / d_c) @ np.linalg.inv(K)
        err = labels.homography_error(smp["corr"], H)
        lab = ~np.isnan(smp["gt_reproj"])
        assert lab.mean() > 0.98
        assert r[key]["outlier_ratio_gt"] == pytest.approx(1 - (err[lab] < 3.0).mean(), abs=0.01)
        assert r[key]["label_kind"] == "reprojection" and r[key]["n_labelled"] == lab.sum()


@pytest.mark.slow
def test_tum_and_scannet_imports_agree_with_the_synthetic_source(tmp_path):
    sc = synthetic.SCENES["default"]
    K = synthetic.intrinsics(sc)
    frames = [0, 10, 20, 30, 40]
    tum, scan = tmp_path / "tum", tmp_path / "scannet"
    for d in ("rgb", "depth"):
        (tum / d).mkdir(parents=True)
    for d in ("color", "depth", "pose", "intrinsic"):
        (scan / d).mkdir(parents=True)
    rgb_txt, depth_txt, gt_txt = [], [], []
    Kd = K.copy()
    Kd[:2] /= 2  # ScanNet-like: depth at half resolution with its own intrinsics
    Kd[:2, 2] = (np.array([sc.width, sc.height]) / 2 - 1) / 2
    np.savetxt(scan / "intrinsic" / "intrinsic_color.txt", np.pad(K, ((0, 1), (0, 1))))
    np.savetxt(scan / "intrinsic" / "intrinsic_depth.txt", np.pad(Kd, ((0, 1), (0, 1))))
    for k in frames:
        T = synthetic.pose(sc, k, 0)
        img, depth = synthetic.render(sc, T, 0, k)
        t = 100.0 + k / 30
        cv2.imwrite(str(tum / "rgb" / f"{t:.6f}.png"), img[..., ::-1])
        cv2.imwrite(str(tum / "depth" / f"{t:.6f}.png"), np.nan_to_num(depth * 5000).astype(np.uint16))
        rgb_txt.append(f"{t:.6f} rgb/{t:.6f}.png")
        depth_txt.append(f"{t:.6f} depth/{t:.6f}.png")
        T_wc = np.linalg.inv(T)
        q_xyzw = rot_to_quat(T_wc[:3, :3])[[1, 2, 3, 0]]  # TUM lists qx qy qz qw
        gt_txt.append(f"{t:.6f} " + " ".join(f"{v:.9f}" for v in [*T_wc[:3, 3], *q_xyzw]))
        cv2.imwrite(str(scan / "color" / f"{k}.jpg"), img[..., ::-1], [cv2.IMWRITE_JPEG_QUALITY, 100])
        small = cv2.resize(np.nan_to_num(depth), (sc.width // 2, sc.height // 2), interpolation=cv2.INTER_NEAREST)
        cv2.imwrite(str(scan / "depth" / f"{k}.png"), (small * 1000).astype(np.uint16))
        np.savetxt(scan / "pose" / f"{k}.txt", T_wc)
    (tum / "rgb.txt").write_text("# rgb\n" + "\n".join(rgb_txt) + "\n")
    (tum / "depth.txt").write_text("\n".join(depth_txt) + "\n")
    (tum / "groundtruth.txt").write_text("\n".join(gt_txt) + "\n")
    dcorr("import", "tum", str(tum), "--out", str(tmp_path / "tum.json"), "--sensor", "fr3")
    doc = json.loads((tmp_path / "tum.json").read_text())
    for f in doc["frames"]:
        f["K"] = K.tolist()  # the renderer's camera instead of the fr3 sensor's
    (tmp_path / "tum.json").write_text(json.dumps(doc))
    dcorr("import", "scannet", str(scan), "--out", str(tmp_path / "scannet.json"))
    common = ["--quiet", "--stride", "1", "--gaps", "1,2", "--filter", "none", "--workers", "1"]
    dcorr("build", "--source", str(tmp_path / "tum.json"), "--out", str(tmp_path / "a"), *common)
    dcorr("build", "--source", str(tmp_path / "scannet.json"), "--out", str(tmp_path / "b"), *common)
    # the same frames straight from the renderer (stride 10 = the frames above)
    dcorr("build", "--source", "synthetic:default", "--out", str(tmp_path / "c"), "--quiet", "--stride", "10",
          "--gaps", "10,20", "--filter", "none", "--max-pairs", "1000", "--workers", "1")
    ref = {(r["frame0"] // 10, r["frame1"] // 10): r for r in rows(tmp_path / "c") if r["frame1"] <= 40}
    for name in ("a", "b"):
        got = {(r["frame0"], r["frame1"]): r for r in rows(tmp_path / name)}
        assert set(got) == set(ref) and len(got) == 7
        for k, r in got.items():
            assert r["label_kind"] == "reprojection"
            tol = 0.02 if name == "a" else 0.05  # JPEG colour + half-resolution depth in the ScanNet copy
            assert r["outlier_ratio_gt"] == pytest.approx(ref[k]["outlier_ratio_gt"], abs=tol), (name, k)


def test_bad_geometry_gives_no_label_never_a_wrong_one(tmp_path):
    sc = synthetic.SCENES["small"]
    frames = []
    for k in (0, 10, 20):
        img, depth = synthetic.render(sc, synthetic.pose(sc, k, 0), 0, k)
        cv2.imwrite(str(tmp_path / f"{k}.png"), img[..., ::-1])
        frames.append({"image": f"{k}.png", "K": synthetic.intrinsics(sc).tolist(),
                       "T_cw": synthetic.pose(sc, k, 0).tolist()})
    cv2.imwrite(str(tmp_path / "d.png"), np.ones((10, 10), np.uint16))
    frames[1]["T_cw"][0][0] = float("nan")  # non-finite pose
    frames[2]["depth"] = "d.png"  # depth of the wrong size
    frames.append({"image": "missing.png", "K": frames[0]["K"]})
    doc = {"format": "dcorr-posed/1", "frames": frames, "pairs": [[0, 1], [0, 2], [2, 3]]}
    (tmp_path / "p.json").write_text(json.dumps(doc))
    out = tmp_path / "ds"
    dcorr("build", "--source", str(tmp_path / "p.json"), "--out", str(out), "--quiet", "--min-matches", "8",
          "--min-motion", "0")
    r = {(x["frame0"], x["frame1"]): x for x in rows(out)}
    r01 = r[(0, 1)]
    assert r01["status"] == "ok" and r01["outlier_ratio_gt"] is None and "not a finite" in r01["error"]
    assert r[(0, 2)]["label_kind"] == "epipolar" and "depth size" in r[(0, 2)]["error"]
    assert r[(2, 3)]["status"] == "decode_error" and "missing.png" in r[(2, 3)]["error"]
    (tmp_path / "bad.json").write_text(json.dumps({"format": "dcorr-posed/1", "frames": frames, "pairs": [[0, 9]]}))
    (tmp_path / "empty_model").mkdir()
    out2 = tmp_path / "ds2"
    dcorr("build", "--source", str(tmp_path / "bad.json"), "--source", f"colmap:{tmp_path / 'empty_model'}",
          "--out", str(out2), "--quiet")
    st = [(x["source"], x["status"], x["error"]) for x in rows(out2)]
    assert len(st) == 2 and all(s == "error" for _, s, _ in st)  # a malformed source file: one sentence each
    assert any("bad pair" in e for *_, e in st) and any("COLMAP" in e for *_, e in st)


def test_hdf5_dump_round_trips_to_shards(tmp_path):
    rng = np.random.default_rng(0)
    path = tmp_path / "yfcc-sift-2000-test.hdf5"
    want = {}
    with h5py.File(path, "w") as h5:
        g = {name: h5.create_group(name) for name in ("xs", "ys", "Rs", "ts", "ratios", "mutuals", "cx1s", "cy1s",
                                                     "cx2s", "cy2s", "f1s", "f2s")}
        for k in range(3):
            n = 100 + k
            xs = rng.normal(0, 0.3, (1, n, 4)).astype(np.float32)
            ys = rng.uniform(0, 1e-3, (n, 1)).astype(np.float32)
            vals = {"xs": xs, "ys": ys, "Rs": np.eye(3, dtype=np.float32), "ts": np.array([[1], [0], [0]], np.float32),
                    "ratios": rng.uniform(0.3, 1, n).astype(np.float32), "mutuals": np.ones(n, np.float32),
                    "cx1s": np.array([320.], np.float32), "cy1s": np.array([240.], np.float32),
                    "cx2s": np.array([330.], np.float32), "cy2s": np.array([250.], np.float32),
                    "f1s": np.array([[500., 501.]], np.float32), "f2s": np.array([[510., 509.]], np.float32)}
            for name, v in vals.items():
                g[name].create_dataset(str(k), data=v)
            want[k] = vals
    out = tmp_path / "ds"
    dcorr("import", "hdf5", str(path), "--out", str(out))
    from dcorr.model.conf import LoaderConf
    from dcorr.model.data import make_pipeline

    got = list(make_pipeline(LoaderConf(shards=(str(out),), mode="eval", num_corr=0, batch=1, resampled=False,
                                        shuffle=0)))
    assert len(got) == 3
    for b in got:
        k = int(b["key"][0].rsplit("-", 1)[1])
        np.testing.assert_allclose(b["corr"][0].numpy(), want[k]["xs"][0], atol=2e-6)
        np.testing.assert_array_equal(b["gt_err"][0].numpy(), want[k]["ys"][:, 0])
    r = rows(out)
    assert len(r) == 3 and all(x["label_kind"] == "epipolar" for x in r)
    assert r[0]["outlier_ratio_gt"] == pytest.approx(1 - (want[int(r[0]["frame0"])]["ys"] < 1e-4).mean())
    assert dcorr("verify", str(out)).returncode == 0


def test_homography_only_gt_gives_transfer_error_labels(tmp_path):
    """Planar frames with only per-frame homographies (HPatches style, no pose): label_kind
    homography, gt_px = transfer error, checked against the scene's exact homography."""
    from helpers import plane_homography

    sc = synthetic.SCENES["plane"]
    idx = [0, 6, 12]
    frames = []
    for k in idx:
        img, _ = synthetic.render(sc, synthetic.pose(sc, k, 0), 0, k)
        cv2.imwrite(str(tmp_path / f"f{k}.png"), cv2.cvtColor(img, cv2.COLOR_RGB2BGR))
        frames.append({"image": f"f{k}.png", "H": plane_homography(0, k).tolist()})
    frames[2]["H"] = [[1, 0, 0], [0, 1, 0], [0, 0, 0]]  # singular: that frame's pairs get no label
    doc = {"format": "dcorr-posed/1", "frames": frames, "pairs": [[0, 1], [0, 2]]}
    (tmp_path / "h.json").write_text(json.dumps(doc))
    out = tmp_path / "ds"
    dcorr("build", "--source", str(tmp_path / "h.json"), "--out", str(out), "--quiet", "--matcher", "sift-nn")
    r = {x["frame1"]: x for x in rows(out)}
    assert r[1]["label_kind"] == "homography" and r[2]["label_kind"] is None
    assert "H not a finite invertible" in (r[2]["error"] or "")
    (s,) = [v for k, v in samples(out).items() if k.endswith("000000-000001")]
    c = s["corr"].astype(np.float64)
    H = plane_homography(0, 6)
    p = np.c_[c[:, :2], np.ones(len(c))] @ H.T
    ref = np.linalg.norm(p[:, :2] / p[:, 2:] - c[:, 2:], axis=1)
    np.testing.assert_allclose(s["gt_px"], ref, rtol=1e-4, atol=1e-3)
    assert r[1]["outlier_ratio_gt"] == pytest.approx(float(np.mean(ref >= 3.0)), abs=1e-6)
    assert 0.3 < r[1]["outlier_ratio_gt"] < 0.9  # sift-nn on a real texture: many wrong neighbours
