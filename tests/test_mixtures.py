"""Mixtures (--spec), subsets (--select / subset files) and `dcorr ablate` at a tiny scale."""
from __future__ import annotations

import json
from collections import Counter
from pathlib import Path

import numpy as np
import pyarrow.dataset as ds
import pytest

from dcorr.manifests.select import parse, read_subset, select, write_subset
from helpers import dcorr

SPEC = """
[build]
matcher = "sift-ratio"
max_pairs = 6

[[source]]
path = "synthetic:small"
domain = "indoor"

[[source]]
path = ["synthetic:plane"]
domain = "planar"
matcher = "sift-nn"
gaps = [5, 10]
weight = 3.0
"""


def rows(root: Path) -> list[dict]:
    return ds.dataset(str(root / "manifests")).to_table().to_pylist()


@pytest.fixture(scope="module")
def mixture(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("mix")
    (root / "mix.toml").write_text(SPEC)
    dcorr("build", "--spec", str(root / "mix.toml"), "--out", str(root / "ds"), "--quiet", "--workers", "2")
    return root / "ds"


def test_spec_parts_keep_their_own_options_and_domain(mixture):
    r = rows(mixture)
    by = Counter((x["domain"], x["matcher"]) for x in r)
    assert by == {("indoor", "sift-ratio"): 6, ("planar", "sift-nn"): 6}
    planar = [x for x in r if x["domain"] == "planar"]
    assert {x["frame1"] - x["frame0"] for x in planar} <= {5, 10}
    st = json.loads(dcorr("stats", str(mixture), "--by", "domain", "--json").stdout)
    assert {g["key"]["domain"]: g["pairs_ok"] for g in st["groups"]} == {"indoor": 6, "planar": 6}
    meta = json.loads((mixture / "dataset.json").read_text())
    assert meta["source_weights"] == {"s000-synthetic-small": 1.0, "s001-synthetic-plane": 3.0}


def test_spec_equals_the_cli_flags(mixture, tmp_path):
    """The planar part of the spec, built with flags alone, gives byte-identical shard content."""
    out = tmp_path / "cli"
    dcorr("build", "--source", "synthetic:plane", "--out", str(out), "--matcher", "sift-nn", "--max-pairs", "6",
          "--gaps", "5,10", "--domain", "planar", "--quiet")
    # source ids differ (s001 in the mixture, s000 alone): compare the pairs' arrays by frame indices
    import io
    import tarfile

    def arrays(root, prefix):
        out = {}
        for tar in sorted((root / "shards").glob(prefix + "*.tar")):
            with tarfile.open(tar) as tf:
                for m in tf:
                    if m.name.endswith("corr.npy"):
                        out[m.name.split("-", 3)[-1]] = np.load(io.BytesIO(tf.extractfile(m).read()))
        return out

    a, b = arrays(mixture, "s001"), arrays(out, "s000")
    assert a.keys() == b.keys() and len(a) == 6
    assert all(np.array_equal(a[k], b[k]) for k in a)


def test_bad_spec_is_a_clear_error(tmp_path):
    (tmp_path / "bad.toml").write_text('[[source]]\npath = "synthetic:small"\nmatchr = "sift-nn"\n')
    p = dcorr("build", "--spec", str(tmp_path / "bad.toml"), "--out", str(tmp_path / "o"), check=False)
    assert p.returncode != 0 and "matchr" in p.stderr and "Traceback" not in p.stderr


def test_select_matches_a_direct_computation_and_nests(mixture):
    t = ds.dataset(str(mixture / "manifests")).to_table().to_pylist()
    want = {r["pair_key"] for r in t
            if r["status"] == "ok" and r["domain"] == "planar" and r["outlier_ratio_gt"] <= 0.6}
    got = select([mixture], parse("domain=planar; outlier_gt=:0.6"))
    assert set(got["pair_key"].to_pylist()) == want and want
    small = set(select([mixture], parse("count=4;seed=7"))["pair_key"].to_pylist())
    big = set(select([mixture], parse("count=8;seed=7"))["pair_key"].to_pylist())
    other = set(select([mixture], parse("count=4;seed=8"))["pair_key"].to_pylist())
    assert len(small) == 4 and len(big) == 8 and small < big and other != small
    with pytest.raises(ValueError, match="unknown key"):
        parse("domian=indoor")


def test_loader_reads_exactly_the_subset(mixture, tmp_path):
    from dcorr.model.data import LoaderConf, make_pipeline

    doc = write_subset([mixture], parse("domain=indoor;count=4;seed=0"), tmp_path / "sub.json")
    assert doc["pairs"] == 4
    want = set().union(*read_subset(tmp_path / "sub.json").values())
    conf = LoaderConf(shards=(), subset=str(tmp_path / "sub.json"), mode="pretrain", num_kept=64, min_kept=8, batch=1,
                      resampled=False, shuffle=0)
    seen = [k for b in make_pipeline(conf) for k in b["key"]]
    assert sorted(seen) == sorted(want)


def test_mixture_weights_set_the_resampled_draw(mixture):
    from dcorr.model.data import expand_shards, shard_weights

    urls = expand_shards([str(mixture)])
    w = shard_weights(urls)
    ok = Counter(r["shard"] for r in rows(mixture) if r["status"] == "ok")
    for u, wi in zip(urls, w, strict=False):
        name = Path(u).name
        assert wi == ok[name] * (3.0 if name.startswith("s001") else 1.0)


ABLATE = ["ablate", "--source", "synthetic:small@1", "--finetune-source", "synthetic:small@2",
          "--eval-source", "synthetic:small@3", "--preset", "tiny", "--quiet", "--workers", "2"]


@pytest.mark.slow
def test_ablate_tiny_rows_gt_reference_intervals_and_resume(tmp_path):
    out = tmp_path / "abl"
    args = [*ABLATE, "--matchers", "sift-nn,sift-ratio,sift-nn+ransac", "--seeds", "2", "--out", str(out)]
    dcorr(*args)
    res = {r["setting"]: r for r in json.loads((out / "ablation.json").read_text())}
    assert list(res) == ["none", "sift-nn", "sift-ratio", "sift-nn+ransac", "sift-nn+gt"]  # the GT row comes by default
    # the pre-training inputs' true outlier levels are ordered as the matchers are; GT inliers have none
    assert res["sift-nn"]["input_outlier_gt"] > res["sift-ratio"]["input_outlier_gt"] > 0
    assert res["sift-nn+ransac"]["input_outlier_gt"] < 0.5 * res["sift-nn"]["input_outlier_gt"]
    assert res["sift-nn+gt"]["input_outlier_gt"] == 0.0 and res["sift-nn+gt"]["input_outlier_epi"] < 0.05
    assert res["sift-nn"]["input_outlier_epi"] is not None  # the paper's label, next to the primary one
    for name, r in res.items():
        assert r["seeds"] == 2 and r["n_pairs"] > 0 and all(np.isfinite(r[k]) for k in ("auc5", "auc20", "f1"))
        if name != "none":
            assert r["vs_none_lo"] <= r["vs_none_auc5"] <= r["vs_none_hi"]
    cells = sorted(p.name for p in (out / "cells").glob("*.json"))
    assert len(cells) == 10 and "sift-ratio-s1.json" in cells
    md = (out / "ablation.md").read_text()
    assert "no pre-training" in md and "GT inliers" in md and "[" in md
    assert (out / "ablation_auc5.png").stat().st_size > 1000
    mtimes = {p.name: p.stat().st_mtime_ns for p in (out / "cells").glob("*.json")}
    dcorr(*args)  # re-run: finished cells are reused, not recomputed
    assert {p.name: p.stat().st_mtime_ns for p in (out / "cells").glob("*.json")} == mtimes


@pytest.mark.slow
def test_ablate_refuses_evaluation_on_training_scenes(tmp_path):
    p = dcorr("ablate", "--source", "synthetic:small@1", "--finetune-source", "synthetic:small@2", "--eval-source",
              "synthetic:small@2", "--preset", "tiny", "--quiet", "--matchers", "sift-nn", "--out", str(tmp_path / "a"),
              check=False)
    assert p.returncode == 2 and "not held out" in p.stderr and "synthetic:small@2" in p.stderr


def test_paired_bootstrap_interval():
    from dcorr.pipelines.ablate_report import paired_interval

    rng = np.random.default_rng(0)
    b = rng.uniform(0, 12, (3, 200))
    same = paired_interval(b, b)
    assert same == (0.0, 0.0, 0.0)
    better = paired_interval(np.maximum(b - 2.0, 0), b)  # every error 2° smaller: a real, resolvable gain
    from dcorr.model.metrics import pose_auc

    assert better[0] == pytest.approx(pose_auc(np.maximum(b - 2, 0).ravel(), (5.0,))[0] - pose_auc(b.ravel(), (5.0,
                                                                                                               ))[0])
    assert 0 < better[1] <= better[0] <= better[2]
    noise = paired_interval(rng.permutation(b.ravel()).reshape(b.shape), b)  # same distribution, shuffled
    assert noise[1] < 0 < noise[2]
