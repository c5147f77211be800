"""Every protocol equals its reference's code (tests/references.py) pair by pair on identical
matches with 50–90 % outliers: per-pair errors to 1e-6°, failures identical, AUC / mAP to 0.01.
The old call (10 000 RANSAC iterations, float32 normalised coordinates, a fresh mask per E
candidate, thresholds in the wrong pixels) fails these: the issue measured AUC@5 +24–32 points.

At the estimator (random scenes: two cameras of different K, pixel noise, outliers uniform in the
image) and end to end through `dcorr benchmark` (a pair list of a synthetic room, SIFT-NN putatives
of enlarged images, every putative to the estimator; an OANet-layout dump through `import hdf5`)."""
from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest

import references as ref
from helpers import dcorr

from dcorr.model import pose
from dcorr.model.metrics import oanet_map, pose_auc
from dcorr.pipelines.benchmarks import protocol

W, H = 640, 480


def scene(seed: int):
    """Pixel matches of one random pair: (corr (N, 4) float32, K0, K1, R, t, outlier ratio)."""
    rng = np.random.default_rng(seed)
    Ks = [np.array([[f, 0, cx], [0, f * rng.uniform(0.97, 1.03), cy], [0, 0, 1.0]])
          for f, cx, cy in zip(rng.uniform(400, 900, 2), rng.uniform(300, 340, 2), rng.uniform(220, 260, 2),
                               strict=True)]
    R = cv2.Rodrigues(rng.normal(0, 0.15, 3))[0]
    t = rng.normal(0, 1, 3) + [1.0, 0, 0]
    t /= np.linalg.norm(t)
    n = int(rng.integers(150, 450))
    X = rng.uniform([-3, -2, 4], [3, 2, 12], (n, 3))
    x0 = X @ Ks[0].T
    x1 = (X @ R.T + t) @ Ks[1].T
    corr = np.c_[x0[:, :2] / x0[:, 2:], x1[:, :2] / x1[:, 2:]] + rng.normal(0, 0.5, (n, 4))
    r = rng.uniform(0.5, 0.9)
    out = rng.random(n) < r
    corr[out] = rng.uniform([0, 0, 0, 0], [W, H, W, H], (int(out.sum()), 4))
    return corr.astype(np.float32), Ks[0], Ks[1], R, t, float(out.mean())


SCENES = [scene(s) for s in range(12)]  # (a dump of 12 pairs uses them all)


def _dcorr_errors(name: str, corr, K0, K1, R, t, scales=None):
    est = pose.estimate_pixels(corr, (K0, K1), protocol(name).pose, scales, [(W, H), (W, H)])
    return None if not est.ok else pose.errors(R, t, est)


def _compare(ours: list, theirs: list) -> None:
    assert [o is None for o in ours] == [r is None for r in theirs]  # failures identical
    diff = max((abs(a - b) for o, r in zip(ours, theirs, strict=True) if o is not None for a, b in
                zip(o, r, strict=True)), default=0.0)
    assert diff < 1e-6, diff
    e_ours = [np.inf if o is None else max(o) for o in ours]
    e_ref = [np.inf if r is None else max(r) for r in theirs]
    np.testing.assert_allclose(pose_auc(e_ours), pose_auc(e_ref), atol=1e-4)  # 0.01 points
    np.testing.assert_allclose(oanet_map(e_ours), oanet_map(e_ref), atol=1e-4)


def test_the_outlier_ratios_are_the_issues_50_to_90_percent():
    r = [s[-1] for s in SCENES]
    assert 0.45 < min(r) and max(r) < 0.93


@pytest.mark.parametrize("n", [pytest.param(3, id="3-scenes"),
                               pytest.param(len(SCENES), id="all", marks=pytest.mark.slow)])
def test_superglue_equals_estimate_pose_on_the_resized_image(n):
    """Matches in the protocol's image (× 1600/640, as `--resize 1600` enlarges 640 × 480 YFCC
    images), K scaled as scale_intrinsics, 1 px there (the quick suite: the first 3 scenes)."""
    s = 1600 / W
    ours, theirs = [], []
    for corr, K0, K1, R, t, _ in SCENES[:n]:
        ours.append(_dcorr_errors("superglue", corr, K0, K1, R, t, scales=((s, s), (s, s))))
        S = np.diag([s, s, 1.0])
        theirs.append(ref.superglue(corr[:, :2].astype(np.float64) * s, corr[:, 2:].astype(np.float64) * s, S @ K0,
                                    S @ K1, R, t))
    _compare(ours, theirs)


@pytest.mark.slow
def test_loftr_equals_estimate_pose_in_float32_on_the_original_pixels():
    s = 840 / W  # LoFTR matches at 840 but scales keypoints back: the threshold stays in original pixels
    ours = [_dcorr_errors("loftr", c, K0, K1, R, t, scales=((s, s), (s, s))) for c, K0, K1, R, t, _ in SCENES]
    theirs = [ref.loftr(c[:, :2], c[:, 2:], K0, K1, R, t) for c, K0, K1, R, t, _ in SCENES]
    _compare(ours, theirs)


@pytest.mark.slow
def test_oanet_equals_eval_decompose_on_normalised_float64():
    ours = [_dcorr_errors("oanet", c, K0, K1, R, t) for c, K0, K1, R, t, _ in SCENES]
    theirs = []
    for c, K0, K1, R, t, _ in SCENES:
        x = c.astype(np.float64)
        x1 = (x[:, :2] - K0[[0, 1], [2, 2]]) / K0[[0, 1], [0, 1]]
        x2 = (x[:, 2:] - K1[[0, 1], [2, 2]]) / K1[[0, 1], [0, 1]]
        theirs.append(ref.oanet(x1, x2, R, t))
    _compare(ours, theirs)


def test_the_old_call_differs_from_the_reference():
    """The regression this file guards: 10 000 iterations and float32 coordinates (dcorr's old
    superglue call) change the per-pair errors of these scenes and their AUC."""
    from dataclasses import replace

    old = replace(protocol("superglue").pose, max_iters=10000)
    ours, theirs = [], []
    for corr, K0, K1, R, t, _ in SCENES[:2]:
        x = pose.normalise(corr[:, :2], K0, np.float64).astype(np.float32), \
            pose.normalise(corr[:, 2:], K1, np.float64).astype(np.float32)
        est = pose.estimate(x[0], x[1], old, (K0[0, 0], K0[1, 1], K1[0, 0], K1[1, 1]))
        ours.append(max(pose.errors(R, t, est)))
        r = ref.superglue(corr[:, :2].astype(np.float64), corr[:, 2:].astype(np.float64), K0, K1, R, t)
        theirs.append(np.inf if r is None else max(r))
    assert max(abs(a - b) for a, b in zip(ours, theirs, strict=True) if np.isfinite(a + b)) > 1e-3


@pytest.mark.extras
def test_gluefactory_equals_poselib_with_the_cameras():
    pytest.importorskip("poselib")
    s = 1600 / W
    ours, theirs = [], []
    for corr, K0, K1, R, t, _ in SCENES:
        ours.append(_dcorr_errors("gluefactory", corr, K0, K1, R, t, scales=((s, s), (s, s))))
        S = np.diag([s, s, 1.0])
        got = ref.gluefactory_pose(corr[:, :2] * s, corr[:, 2:] * s, S @ K0, S @ K1, (W * s, H * s), (W * s, H * s))
        theirs.append(None if got is None else ref.angle_errors(R, t, *got))
    _compare(ours, theirs)


# --- end to end: `dcorr benchmark` on a pair list and on an OANet-layout dump -----------------------

def _stored(data: Path) -> dict:
    from dcorr.manifests.codec import decode_sample
    from dcorr.manifests.reader import Dataset, read_tar

    return {s["__key__"]: s for sh in Dataset(data).shards() for s in map(decode_sample, read_tar(sh))}


def _per_pair(out: Path, row: str) -> dict:
    import pyarrow.parquet as pq

    return {r["key"]: r for r in pq.read_table(out / "per_pair.parquet").to_pylist() if r["row"] == row}


@pytest.mark.slow
@pytest.mark.parametrize("name", ["superglue", "loftr"])
def test_benchmark_on_a_pair_list_equals_the_reference_pair_by_pair(tmp_path, name):
    """SIFT-NN putatives of the synthetic room, every one to the estimator (+none): the stored
    matches and K, taken into the protocol's pixels as SuperGlue / LoFTR take them, through the
    reference's estimate_pose, give benchmark's per-pair errors."""
    from test_benchmark import pair_list

    pair_list(tmp_path, pairs=[(0, 8), (10, 20), (30, 40), (5, 25)])
    posed = tmp_path / "posed.json"
    dcorr("import", "pairs", str(tmp_path / "pairs.txt"), "--images", str(tmp_path / "imgs"), "--out", str(posed))
    out = tmp_path / name
    dcorr("benchmark", "--source", str(posed), "--matcher", "sift-nn+none", "--protocol", name, "--resize", "640",
          "--out", str(out), "--quiet", "--workers", "1")  # 320 × 240 enlarged to 640 (the protocols' 1600 / 840: slow)
    got = _per_pair(out, "sift-nn+none")
    samples = _stored(out / "data" / "sift-nn-none")
    assert sorted(got) == sorted(samples) and len(got) == 4
    ours, theirs = [], []
    for key, s in samples.items():
        meta = s["meta"]
        K0, K1 = (np.asarray(f["K"], np.float64) for f in meta["frames"])
        R, t = np.asarray(meta["gt"]["R"]), np.asarray(meta["gt"]["t"])
        (w, h), sc = meta["frames"][0]["size"], meta["frames"][0]["scale"]
        assert sc == pytest.approx(640 / max(w, h)) and sc > 1  # enlarged for matching
        c = s["corr"]
        if name == "superglue":
            sx, sy = round(w * sc) / w, round(h * sc) / h  # process_resize's size, scale_intrinsics' scales
            S = np.diag([sx, sy, 1.0])
            r = ref.superglue(c[:, :2].astype(np.float64) * [sx, sy], c[:, 2:].astype(np.float64) * [sx, sy],
                              S @ K0, S @ K1, R, t)
        else:
            r = ref.loftr(c[:, :2], c[:, 2:], K0, K1, R, t)
        theirs.append(r)
        ours.append(None if got[key]["failure"] else (got[key]["err_R"], got[key]["err_t"]))
    _compare(ours, theirs)
    doc = json.loads((out / "benchmark.json").read_text())
    e = [np.inf if r is None else max(r) for r in theirs]
    assert doc["rows"][0]["auc5"] == pytest.approx(100 * pose_auc(e)[0], abs=0.01)


def oanet_dump(path: Path, n_pairs: int = 12) -> list[dict]:
    """An HDF5 file in OANet's dump layout (dump_match/dataset.py): xs (1, N, 4) normalised, ys the GT
    epipolar distance, Rs, ts, c*, f*; 50–90 % outliers. The dump's camera is f = 512, c = (320, 240)
    and xs lie on a 2⁻¹⁶ grid, so that float32 pixels hold them exactly: the dump's xs and dcorr's stored
    pixels are one set of matches (a real dump's xs round-trip to ~1e-7; see docs/benchmarks.md)."""
    import h5py

    rng = np.random.default_rng(3)
    truth = []
    with h5py.File(path, "w") as h5:
        groups = {g: h5.create_group(g) for g in ("xs", "ys", "Rs", "ts", "ratios", "mutuals", "cx1s", "cy1s", "cx2s",
                                                   "cy2s", "f1s", "f2s")}
        for k in range(n_pairs):
            corr, K0, K1, R, t, _ = SCENES[k]
            xs = np.c_[pose.normalise(corr[:, :2], K0, np.float64), pose.normalise(corr[:, 2:], K1, np.float64)]
            xs = np.round(xs * 2 ** 16) / 2 ** 16  # on a grid: exact in float32, and as pixels x·512 + c
            E = ref_essential(R, t)
            ys = sym_epi(xs, E)
            for g, v in (("xs", xs[None].astype(np.float32)), ("ys", ys[:, None].astype(np.float32)),
                         ("Rs", R.astype(np.float32)), ("ts", t[:, None].astype(np.float32)),
                         ("ratios", rng.random(len(xs)).astype(np.float32)),
                         ("mutuals", np.zeros(len(xs), np.float32)), ("cx1s", np.float32([320])),
                         ("cy1s", np.float32([240])), ("cx2s", np.float32([320])), ("cy2s", np.float32([240])),
                         ("f1s", np.float32([[512, 512]])), ("f2s", np.float32([[512, 512]]))):
                groups[g].create_dataset(str(k), data=v)
            truth.append({"xs": xs.astype(np.float32), "R": R.astype(np.float32), "t": t.astype(np.float32)})
    return truth


def ref_essential(R, t):
    tx = np.array([[0, -t[2], t[1]], [t[2], 0, -t[0]], [-t[1], t[0], 0]])
    return tx @ R


def sym_epi(x, E):
    p1, p2 = np.c_[x[:, :2], np.ones(len(x))], np.c_[x[:, 2:], np.ones(len(x))]
    Ep1, Etp2 = p1 @ E.T, p2 @ E
    return np.sum(p2 * Ep1, 1) ** 2 * (1 / (Ep1[:, 0] ** 2 + Ep1[:, 1] ** 2) + 1 / (Etp2[:, 0] ** 2 + Etp2[:, 1] ** 2))


@pytest.mark.slow
def test_benchmark_on_an_oanet_dump_equals_eval_decompose(tmp_path):
    """`import hdf5` then `benchmark --source DATASET --matcher stored+none --protocol oanet`: OANet's
    test_sample on the dump's xs (float64) and its float32 Rs, ts gives the same per-pair errors."""
    truth = oanet_dump(tmp_path / "dump.hdf5")
    ds = tmp_path / "ds"
    dcorr("import", "hdf5", str(tmp_path / "dump.hdf5"), "--out", str(ds))
    out = tmp_path / "bench"
    p = dcorr("benchmark", "--source", str(ds), "--matcher", "stored+none", "--protocol", "oanet", "--out", str(out),
              "--quiet")
    assert "| stored+none | 12 |" in p.stdout and "mAP@5°" in p.stdout.splitlines()[2]
    got = _per_pair(out, "stored+none")
    samples = _stored(ds)
    ours, theirs = [], []
    for key, s in sorted(samples.items()):
        k = s["meta"]["frames"][0]["index"]
        x = truth[k]["xs"].astype("float64")
        theirs.append(ref.oanet(x[:, :2], x[:, 2:], truth[k]["R"].astype("float64"), truth[k]["t"].astype("float64")))
        ours.append(None if got[key]["failure"] else (got[key]["err_R"], got[key]["err_t"]))
    _compare(ours, theirs)
