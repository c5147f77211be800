"""Mixtures (--spec), subsets (--select / subset files) and `dcorr ablate` at a tiny scale."""
from __future__ import annotations

import json
from collections import Counter
from pathlib import Path

import numpy as np
import pyarrow.dataset as ds
import pytest

from dcorr.manifests.errors import DcorrError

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
    with pytest.raises(DcorrError, match="unknown key"):
        parse("domian=indoor")


def test_loader_reads_exactly_the_subset(mixture, tmp_path):
    from dcorr.model.conf import LoaderConf
    from dcorr.model.data import make_pipeline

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


def test_a_seeded_draw_does_not_depend_on_where_the_dataset_lies(mixture, tmp_path):
    """Regression: the draw hashed the dataset's absolute path with each key, so the README's
    `select … count=10;seed=0` printed other pairs in another folder (the tour's test folder)."""
    import shutil

    copy = tmp_path / "elsewhere" / "ds"
    shutil.copytree(mixture, copy)
    sel = parse("count=5;seed=3")
    here, there = (select([d], sel)["pair_key"].to_pylist() for d in (mixture, copy))
    assert len(here) == 5 and here == there
    both = select([mixture, copy], parse("count=6;seed=3"))  # two datasets: still told apart by position
    assert len(set(zip(both["root"].to_pylist(), both["pair_key"].to_pylist(), strict=True))) == 6
