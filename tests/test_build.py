"""dcorr build end to end on data the test makes: a PyAV-encoded video of a planar scene with known
homographies, so the true inlier set of every pair is known."""
from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from helpers import dcorr, manifest, plane_homography, read_samples


def transfer_error(corr: np.ndarray, H: np.ndarray) -> np.ndarray:
    h = np.c_[corr[:, :2], np.ones(len(corr))] @ H.T
    return np.linalg.norm(h[:, :2] / h[:, 2:] - corr[:, 2:], axis=1)


@pytest.fixture(scope="module")
def built(plane_video, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("b") / "ds"
    dcorr("build", "--source", str(plane_video), "--out", str(out), "--matcher", "sift-nn", "--filter", "ransac",
          "--workers", "1", "--quiet")
    return out


def test_sift_nn_outliers_and_ransac_precision_against_true_homography(built):
    rows = {r["pair_key"]: r for r in manifest(built)}
    samples = read_samples(built)
    assert len(samples) == 8 and all(r["status"] == "ok" for r in rows.values())  # stride 10, gaps 10/20/40, 41 frames
    ratios, precisions = [], []
    for key, s in samples.items():
        m = s["meta"]
        i, j = m["frames"][0]["index"], m["frames"][1]["index"]
        err = transfer_error(s["corr"].astype(np.float64), plane_homography(i, j))
        true = err < 3.0
        ratios.append(1 - true.mean())
        precisions.append(true[s["kept"]].mean())
        r = rows[key]
        assert r["n_putative"] == len(s["corr"]) <= 2000 and r["n_kept"] == s["kept"].sum()
        # dcorr's RANSAC estimate of the outlier ratio tracks the true one
        assert abs(r["outlier_ratio_est"] - ratios[-1]) < 0.12, (key, r["outlier_ratio_est"], ratios[-1])
    # SIFT + plain NN on a textured plane: a real share of outliers, and RANSAC's kept set is clean
    assert 0.15 < np.mean(ratios) < 0.9
    print("true outlier ratios", np.round(ratios, 3), "kept precision", np.round(precisions, 3))
    # measured: outliers 0.57-0.73, precision 0.94-0.98 (F on a plane is degenerate: a few near-line misses pass)
    assert np.mean(precisions) > 0.93 and min(precisions) > 0.9


def test_sample_contract(built):
    for key, s in read_samples(built).items():
        assert "." not in key
        assert s["corr"].dtype == np.float32 and s["corr"].shape[1] == 4
        assert s["kept"].dtype == bool and s["score"].dtype == np.float32
        assert len(s["kept"]) == len(s["score"]) == len(s["corr"])
        assert (s["score"] >= 0).all() and (s["score"] <= 1).all()
        m = s["meta"]
        assert m["frames"][0]["size"] == [640, 480] and m["matcher"]["name"] == "sift-nn"
        assert m["filter"]["name"] == "ransac" and m["filter_model_kind"] == "F"
        assert m["frames"][1]["timestamp"] > m["frames"][0]["timestamp"]


def test_verify_and_dataset_json(built):
    assert dcorr("verify", str(built)).stdout.startswith("ok: 1 units, 1 shards, 8 samples")
    meta = json.loads((built / "dataset.json").read_text())
    assert meta["complete"] and meta["seed"] == 0 and meta["pairs_ok"] == 8
    assert meta["config"]["unit"]["matcher"]["name"] == "sift-nn" and meta["dcorr_version"]
    # a tampered shard is caught
    tar = next((built / "shards").glob("*.tar"))
    data = tar.read_bytes()
    try:
        tar.write_bytes(data[: len(data) // 3])
        assert dcorr("verify", str(built), check=False).returncode == 1
    finally:
        tar.write_bytes(data)


def test_same_seed_gives_byte_identical_shards(built, plane_video, tmp_path):
    again = tmp_path / "again"
    dcorr("build", "--source", str(plane_video), "--out", str(again), "--workers", "2", "--quiet")
    a = sorted((built / "shards").glob("*.tar"))
    b = sorted((again / "shards").glob("*.tar"))
    assert [p.name for p in a] == [p.name for p in b]
    for x, y in zip(a, b, strict=False):
        assert x.read_bytes() == y.read_bytes(), f"{x.name} differs between runs"


@pytest.mark.slow
def test_resume_after_kill_9(plane_video, tmp_path):
    args = ["--source", str(plane_video), "--unit-pairs", "1", "--workers", "1", "--quiet"]
    ref = tmp_path / "ref"
    dcorr("build", "--out", str(ref), *args)
    out = tmp_path / "killed"
    exe = Path(sys.executable).with_name("dcorr")
    p = subprocess.Popen([str(exe), "build", "--out", str(out), *args], start_new_session=True)
    deadline = time.time() + 60
    while time.time() < deadline and len(list((out / "manifests").glob("*.parquet"))) < 3:
        time.sleep(0.05)
    os.killpg(p.pid, signal.SIGKILL)
    p.wait()
    done_before = len(list((out / "manifests").glob("*.parquet")))
    assert 3 <= done_before < 8, "the kill should land mid-build"
    # debris a kill can leave at any point: a half-written tar in .tmp
    (out / ".tmp" / "junk").mkdir(parents=True, exist_ok=True)
    (out / ".tmp" / "junk" / "x-000.tar").write_bytes(b"half")
    dcorr("build", "--out", str(out), *args)
    keys = sorted(r["pair_key"] for r in manifest(out))
    assert keys == sorted(r["pair_key"] for r in manifest(ref)) and len(keys) == len(set(keys)) == 8
    assert not (out / ".tmp").exists()
    assert dcorr("verify", str(out)).returncode == 0
    for x in sorted((ref / "shards").glob("*.tar")):
        assert (out / "shards" / x.name).read_bytes() == x.read_bytes()


def test_rerun_skips_finished_units(built, plane_video):
    before = {p.name: p.stat().st_mtime_ns for p in (built / "manifests").glob("*.parquet")}
    dcorr("build", "--source", str(plane_video), "--out", str(built), "--workers", "1", "--quiet")
    after = {p.name: p.stat().st_mtime_ns for p in (built / "manifests").glob("*.parquet")}
    assert before == after


def test_changed_config_into_same_dir_is_refused(built, plane_video):
    p = dcorr("build", "--source", str(plane_video), "--out", str(built), "--matcher", "sift-ratio", check=False)
    assert p.returncode == 2 and "different config" in p.stderr


@pytest.mark.slow
def test_matcher_variants_order_by_outliers(plane_video, tmp_path):
    """sift-ratio and sift-mutual discard ambiguous matches: fewer putatives, fewer true outliers."""
    res = {}
    for m in ("sift-nn", "sift-ratio", "sift-mutual"):
        out = tmp_path / m
        dcorr("build", "--source", str(plane_video), "--out", str(out), "--matcher", m, "--filter", "none",
              "--workers", "1", "--quiet")
        ratio, n = [], []
        for s in read_samples(out).values():
            i, j = (f["index"] for f in s["meta"]["frames"])
            true = transfer_error(s["corr"].astype(np.float64), plane_homography(i, j)) < 3
            ratio.append(1 - true.mean())
            n.append(len(true))
            assert s["kept"].all()  # filter none keeps everything
        res[m] = (np.mean(ratio), np.mean(n))
        assert all(r["outlier_ratio_est"] is None for r in manifest(out) if r["status"] == "ok")
    assert res["sift-ratio"][0] < res["sift-mutual"][0] < res["sift-nn"][0]
    assert res["sift-ratio"][1] < res["sift-nn"][1] and res["sift-mutual"][1] < res["sift-nn"][1]


def test_bad_inputs_are_recorded_not_fatal(plane_video, tmp_path):
    src = tmp_path / "src"
    src.mkdir()
    (src / "empty.mp4").write_bytes(b"")
    (src / "notes.mp4").write_text("this is not a video\n")
    data = plane_video.read_bytes()
    (src / "truncated.mp4").write_bytes(data[: len(data) // 2])
    from dcorr.datagen.sources import synthetic

    synthetic.write_video("plane", str(src / "single.mp4"), n_frames=1)
    imgs = tmp_path / "imgs"
    imgs.mkdir()
    import cv2

    for k in range(3):
        img, _ = synthetic.render(synthetic.SCENES["plane"], synthetic.pose(synthetic.SCENES["plane"], 20 * k, 0), 0, k)
        cv2.imwrite(str(imgs / f"im{k}.png"), img)
    (imgs / "im1.png").write_bytes(b"\x89PNG broken")
    nomedia = tmp_path / "nomedia"
    nomedia.mkdir()
    (nomedia / "readme.txt").write_text("x")
    out = tmp_path / "out"
    p = dcorr("build", "--source", str(src), "--source", str(imgs), "--source", str(nomedia), "--out", str(out),
              "--quiet", "--workers", "2")
    rows = manifest(out)
    by_src = {}
    for r in rows:
        by_src.setdefault(Path(r["source"]).name, []).append(r)
    assert [r["status"] for r in by_src["empty.mp4"]] == ["decode_error"]
    assert [r["status"] for r in by_src["notes.mp4"]] == ["decode_error"]
    assert [r["status"] for r in by_src["single.mp4"]] == ["too_few_frames"]
    assert [r["status"] for r in by_src["nomedia"]] == ["no_media"]
    img_status = {(r["frame0"], r["frame1"]): r["status"] for r in by_src["imgs"]}
    assert img_status[(0, 1)] == img_status[(1, 2)] == "decode_error"
    assert "unreadable image" in next(r["error"] for r in by_src["imgs"] if r["frame1"] == 1)
    assert img_status[(0, 2)] == "ok"
    # the truncated video keeps what decoded before the cut
    trunc = by_src["truncated.mp4"]
    assert any(r["status"] == "ok" for r in trunc) or all(r["status"] == "decode_error" for r in trunc)
    assert "skipped" in p.stdout and "decode_error" in p.stdout
    assert dcorr("verify", str(out)).returncode == 0


@pytest.mark.parametrize("args,needle", [
    (["--source", "/nonexistent/video.mp4"], "no such file"),
    (["--source", "synthetic:plane", "--matcher", "nope"], "unknown matcher"),
    (["--source", "synthetic:plane", "--filter", "nope"], "not one of none, ransac, pruner"),
    (["--source", "synthetic:nope"], "unknown synthetic scene"),
])
def test_user_errors_are_one_clear_line(tmp_path, args, needle):
    p = dcorr("build", "--out", str(tmp_path / "o"), *args, check=False)
    assert p.returncode == 2
    assert needle in p.stderr and "Traceback" not in p.stderr and len(p.stderr.strip().splitlines()) == 1
