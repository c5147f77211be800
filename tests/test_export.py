"""`dcorr export hloc|colmap|oanet`: each output read back by the tool's own reader — h5py in hloc's layout
(its get_keypoints / get_matches logic written here), pycolmap's Database, dcorr's own `import hdf5` (the
OANet layout) — and every value equal to the dataset's."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from helpers import dcorr, read_samples


@pytest.fixture(scope="module")
def ds(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("export") / "ds"
    dcorr("build", "--source", "synthetic:small", "--out", str(out), "--max-pairs", "5", "--quiet", "--workers", "1")
    return out


def _hloc_names_to_pair(name0, name1, separator="/"):
    return separator.join((name0.replace("/", "-"), name1.replace("/", "-")))


def _hloc_get_matches(path, name0, name1):
    """hloc.utils.io.get_matches: matches0 → (idx, matches0[idx]) pairs, with scores."""
    import h5py

    with h5py.File(str(path), "r", libver="latest") as f:
        g = f[_hloc_names_to_pair(name0, name1)]
        m, sc = g["matches0"][()], g["matching_scores0"][()]
    idx = np.where(m != -1)[0]
    return np.stack([idx, m[idx]], -1), sc[idx]


def test_hloc_features_and_matches_read_back_as_the_datasets_putatives(ds, tmp_path):
    import h5py

    from dcorr.pipelines.export import image_name

    out = tmp_path / "hloc"
    rep = json.loads(dcorr("export", "hloc", str(ds), "--out", str(out)).stdout.split(": ", 1)[1])
    samples = read_samples(ds)
    assert rep["pairs"] == len(samples) and (out / "pairs.txt").read_text().count("\n") == len(samples)
    with h5py.File(out / "features.h5", "r") as f:
        kp = {n: f[n]["keypoints"][()] for n in f}
    for s in samples.values():
        n0, n1 = image_name(s["meta"], 0), image_name(s["meta"], 1)
        m, sc = _hloc_get_matches(out / "matches.h5", n0, n1)
        got = np.c_[kp[n0][m[:, 0]], kp[n1][m[:, 1]]]
        want: dict = {}
        for r, v in zip(s["corr"].tolist(), s["score"].tolist(), strict=True):  # an exact repeat: its best score
            want[tuple(r)] = max(v, want.get(tuple(r), -np.inf))
        assert len(got) >= 0.85 * len(want)  # a keypoint of image 0 with two partners keeps one (SIFT orientations)
        for r, v in zip(got.tolist(), sc.tolist(), strict=True):
            assert tuple(r) in want and want[tuple(r)] == pytest.approx(v)  # each match is a putative, its score
    assert rep["putatives_not_in_matches0"] == sum(len({tuple(r) for r in s["corr"].tolist()}) for s in
                                                   samples.values()) - sum(
        len(_hloc_get_matches(out / "matches.h5", image_name(s["meta"], 0), image_name(s["meta"], 1))[0])
        for s in samples.values())


def test_colmap_database_holds_the_putatives_and_the_kept_set(ds, tmp_path):
    import pycolmap

    from dcorr.pipelines.export import image_name

    out = tmp_path / "colmap"
    dcorr("export", "colmap", str(ds), "--out", str(out))
    db = pycolmap.Database.open(str(out / "database.db"))
    ids = {im.name: im.image_id for im in db.read_all_images()}
    for s in read_samples(ds).values():
        a, b = ids[image_name(s["meta"], 0)], ids[image_name(s["meta"], 1)]
        kp0, kp1 = db.read_keypoints(a)[:, :2] - 0.5, db.read_keypoints(b)[:, :2] - 0.5  # corner → centre
        m = db.read_matches(a, b)
        # every putative, in order (± float32's rounding of the 0.5 px shift)
        np.testing.assert_allclose(np.c_[kp0[m[:, 0]], kp1[m[:, 1]]], s["corr"], atol=1e-4, rtol=0)
        tvg = db.read_two_view_geometry(a, b)
        inl = tvg.inlier_matches
        np.testing.assert_allclose(np.c_[kp0[inl[:, 0]], kp1[inl[:, 1]]], s["corr"][s["kept"]], atol=1e-4, rtol=0)
        assert len(inl) == s["kept"].sum() and tvg.config == pycolmap.TwoViewGeometryConfiguration.CALIBRATED
        cam = db.read_camera(db.read_image(a).camera_id)
        K = np.asarray(s["meta"]["frames"][0]["K"])
        np.testing.assert_allclose(cam.params, [K[0, 0], K[1, 1], K[0, 2] + 0.5, K[1, 2] + 0.5])
    db.close()


def test_oanet_dump_imports_back_with_the_same_values(ds, tmp_path):
    import h5py

    out = tmp_path / "oanet"
    dcorr("export", "oanet", str(ds), "--out", str(out))
    (dump,) = out.glob("*.hdf5")
    with h5py.File(dump, "r") as f:
        keys = json.loads(f.attrs["dcorr_keys"])
        assert sorted(f.keys()) == sorted(("xs", "ys", "Rs", "ts", "ratios", "mutuals", "cx1s", "cy1s", "cx2s",
                                           "cy2s", "f1s", "f2s")) and f["xs"]["0"].shape[0] == 1
    back = tmp_path / "back"
    dcorr("import", "hdf5", str(dump), "--out", str(back))
    ours, theirs = read_samples(ds), sorted(read_samples(back).values(), key=lambda s: s["meta"]["frames"][0]["index"])
    assert len(theirs) == len(keys) == len(ours)
    for k, s in zip(keys, theirs, strict=True):
        np.testing.assert_array_equal(s["gt_err"], ours[k]["gt_err"])
        np.testing.assert_allclose(s["corr"], ours[k]["corr"], atol=2e-3)  # float32 normalised and back
        np.testing.assert_allclose(s["meta"]["gt"]["R"], ours[k]["meta"]["gt"]["R"], atol=1e-6)
        np.testing.assert_allclose(1 - s["score"], 1 - ours[k]["score"], atol=1e-6)


def test_export_refuses_a_folder_that_is_not_new_and_leaves_nothing_on_failure(ds, tmp_path):
    from helpers import one_line

    (tmp_path / "full").mkdir()
    (tmp_path / "full" / "mine.txt").write_text("x")
    one_line(dcorr("export", "hloc", str(ds), "--out", str(tmp_path / "full"), check=False), 2, "new or empty")
    one_line(dcorr("export", "hloc", str(ds), "--out", str(ds / "exp"), check=False), 2, "")
    assert not (ds / "exp").exists()
