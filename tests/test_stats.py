"""dcorr stats / show on data made in the test: every number equals a direct computation."""
from __future__ import annotations

import json
import shutil
from pathlib import Path

import cv2
import numpy as np
import pyarrow.parquet as pq
import pytest

from dcorr.manifests.schema import table
from dcorr.manifests.stats import STATS_KEYS, compute, load
from helpers import dcorr


@pytest.fixture()
def manifest_dir(tmp_path) -> tuple[Path, list[dict]]:
    rng = np.random.default_rng(0)
    rows = []
    for i in range(60):
        m = ["sift-nn", "sift-ratio"][i % 2]
        status = "ok" if i % 7 else ("static" if i % 2 else "too_few_matches")
        n = int(rng.integers(200, 2000))
        kept = int(rng.integers(10, n))
        gt = float(rng.uniform(0.5, 0.99)) if i % 3 else None
        rows.append({"pair_key": f"k{i}", "source": f"src{i % 3}", "matcher": m, "filter": "ransac", "status": status,
                     "n_putative": n if status == "ok" else 0, "n_kept": kept if status == "ok" else 0,
                     "outlier_ratio_est": 1 - kept / n if status == "ok" else None,
                     "outlier_ratio_gt": gt if status == "ok" else None,
                     "kept_precision_gt": float(rng.uniform(0.8, 1)) if (status == "ok" and gt is not None) else None,
                     "kept_recall_gt": float(rng.uniform(0.5, 1)) if (status == "ok" and gt is not None) else None})
    (tmp_path / "manifests").mkdir()
    pq.write_table(table(rows[:30]), tmp_path / "manifests" / "a.parquet")
    pq.write_table(table(rows[30:]), tmp_path / "manifests" / "b.parquet")
    return tmp_path, rows


def test_stats_equal_direct_computation(manifest_dir):
    root, rows = manifest_dir
    rep = compute(load([root]), ["matcher"])
    assert set(rep["overall"]) == set(STATS_KEYS) - {"DIST"}
    for g in rep["groups"] + [rep["overall"]]:
        sel = [r for r in rows if all(r[k] == v for k, v in g["key"].items())]
        ok = [r for r in sel if r["status"] == "ok"]
        assert g["pairs_attempted"] == len(sel) and g["pairs_ok"] == len(ok)
        assert g["skipped"] == {s: sum(r["status"] == s for r in sel) for s in {r["status"] for r in sel} - {"ok"}}
        assert g["correspondences"] == sum(r["n_putative"] for r in ok)
        est = np.array([r["outlier_ratio_est"] for r in ok])
        gt = np.array([r["outlier_ratio_gt"] for r in ok if r["outlier_ratio_gt"] is not None])
        assert g["outlier_ratio_est"]["mean"] == pytest.approx(est.mean(), rel=1e-6)
        assert g["outlier_ratio_gt"]["mean"] == pytest.approx(gt.mean(), rel=1e-6)
        assert g["outlier_ratio_gt"]["count"] == len(gt) and g["outlier_ratio_gt"]["max"] == pytest.approx(gt.max())
        assert g["outlier_ratio_est"]["median"] == pytest.approx(np.median(est), abs=0.02)
        assert g["outlier_ratio_gt"]["hist"] == np.histogram(np.minimum(gt, 0.999999), bins=10, range=(0, 1))[0].tolist()
        assert g["n_putative"]["mean"] == pytest.approx(np.mean([r["n_putative"] for r in ok]))
        prec = [r["kept_precision_gt"] for r in ok if r["kept_precision_gt"] is not None]
        assert g["kept_precision_gt"] == pytest.approx(np.mean(prec), rel=1e-6)
        ratio = [r["outlier_ratio_gt"] if r["outlier_ratio_gt"] is not None else r["outlier_ratio_est"] for r in ok]
        assert g["share_over_90"] == pytest.approx(np.mean(np.array(ratio) > 0.9))


def test_stats_cli_json_and_plot(manifest_dir, tmp_path):
    root, _ = manifest_dir
    png = tmp_path / "p.png"
    p = dcorr("stats", str(root), str(root), "--by", "matcher,source", "--json", "--plot", str(png))
    rep = json.loads(p.stdout)
    assert rep["by"] == ["matcher", "source"] and len(rep["groups"]) == 6
    assert rep["overall"]["pairs_attempted"] == 120  # the same dataset twice: compared side by side
    img = cv2.imread(str(png))
    assert img is not None and img.shape[0] > 200 and img.std() > 5
    assert "overall" in dcorr("stats", str(root)).stdout
    bad = dcorr("stats", str(tmp_path / "nope"), check=False)
    assert bad.returncode == 2 and "not a dcorr dataset" in bad.stderr


def test_show_colours_truth_and_falls_back_to_canvas(plane_video, tmp_path):
    ds = tmp_path / "ds"
    dcorr("build", "--source", "synthetic:small", "--out", str(ds), "--quiet", "--max-pairs", "2")
    import pyarrow.dataset as pads

    key = next(r["pair_key"] for r in pads.dataset(str(ds / "manifests")).to_table().to_pylist() if r["status"] == "ok")
    out = tmp_path / "gt.png"
    p = dcorr("show", str(ds), key, "--out", str(out))
    img = cv2.imread(str(out))
    assert img.shape == (240, 640, 3) and "true/false" in p.stdout
    green = np.all(img == (0, 200, 0), -1).sum()
    red = np.all(img == (0, 0, 230), -1).sum()
    assert green > 10 * red > 0  # RANSAC-kept SIFT matches are mostly, not all, correct

    vid = tmp_path / "v.mp4"
    shutil.copy(plane_video, vid)
    ds2 = tmp_path / "ds2"
    dcorr("build", "--source", str(vid), "--out", str(ds2), "--quiet", "--max-pairs", "1")
    key2 = pads.dataset(str(ds2 / "manifests")).to_table().to_pylist()[0]["pair_key"]
    vid.unlink()
    p = dcorr("show", str(ds2), key2, "--out", str(tmp_path / "blank.png"))
    img = cv2.imread(str(tmp_path / "blank.png"))
    assert img.shape == (480, 1280, 3) and "blank canvases" in p.stdout
    assert np.all(img == (0, 200, 0), -1).sum() > 0 and np.all(img == (0, 0, 230), -1).sum() > 0
    assert np.all(img == (235, 235, 235), -1).mean() > 0.3
    assert dcorr("show", str(ds2), "nokey", check=False).returncode == 2
