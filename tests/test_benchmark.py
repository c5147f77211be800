"""The standard pair lists as sources and `dcorr benchmark`: each format written from a synthetic
scene with known geometry, imported, benchmarked; AUC against a hand computation from the per-pair
errors; resizes and EXIF rotations against an independent projection; bad lines refused whole."""
from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from helpers import dcorr

SCENE = "small@4"
PAIRS = [(0, 8), (10, 20), (30, 40)]


def _f(a) -> list[str]:
    return [repr(float(x)) for x in np.ravel(a)]


def pair_list(tmp: Path, pairs=PAIRS, rot=None) -> dict:
    """SuperGlue's text format for frames of a synthetic scene: imgs/, pairs.txt. Returns the truth."""
    from dcorr.datagen.sources import synthetic

    sc = synthetic.scene(SCENE)
    K = synthetic.intrinsics(sc)
    (tmp / "imgs").mkdir(exist_ok=True)
    lines, T = [], {}
    for n, (i, j) in enumerate(pairs):
        for k in (i, j):
            T[k] = synthetic.pose(sc, k, 0)
            cv2.imwrite(str(tmp / "imgs" / f"f{k}.png"), synthetic.render(sc, T[k], 0, k)[0][..., ::-1])
        r = rot[n] if rot else (0, 0)
        lines.append(" ".join([f"f{i}.png", f"f{j}.png", str(r[0]), str(r[1]), *_f(K), *_f(K),
                               *_f(T[j] @ np.linalg.inv(T[i]))]))
    (tmp / "pairs.txt").write_text("# SuperGlue format\n" + "\n".join(lines) + "\n")
    return {"K": K, "T": T, "size": (sc.width, sc.height)}


def trapezoid_auc(errors, t: float) -> float:
    """AUC by its definition, written out: the recall curve over sorted errors, integrated to t."""
    e = np.sort(np.asarray(errors, float))
    xs, ys = [0.0], [0.0]
    for k, v in enumerate(e, start=1):
        if v > t:
            break
        xs.append(v)
        ys.append(k / len(e))
    xs.append(t)
    ys.append(ys[-1])
    return float(sum((xs[a + 1] - xs[a]) * (ys[a + 1] + ys[a]) / 2 for a in range(len(xs) - 1)) / t)


def test_a_pair_list_imports_and_benchmarks_with_aucs_from_the_per_pair_errors(tmp_path):
    import pyarrow.parquet as pq

    pair_list(tmp_path)
    posed = tmp_path / "posed.json"
    dcorr("import", "pairs", str(tmp_path / "pairs.txt"), "--images", str(tmp_path / "imgs"), "--out", str(posed))
    doc = json.loads(posed.read_text())
    assert doc["pairs"] == [[0, 1], [2, 3], [4, 5]] and len(doc["frames"]) == 6
    out = tmp_path / "bench"
    p = dcorr("benchmark", "--source", str(posed), "--matcher", "sift-ratio+none", "--matcher", "sift-nn+ransac",
              "--protocol", "superglue", "--no-upscale", "--out", str(out), "--quiet", "--workers", "1")
    assert "| sift-ratio+none | 3 |" in p.stdout and "| sift-nn+ransac | 3 |" in p.stdout
    rep = json.loads((out / "benchmark.json").read_text())
    rows = pq.read_table(out / "per_pair.parquet").to_pylist()
    assert rep["protocol"] == "superglue" and rep["estimator"] == "opencv-ransac"
    for r in rep["rows"]:
        mine = [x for x in rows if x["row"] == r["row"]]
        assert len(mine) == r["pairs"] == 3  # every row on the same pairs
        errs = [max(x["err_R"], x["err_t"]) for x in mine]
        for t in (5, 10, 20):
            assert r[f"auc{t}"] == pytest.approx(100 * trapezoid_auc(errs, t), abs=1e-9)
        assert r["failures"] == sum(x["failure"] is not None for x in mine)
        assert min(x["err_R"] for x in mine) < 3  # rotations are found (translations of short baselines less so)
    assert {x["key"] for x in rows if x["row"] == "sift-nn+ransac"} == {x["key"] for x in rows if x["row"] ==
                                                                         "sift-ratio+none"}
    assert (out / "benchmark.png").stat().st_size > 1000


def _bright(img: np.ndarray) -> tuple[int, int]:
    y, x = np.unravel_index(np.argmax(img), img.shape)
    return int(x), int(y)


def test_a_resize_and_an_exif_rotation_keep_the_geometry(tmp_path):
    """A 3-D point seen in both frames, projected with the imported (scaled, turned) K and pose, lands
    where np.rot90 / cv2.resize move its pixel: SuperGlue's rotate_intrinsics / rotate_pose_inplane."""
    truth = pair_list(tmp_path, pairs=[(0, 8)], rot=[(1, 3)])
    K, T0, T8 = truth["K"], truth["T"][0], truth["T"][8]
    posed = tmp_path / "posed.json"
    dcorr("import", "pairs", str(tmp_path / "pairs.txt"), "--images", str(tmp_path / "imgs"), "--out", str(posed),
          "--resize", "160", "120")
    doc = json.loads(posed.read_text())
    X = np.linalg.inv(T0) @ np.array([0.1, 0.05, 4.0, 1.0])  # a world point 4 m in front of camera 0
    w, h = truth["size"]
    for side, (T, rot) in enumerate(((T0, 1), (T8, 3))):
        x = K @ (T @ X)[:3]
        px = x[:2] / x[2]
        dot = np.zeros((h, w), np.float32)
        dot[int(round(px[1])), int(round(px[0]))] = 1.0
        moved = np.rot90(cv2.resize(dot, (160, 120), interpolation=cv2.INTER_AREA), k=rot)
        f = doc["frames"][side]
        y = np.array(f["K"]) @ (np.array(f["T_cw"]) @ (T0 @ X))[:3]  # world of the posed JSON: camera 0 (unturned)
        got = y[:2] / y[2]
        assert np.abs(got - np.array(_bright(moved))).max() <= 1.0, (side, got, _bright(moved))
        img = cv2.imread(str(posed.parent / f["image"]))
        assert img.shape[:2] == (moved.shape[0], moved.shape[1])


@pytest.mark.parametrize("line,needle", [
    ("a.png b.png 0 0 1 2 3", "line 2: expected 38 fields"),
    ("a.png b.png 5 0 " + " ".join(["1"] * 34), "line 2: rotations must be 0, 1, 2 or 3"),
    ("../x.png b.png 0 0 " + " ".join(_f(np.eye(3)) * 2 + _f(np.eye(4) + np.eye(4, k=3))), "outside --images"),
    ("a.png b.png 0 0 " + " ".join(_f(np.eye(3)) * 2 + _f(2 * np.eye(4))), "not a rigid transform"),
    ("a.png b.png 0 0 " + " ".join(_f(np.eye(3)) * 2 + _f(np.eye(4))), "T_0to1's ‖t‖ ≤ 1e-05"),  # t = 0: no direction
    ("a.png c.png 0 0 " + " ".join(_f(np.eye(3)) * 2 + _f(np.eye(4) + np.eye(4, k=3))), "image 'c.png' is missing"),
    ("a.png b.png 0 0 " + " ".join(_f(1e300 * np.eye(3)) * 2 + _f(np.eye(4) + np.eye(4, k=3))), "focal lengths"),
    ("pipe:x b.png 0 0 " + " ".join(_f(np.eye(3)) * 2 + _f(np.eye(4) + np.eye(4, k=3))), "not a local path"),
])
def test_a_bad_line_is_one_error_naming_it_and_nothing_is_written(tmp_path, line, needle):
    from helpers import one_line

    (tmp_path / "imgs").mkdir()
    for n in ("a.png", "b.png"):
        cv2.imwrite(str(tmp_path / "imgs" / n), np.zeros((48, 64, 3), np.uint8))
    good = "a.png b.png 0 0 " + " ".join(_f(np.eye(3)) * 2 + _f(np.eye(4) + np.eye(4, k=3)))  # t = (1, 0, 0)
    (tmp_path / "pairs.txt").write_text(good + "\n" + line + "\n")
    out = tmp_path / "posed.json"
    p = dcorr("import", "pairs", str(tmp_path / "pairs.txt"), "--images", str(tmp_path / "imgs"), "--out", str(out),
              "--resize", "64", "48", check=False)
    one_line(p, 2, needle)
    assert sorted(x.name for x in tmp_path.iterdir()) == ["imgs", "pairs.txt"]
    assert sorted(x.name for x in (tmp_path / "imgs").iterdir()) == ["a.png", "b.png"]


def _objects(items: list) -> np.ndarray:
    a = np.empty(len(items), dtype=object)
    for i, x in enumerate(items):  # element by element: numpy would unpack tuples and arrays
        a[i] = x
    return a


@pytest.mark.parametrize("layout", ["pickle", "npz"])
def test_a_megadepth_scene_info_npz_imports_without_unpickling(tmp_path, layout):
    """LoFTR's scene-info layout (object arrays: image paths with None, K, world-to-camera poses,
    pair_infos ((i, j), overlap, central matches)) → posed JSON with its pairs; T_0to1 = T_j T_i⁻¹.
    `pickle`: the byte layout of LoFTR's real files (assets/megadepth_test_1500_scene_info/*.npz are
    protocol-4 pickles of a dict, first bytes 80 04, pair_infos a list of (int64 array, float64,
    array) tuples), which the old reader refused as "not an .npz"; `npz`: numpy's zip layout."""
    from dcorr.datagen.sources import synthetic

    sc = synthetic.scene(SCENE)
    K = synthetic.intrinsics(sc)
    root = tmp_path / "test"
    (root / "Undistorted_SfM" / "0015" / "images").mkdir(parents=True)
    idx = [0, 5, 10, 15]
    names, Ks, poses = [], [], []
    for k in idx:
        T = synthetic.pose(sc, k, 0)
        name = f"Undistorted_SfM/0015/images/{k}.jpg"
        cv2.imwrite(str(root / name), synthetic.render(sc, T, 0, k)[0][..., ::-1])
        names.append(name)
        Ks.append(K)
        poses.append(T)
    names.append(None)
    Ks.append(None)
    poses.append(None)
    npz = tmp_path / "0015_0.1_0.3.npz"
    info = {"image_paths": _objects(names), "depth_paths": _objects([None] * 5), "intrinsics": _objects(Ks),
            "poses": _objects(poses)}
    if layout == "pickle":
        import pickle

        info["pair_infos"] = [(np.array([i, j]), np.float64(o), np.array([873.151, 502.523, 824.958, 573.615]))
                              for (i, j), o in (((0, 1), 0.6), ((1, 3), 0.35), ((2, 3), 0.5))]
        npz.write_bytes(pickle.dumps(info, protocol=4))
        assert npz.read_bytes()[:2] == b"\x80\x04"
    else:
        info["pair_infos"] = _objects([((0, 1), 0.6, np.zeros((4, 2))), ((1, 3), 0.35, np.zeros((2, 2))),
                                       ((2, 3), 0.5, np.zeros((0, 2)))])
        np.savez(npz, **info)
    out = tmp_path / "md.json"
    p = dcorr("import", "megadepth-npz", str(npz), "--root", str(root), "--out", str(out))
    assert json.loads(p.stdout.split(": ", 1)[1]) == {"pairs": 3, "frames": 4, "with_depth": 0}
    doc = json.loads(out.read_text())
    assert doc["overlap"] == [0.6, 0.35, 0.5]
    for (a, b), (i, j) in zip(doc["pairs"], [(0, 1), (1, 3), (2, 3)], strict=True):
        Ta, Tb = np.array(doc["frames"][a]["T_cw"]), np.array(doc["frames"][b]["T_cw"])
        np.testing.assert_allclose(Tb @ np.linalg.inv(Ta), poses[j] @ np.linalg.inv(poses[i]), atol=1e-12)
    np.testing.assert_allclose(doc["frames"][0]["K"], K)


def test_a_hostile_npz_is_refused_without_running_anything(tmp_path):
    import os

    from helpers import one_line

    marker = tmp_path / "PWNED"

    class Evil:
        def __reduce__(self):
            return (os.system, (f"touch {marker}",))

    npz = tmp_path / "evil.npz"
    (tmp_path / "root").mkdir()
    np.savez(npz, image_paths=_objects([Evil(), "a"]), intrinsics=np.zeros(2), poses=np.zeros(2),
             pair_infos=np.zeros(2))
    one_line(dcorr("import", "megadepth-npz", str(npz), "--root", str(tmp_path / "root"), "--out",
                   str(tmp_path / "x.json"), check=False), 2, "refused pickle global")
    assert not marker.exists()


def test_the_safe_npz_reader_equals_numpys_own_on_data(tmp_path):
    """Independent truth: numpy's own (unsafe) loader on a file of the scene-info's kinds of members —
    str / None object arrays, object arrays of float / float32 arrays, tuples with numpy scalars, a
    2-D object array, plain numeric arrays — gives the same values as the stack machine."""
    from dcorr.datagen.importers.safe_npz import read_npz

    rng = np.random.default_rng(0)
    members = {"paths": _objects(["a/b.jpg", None, "c.jpg"]),
               "K": _objects([rng.normal(size=(3, 3)), None, rng.normal(size=(3, 3)).astype(np.float32)]),
               "pairs": _objects([((0, 1), np.float64(0.25), rng.normal(size=(2, 2))), ((1, 2), 0.5, np.zeros(0))]),
               "grid": np.array([[1, "x"], [None, 2.5]], dtype=object),
               "overlap": rng.random((3, 3)), "ids": np.arange(5, dtype=np.int16)}
    np.savez(tmp_path / "m.npz", **members)
    ours, ref = read_npz(str(tmp_path / "m.npz")), dict(np.load(tmp_path / "m.npz", allow_pickle=True))

    def same(a, b) -> bool:
        if isinstance(b, np.ndarray):
            if not isinstance(a, np.ndarray) or a.shape != b.shape or a.dtype != b.dtype:
                return False
            return all(same(x, y) for x, y in zip(a.ravel(), b.ravel(), strict=True)) if b.dtype == object \
                else bool(np.array_equal(a, b))
        if isinstance(b, tuple):
            return isinstance(a, tuple) and len(a) == len(b) and all(same(x, y) for x, y in zip(a, b, strict=True))
        return a == b

    assert ours.keys() == ref.keys()
    for k in ref:
        assert same(ours[k], ref[k]), k
