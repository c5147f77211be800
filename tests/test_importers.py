"""The DiverseCorr families dcorr had no importer for: MVImgNet (many COLMAP objects at once) and
ARKit RGB-D captures (ARKitScenes layout). Shaped trees with GT constructed here, so each test
knows the true poses; labels are checked against an independent reprojection."""
from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np

from helpers import colmap_scene, dcorr, manifest, read_samples


def test_mvimgnet_imports_many_objects_and_skips_broken_ones(tmp_path):
    root = tmp_path / "mvimgnet"
    truth = {}
    for cat, obj, scene in (("7", "000a", "small@1"), ("7", "000b", "small@2"), ("12", "00c1", "small@3")):
        o = root / cat / obj
        truth[f"{cat}__{obj}"] = colmap_scene(o / "sparse" / "0", o / "images", scene, [0, 6, 12, 18])
    (root / "12" / "broken" / "sparse" / "0").mkdir(parents=True)  # no model inside
    (root / "12" / "broken" / "images").mkdir()
    out = tmp_path / "mv"
    p = dcorr("import", "mvimgnet", str(root), "--out", str(out), "--pairs-per-object", "3", "--min-covisible", "20")
    rep = json.loads(p.stdout.split(": ", 1)[1])
    assert rep["objects"] == 3 and rep["skipped"] == 1 and rep["pairs"] == 9
    assert "not a readable COLMAP model" in next(iter(rep["skip_reasons"]))
    for name, t in truth.items():
        doc = json.loads((out / f"{name}.json").read_text())
        assert len(doc["pairs"]) == 3 and len(doc["overlap"]) == 3
        for f, k in zip(doc["frames"], (0, 6, 12, 18), strict=True):
            np.testing.assert_allclose(np.array(f["T_cw"]), t["poses"][k], atol=1e-6)
    again = tmp_path / "mv2"
    dcorr("import", "mvimgnet", str(root), "--out", str(again), "--pairs-per-object", "3", "--min-covisible", "20",
          "--max-objects", "2")
    assert sorted(x.name for x in again.glob("*.json")) == ["12__00c1.json", "7__000a.json"]  # past the broken one
    assert (again / "12__00c1.json").read_bytes() == (out / "12__00c1.json").read_bytes()  # seeded: same pairs


def _rodrigues_vec(R: np.ndarray) -> np.ndarray:
    return cv2.Rodrigues(R)[0].ravel()


def arkit_tree(root: Path, scene: str, frames: list[int], pose_dt: float = 0.002) -> dict:
    """An ARKitScenes-shaped capture of a synthetic scene: lowres_wide PNGs, mm depth, .pincam K and
    a .traj of world-to-camera axis-angle + translation, pose timestamps offset by pose_dt."""
    from dcorr.datagen.sources import synthetic

    sc = synthetic.scene(scene)
    K = synthetic.intrinsics(sc)
    vid = "41069021"
    for d in ("lowres_wide", "lowres_depth", "lowres_wide_intrinsics"):
        (root / d).mkdir(parents=True)
    lines, poses = [], {}
    for n, k in enumerate(frames):
        t = 1000.0 + 0.1 * n
        T = synthetic.pose(sc, k, 0)
        img, depth = synthetic.render(sc, T, 0, k)
        stem = f"{vid}_{t:.3f}"
        cv2.imwrite(str(root / "lowres_wide" / f"{stem}.png"), img[..., ::-1])
        cv2.imwrite(str(root / "lowres_depth" / f"{stem}.png"),
                    np.where(np.isfinite(depth), np.round(depth * 1000), 0).astype(np.uint16))
        (root / "lowres_wide_intrinsics" / f"{stem}.pincam").write_text(
            f"{sc.width} {sc.height} {K[0, 0]} {K[1, 1]} {K[0, 2]} {K[1, 2]}\n")
        aa = _rodrigues_vec(T[:3, :3])
        lines.append(f"{t + pose_dt:.6f} {aa[0]} {aa[1]} {aa[2]} {T[0, 3]} {T[1, 3]} {T[2, 3]}")
        poses[n] = T
    lines.append(f"{1000.0 + 0.1 * len(frames) + 5:.6f} 0 0 0 0 0 0")  # a pose with no frame near it
    (root / "lowres_wide.traj").write_text("\n".join(lines) + "\n")
    return {"poses": poses, "K": K, "size": (sc.width, sc.height)}


def _independent_reprojection(corr, K, T0, T1, depth0_mm) -> np.ndarray:
    """Error (px) of x2 against x1 lifted with frame 0's depth (nearest pixel) and moved by T1 T0⁻¹;
    NaN where the depth is unknown."""
    u = np.clip(np.round(corr[:, 0]).astype(int), 0, depth0_mm.shape[1] - 1)
    v = np.clip(np.round(corr[:, 1]).astype(int), 0, depth0_mm.shape[0] - 1)
    z = depth0_mm[v, u].astype(np.float64) / 1000.0
    z[z == 0] = np.nan
    X0 = np.c_[(corr[:, 0] - K[0, 2]) / K[0, 0], (corr[:, 1] - K[1, 2]) / K[1, 1], np.ones(len(corr))] * z[:, None]
    M = T1 @ np.linalg.inv(T0)
    X1 = X0 @ M[:3, :3].T + M[:3, 3]
    q = X1[:, :2] / X1[:, 2:] * np.array([K[0, 0], K[1, 1]]) + K[:2, 2]
    return np.linalg.norm(q - corr[:, 2:], axis=1)


def test_arkit_matches_as_the_reference_loader_and_counts_what_it_drops(tmp_path):
    """ARKitScenes' loader: a frame's .pincam may be named 1 ms off (dcorr dropped such frames
    silently); poses are matched on 3-decimal timestamps within 5 ms. A frame with no .pincam at all
    is counted, by reason, in the result."""
    root = tmp_path / "capture"
    arkit_tree(root, "small@4", [0, 8, 16, 24], pose_dt=0.0049)
    intr = root / "lowres_wide_intrinsics"
    (intr / "41069021_1000.100.pincam").rename(intr / "41069021_1000.101.pincam")  # 1 ms later: still found
    (intr / "41069021_1000.300.pincam").rename(intr / "41069021_1000.303.pincam")  # 3 ms: no intrinsics
    rep = json.loads(dcorr("import", "arkit", str(root), "--out", str(tmp_path / "a.json")).stdout.split(": ", 1)[1])
    assert rep["frames"] == 3 and rep["dropped"] == {"no .pincam within 1 ms": 1}
    assert rep["with_pose"] == 3  # 4.9 ms off: within 5 ms at 3 decimals


def test_arkit_import_poses_depth_and_labels_agree_with_an_independent_reprojection(tmp_path):
    root = tmp_path / "capture"
    truth = arkit_tree(root, "small@4", [0, 8, 16, 24])
    out = tmp_path / "ark.json"
    rep = json.loads(dcorr("import", "arkit", str(root), "--out", str(out)).stdout.split(": ", 1)[1])
    assert rep == {"frames": 4, "with_pose": 4, "with_depth": 4, "traj": "lowres_wide.traj", "without_pose": 0,
                   "dropped": {}}
    doc = json.loads(out.read_text())
    for n, f in enumerate(doc["frames"]):  # the .traj is world-to-camera, written unchanged
        np.testing.assert_allclose(np.array(f["T_cw"]), truth["poses"][n], atol=1e-9)
        assert f["depth_scale"] == 1000.0
    strict = tmp_path / "strict.json"  # a tolerance below the 2 ms offset: no frame gets a pose
    rep = json.loads(dcorr("import", "arkit", str(root), "--out", str(strict), "--max-dt", "0.001").stdout
                     .split(": ", 1)[1])
    assert rep["with_pose"] == 0
    ds = tmp_path / "ds"
    dcorr("build", "--source", str(out), "--out", str(ds), "--quiet", "--workers", "1", "--gaps", "1,2")
    samples = read_samples(ds)
    assert samples and all(r["label_kind"] == "reprojection" for r in manifest(ds) if r["status"] == "ok")
    depth = {n: cv2.imread(str(root / "lowres_depth" / Path(doc["frames"][n]["image"]).name), -1) for n in range(4)}
    agree = total = 0
    for s in samples.values():
        i, j = (f["index"] for f in s["meta"]["frames"])
        ind = _independent_reprojection(s["corr"].astype(np.float64), truth["K"], truth["poses"][i],
                                        truth["poses"][j], depth[i])
        ours = s["gt_reproj"]
        both = np.isfinite(ind) & np.isfinite(ours)
        clear = both & (np.abs(ind - 3.0) > 0.5)  # away from the threshold, both must say the same
        assert np.array_equal(ind[clear] < 3.0, ours[clear] < 3.0)
        agree += int(np.sum((ind[both] < 3.0) == (ours[both] < 3.0)))
        total += int(both.sum())
    assert total > 500 and agree / total > 0.98
