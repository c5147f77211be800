"""dcorr stats / show on data made in the test: every number equals a direct computation."""
from __future__ import annotations

import json
import shutil
from pathlib import Path

import cv2
import numpy as np
import pyarrow.parquet as pq
import pytest

from dcorr.manifests.codec import table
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
        assert g["outlier_ratio_gt"]["hist"] == np.histogram(np.minimum(gt, 0.999999), bins=10, range=(0,
                                                                                                       1))[0].tolist()
        assert g["n_putative"]["mean"] == pytest.approx(np.mean([r["n_putative"] for r in ok]))
        prec = [r["kept_precision_gt"] for r in ok if r["kept_precision_gt"] is not None]
        assert g["kept_precision_gt"] == pytest.approx(np.mean(prec), rel=1e-6)
        ratio = [r["outlier_ratio_gt"] if r["outlier_ratio_gt"] is not None else r["outlier_ratio_est"] for r in ok]
        assert g["share_over_90"] == pytest.approx(np.mean(np.array(ratio) > 0.9))


def test_stats_cli_json_and_plot(manifest_dir, tmp_path):
    root, _ = manifest_dir
    png = tmp_path.parent / f"{tmp_path.name}-p.png"  # beside the dataset: never into what stats reads
    p = dcorr("stats", str(root), str(root), "--by", "matcher,source", "--json", "--plot", str(png))
    rep = json.loads(p.stdout)
    assert rep["by"] == ["matcher", "source"] and len(rep["groups"]) == 6
    assert rep["overall"]["pairs_attempted"] == 120  # the same dataset twice: compared side by side

    def floats(x):
        if isinstance(x, float):
            yield x
        elif isinstance(x, dict):
            for v in x.values():
                yield from floats(v)
        elif isinstance(x, list):
            for v in x:
                yield from floats(v)

    assert all(round(v, 4) == v for v in floats(rep))  # no float32 noise (0.6815000176429749) in JSON
    img = cv2.imread(str(png))
    assert img is not None and img.shape[0] > 200 and img.std() > 5
    assert "overall" in dcorr("stats", str(root)).stdout
    bad = dcorr("stats", str(tmp_path / "nope"), check=False)
    assert bad.returncode == 2 and "no such folder" in bad.stderr


def _dominant(img: np.ndarray) -> tuple[int, int]:
    """(red-dominant, green-dominant) pixel counts below the title strip (BGR)."""
    b, g, r = (img[44:, :, k].astype(int) for k in range(3))
    return int(((r > g + 60) & (r > b + 60)).sum()), int(((g > r + 60) & (g > b + 60)).sum())


@pytest.fixture(scope="module")
def small_ds(tmp_path_factory) -> Path:
    ds = tmp_path_factory.mktemp("show") / "ds"
    dcorr("build", "--source", "synthetic:small", "--out", str(ds), "--quiet", "--max-pairs", "3", "--workers", "1")
    return ds


def test_show_draws_every_putative_by_truth(small_ds, tmp_path):
    """Regression: only the kept set was drawn, so a 70 %-outlier pair looked almost all green."""
    from helpers import manifest, read_samples

    row = max((r for r in manifest(small_ds) if r["status"] == "ok"), key=lambda r: r["outlier_ratio_gt"])
    s = read_samples(small_ds)[row["pair_key"]]
    e = s["gt_reproj"]
    true, false, unl = int(np.sum(e < 3)), int(np.sum(e >= 3)), int(np.isnan(e).sum())  # NaN compares False
    p = dcorr("show", str(small_ds), row["pair_key"], "--out", str(tmp_path / "all.png"), "--max-lines", "100000")
    assert f"{len(e)} putative, {int(s['kept'].sum())} kept" in p.stdout and f"drawn {true + false + unl}" in p.stdout
    assert row["outlier_ratio_gt"] > 0.5 and false > true
    img = cv2.imread(str(tmp_path / "all.png"))
    assert img.shape == (240 + 44, 640, 3)
    red, green = _dominant(img)
    assert red > green  # most putatives are false, and the picture says so
    p = dcorr("show", str(small_ds), row["pair_key"], "--out", str(tmp_path / "kept.png"), "--lines", "kept",
              "--max-lines", "100000")
    red_k, green_k = _dominant(cv2.imread(str(tmp_path / "kept.png")))
    assert green_k > red_k and f"drawn {int(s['kept'].sum())}" in p.stdout  # the kept set only, mostly true
    p = dcorr("show", str(small_ds), row["pair_key"], "--out", str(tmp_path / "gt.png"), "--lines", "gt",
              "--max-lines", "100000")
    assert f"drawn {true}" in p.stdout  # the GT-true set only
    red_g, green_g = _dominant(cv2.imread(str(tmp_path / "gt.png")))
    assert red_g < 0.7 * red and green_g > 0  # no red lines: what red is left is the images themselves
    p = dcorr("show", str(small_ds), row["pair_key"], "--out", str(tmp_path / "few.png"), "--max-lines", "50")
    assert "drawn 50" in p.stdout  # subsampled, each colour in proportion


def test_show_lists_sorts_and_draws_extremes(small_ds, tmp_path):
    from helpers import manifest

    rows = sorted((r for r in manifest(small_ds) if r["status"] == "ok"), key=lambda r: -r["outlier_ratio_gt"])
    listed = dcorr("show", str(small_ds), "--sort", "outlier_gt").stdout.splitlines()[1:-1]
    assert [ln.split()[0] for ln in listed] == [r["pair_key"] for r in rows]
    dcorr("show", str(small_ds), "--worst", "2", "--out", str(tmp_path / "worst"))
    want = [f"0{k + 1}-{rows[k]['pair_key']}.png" for k in (0, 1)]
    assert sorted(p.name for p in (tmp_path / "worst").iterdir()) == want
    bad = dcorr("show", str(small_ds), rows[0]["pair_key"], "--out", str(tmp_path / "x.notanimage"), check=False)
    assert bad.returncode == 2 and bad.stderr.count("\n") == 1 and "give a .png or .jpg" in bad.stderr


def test_show_falls_back_to_blank_canvases(plane_video, tmp_path):
    from helpers import manifest

    vid = tmp_path / "v.mp4"
    shutil.copy(plane_video, vid)
    ds2 = tmp_path / "ds2"
    dcorr("build", "--source", str(vid), "--out", str(ds2), "--quiet", "--max-pairs", "1")
    key2 = manifest(ds2)[0]["pair_key"]
    vid.unlink()
    p = dcorr("show", str(ds2), key2, "--out", str(tmp_path / "blank.png"))
    img = cv2.imread(str(tmp_path / "blank.png"))
    assert img.shape == (480 + 44, 1280, 3) and "blank canvases" in p.stdout
    red, green = _dominant(img)
    assert red > 0 and green > 0  # no GT: kept green, rejected red
    assert np.all(img[44:] == (235, 235, 235), -1).mean() > 0.3
    assert dcorr("show", str(ds2), "nokey", check=False).returncode == 2


def test_stats_names_sources_relative_and_empty_domains(tmp_path):
    from dcorr.manifests.codec import table

    (tmp_path / "manifests").mkdir()
    rows = [{"pair_key": f"k{i}", "source": f"/data/videos/{'in' if i % 2 else 'out'}door/clip{i % 3}.mp4",
             "domain": "", "matcher": "sift-nn", "status": "ok", "n_putative": 100, "n_kept": 50} for i in range(6)]
    pq.write_table(table(rows), tmp_path / "manifests" / "a.parquet")
    rep = json.loads(dcorr("stats", str(tmp_path), "--by", "source,domain", "--json").stdout)
    assert rep["source_prefix"] == "/data/videos"
    assert {g["key"]["source"] for g in rep["groups"]} == {f"{d}door/clip{k}.mp4" for d, k in
                                                          (("out", 0), ("in", 1), ("out", 2), ("in", 0), ("out", 1),
                                                           ("in", 2))}
    assert {g["key"]["domain"] for g in rep["groups"]} == {"-"}
