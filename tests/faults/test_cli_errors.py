"""Every user mistake is one line (`error: …`, exit 2), named; the value checks run in-process
(options.check / spec), with one real process per contract (exit code, one line, nothing written)."""
from __future__ import annotations

import json
import os

import numpy as np
import pytest

from helpers import copy_dataset, dcorr, manifest, one_line, tmpfs

from dcorr.manifests.errors import DcorrError

pytestmark = pytest.mark.faults


def test_bad_out_paths(tmp_path):
    (tmp_path / "afile").write_text("x")
    one_line(dcorr("build", "--out", str(tmp_path / "afile"), check=False), 2, "exists and is not a folder")
    one_line(dcorr("build", "--out", "/dev/null/x", check=False), 2, "cannot write there")
    with tmpfs(tmp_path / "ro", "ro,size=1m") as ro:
        one_line(dcorr("build", "--out", str(ro / "ds"), check=False), 2, "cannot write there")


def test_disk_full_is_one_line_and_nothing_half_written_is_visible(tmp_path):
    with tmpfs(tmp_path / "small", "size=300k") as fs:
        out = fs / "ds"
        p = dcorr("build", "--out", str(out), "--source", "synthetic:small", "--max-pairs", "24", "--unit-pairs", "4",
                  "--workers", "1", "--quiet", check=False)
        one_line(p, 2, "No space left on device")
        assert not list(out.glob("shards/*.tar")) or dcorr("verify", str(out)).returncode == 0


SPEC_CASES = [
    ("build = 5\n[[source]]\npath = \"synthetic:small\"\n", "[build] must be a table"),
    ("[[source]]\npath = \"synthetic:small\"\ndomain = 7\n", "domain: expected a string"),
    ("[[source]]\npath = 5\n", "path must be a string or a non-empty list"),
    ("[[source]]\npath = []\n", "path must be a string or a non-empty list"),
    ("[[source]]\npath = \"synthetic:small\"\nstride = \"ten\"\n", "stride: expected an integer"),
    ("[[source]]\npath = \"synthetic:small\"\nunit_pairs = \"2\"\n", "unit_pairs: expected an integer"),
    ("[[source]]\npath = \"synthetic:small\"\nweight = \"heavy\"\n", "weight: expected a number"),
    ("[[source]]\npath = \"synthetic:small\"\nweight = -3\n", "weight: -3 is out of range"),
    ("[[source]]\npath = \"synthetic:small\"\nsfm = \"yes\"\n", "sfm: expected true or false"),
    ("[[source]]\npath = \"synthetic:small\"\nseed = \"abc\"\n", "seed: expected an integer"),
    ("[[source]]\npath = \"synthetic:small\"\ngaps = [1.5]\n", "gaps: expected an integer"),
    ("[[source]]\npath = \"synthetic:small\"\nworkers = 2\n", "an execution option: give it on the command line"),
    (b"\x00\x01\xff binary", "not a readable TOML file"),
]


@pytest.mark.parametrize("text,needle", SPEC_CASES)
def test_spec_is_validated(tmp_path, text, needle):
    from dcorr.pipelines.spec import load_spec

    spec = tmp_path / "s.toml"
    spec.write_bytes(text if isinstance(text, bytes) else text.encode())
    with pytest.raises(DcorrError, match=needle.replace("[", r"\[").replace("]", r"\]")):
        load_spec(spec)


def test_a_bad_spec_is_one_line_and_writes_nothing(tmp_path):
    spec = tmp_path / "s.toml"
    spec.write_text(SPEC_CASES[7][0])
    one_line(dcorr("build", "--spec", str(spec), "--out", str(tmp_path / "o"), check=False), 2, SPEC_CASES[7][1])
    assert not (tmp_path / "o").exists()  # nothing written before validation


RANGE_CASES = [({"stride": 0}, "stride: 0 is out of range"), ({"gaps": "0"}, "gaps: 0 is out of range"),
               ({"gaps": "-10"}, "gaps: -10 is out of range"), ({"max_pairs": 0}, "max_pairs: 0 is out of range"),
               ({"resize": -100}, "resize: -100 is out of range"), ({"resize": 1}, "resize: 1 is out of range (0 for"),
               ({"num_corr": -5}, "num_corr: -5 is out of range"), ({"shard_maxcount": 0}, "shard_maxcount: 0"),
               ({"min_motion": float("nan")}, "min_motion: expected a finite number"),
               ({"ransac_px": -1.0}, "ransac_px: -1.0 is out of range"), ({"overlap": "0.7:0.1"}, "LO 0.7 is above")]


@pytest.mark.parametrize("values,needle", RANGE_CASES)
def test_build_options_are_range_checked(values, needle):
    from dcorr.pipelines.spec import make_conf

    with pytest.raises(DcorrError, match=needle.replace("(", r"\(")):
        make_conf(["synthetic:small"], **values)


@pytest.mark.parametrize("values,needle", [({"lr": float("inf")}, "lr: expected a finite number"),
                                           ({"lr": 0.0}, "lr: 0.0 is out of range"), ({"steps": 0}, "steps: 0"),
                                           ({"pretrain_on": "gt@2"}, "pretrain_on: 'gt@2' is not one of"),
                                           ({"mask_ratio": 0.99}, "mask_ratio: 0.99 is out of range")])
def test_training_options_are_range_checked(values, needle):
    from dcorr.pipelines.presets import values as preset_values

    with pytest.raises(DcorrError, match=needle):
        preset_values("pretrain", "tiny", values)


def test_an_out_of_range_flag_is_one_line_exit_2_and_writes_nothing(tmp_path):
    for args, needle in ((["--stride", "0"], "'--stride'"), (["--gaps", "-10"], "gaps: -10 is out of range"),
                         (["--workers", "0"], "'--workers'")):
        one_line(dcorr("build", "--out", str(tmp_path / "o"), *args, check=False), 2, needle)
    assert not (tmp_path / "o").exists()


def test_select_counts_and_nonexistent_sources(small, tmp_path):
    one_line(dcorr("select", str(small), "--select", "count=-5", check=False), 2, "count must be ≥ 1")
    one_line(dcorr("select", str(small), "--select", "count=abc", check=False), 2, "count takes an integer")
    one_line(dcorr("build", "--source", str(tmp_path / "nope.mp4"), "--out", str(tmp_path / "o"), check=False), 2,
             "no such file or folder")
    assert not (tmp_path / "o").exists()  # a failed start leaves nothing behind


def test_failed_device_start_leaves_nothing_and_cpu_retry_builds(tmp_path):
    import torch

    if torch.cuda.is_available():
        pytest.skip("CUDA present: the failing start cannot be provoked")
    out = tmp_path / "o"
    one_line(dcorr("build", "--out", str(out), "--max-pairs", "2", "--device", "cuda", check=False), 2,
             "no CUDA device")
    assert not out.exists()
    dcorr("build", "--out", str(out), "--max-pairs", "2", "--device", "cpu", "--quiet")
    dcorr("build", "--out", str(out), "--max-pairs", "2", "--device", "auto", "--batch", "3", "--quiet")  # same build
    assert len(manifest(out)) == 2


def test_importer_mistakes(tmp_path):
    import h5py

    (tmp_path / "rig.json").write_text(json.dumps({"K1": np.eye(3).tolist(), "K2": np.eye(3).tolist(), "pairs": []}))
    one_line(dcorr("import", "stereo", str(tmp_path / "rig.json"), "--out", str(tmp_path / "r.json"), check=False), 2,
             "missing R_1to2, t_1to2")
    tum = tmp_path / "tum"
    tum.mkdir()
    (tum / "rgb.txt").write_text("1.0 rgb/1.png\n")
    (tum / "groundtruth.txt").write_text("1.0 0 0 zero 0 0 0 1\n")
    one_line(dcorr("import", "tum", str(tum), "--out", str(tmp_path / "t.json"), check=False), 2,
             "groundtruth.txt line 1: expected 8 number(s)")
    h5 = tmp_path / "d.hdf5"
    with h5py.File(h5, "w") as f:
        for g in ("xs", "ys", "Rs", "ts"):
            f.create_group(g)
    one_line(dcorr("import", "hdf5", str(h5), "--out", str(tmp_path / "h"), check=False), 2, "missing groups")


def test_hdf5_pairs_without_epipolar_geometry_are_skips(tmp_path):
    import h5py

    h5 = tmp_path / "d.hdf5"
    rng = np.random.default_rng(0)
    with h5py.File(h5, "w") as f:
        g = {n: f.create_group(n) for n in ("xs", "ys", "Rs", "ts", "cx1s", "cy1s", "cx2s", "cy2s", "f1s", "f2s")}
        for k, t in enumerate(([1.0, 0, 0], [0.0, 0, 0], [np.nan, 0, 0])):
            vals = {"xs": rng.normal(0, 0.3, (1, 50, 4)), "ys": rng.uniform(0, 1e-3, (50, 1)), "Rs": np.eye(3),
                    "ts": np.array(t)[:, None], "cx1s": [320.0], "cy1s": [240.0], "cx2s": [320.0], "cy2s": [240.0],
                    "f1s": [[500.0, 500.0]], "f2s": [[500.0, 500.0]]}
            for n, v in vals.items():
                g[n].create_dataset(str(k), data=np.asarray(v, np.float32))
    dcorr("import", "hdf5", str(h5), "--out", str(tmp_path / "h"))
    st = {r["frame0"]: (r["status"], r["error"]) for r in manifest(tmp_path / "h")}
    assert st[0] == ("ok", None) and st[1][0] == st[2][0] == "error" and "no epipolar geometry" in st[1][1]


def test_compact_mistakes_are_one_line(small, tmp_path):
    """Regression: compact on a missing path, a file, a corrupt manifest or beside a stray
    compact-abc.parquet (which also made stats count 154 rows of 150) was a traceback."""
    one_line(dcorr("compact", str(tmp_path / "missing"), check=False), 2, "not a dcorr dataset")
    (tmp_path / "afile").write_text("x")
    one_line(dcorr("compact", str(tmp_path / "afile"), check=False), 2, "not a dcorr dataset")
    bad = copy_dataset(small, tmp_path / "bad")
    (mf,) = (bad / "manifests").glob("*.parquet")
    mf.write_bytes(b"PAR1 garbage")
    one_line(dcorr("compact", str(bad), check=False), 2, "unreadable")
    stray = copy_dataset(small, tmp_path / "stray")
    (mf,) = (stray / "manifests").glob("*.parquet")
    (stray / "manifests" / "compact-abc.parquet").write_bytes(mf.read_bytes())
    assert json.loads(dcorr("stats", str(stray), "--json").stdout)["overall"]["pairs_attempted"] == 4
    assert "1 unit manifests → 1 compacted file(s)" in dcorr("compact", str(stray)).stdout
    assert len(manifest(stray)) == 4
    with tmpfs(tmp_path / "ro", "size=2m") as fs:
        ds = copy_dataset(small, fs / "ds")
        os.system(f"mount -o remount,ro {fs}")
        one_line(dcorr("compact", str(ds), check=False), 2, "")


def test_readers_say_one_line_on_broken_things(small, tmp_path, finetuned):
    """show beyond a truncated shard's end, stats --plot into /dev/full, eval / --init given a folder,
    a deeply nested dataset.json, non-finite mixture weights (the message named no file)."""
    ds = copy_dataset(small, tmp_path / "ds")
    (tar,) = (ds / "shards").glob("*.tar")
    os.truncate(tar, tar.stat().st_size // 3)
    last = sorted(r["pair_key"] for r in manifest(ds))[-1]
    one_line(dcorr("show", str(ds), last, "--out", str(tmp_path / "x.png"), check=False), 2, last)
    one_line(dcorr("stats", str(small), "--plot", "/dev/full/x.png", check=False), 2, "--plot /dev/full/x.png: cannot")
    one_line(dcorr("eval", "--shards", str(small), "--checkpoint", str(tmp_path), check=False), 2, "is a folder")
    one_line(dcorr("finetune", "--shards", str(small), "--init", str(tmp_path), "--out", str(tmp_path / "f"),
                   check=False), 2, "is a folder")
    deep = copy_dataset(small, tmp_path / "deep")
    (deep / "dataset.json").write_text("[" * 100_000 + "]" * 100_000)
    one_line(dcorr("build", "--source", "synthetic:small", "--max-pairs", "4", "--out", str(deep), check=False), 2,
             "dataset.json: JSON nested too deeply")
    inf = copy_dataset(small, tmp_path / "inf")
    doc = json.loads((inf / "dataset.json").read_text())
    doc["source_weights"] = {"s000-synthetic-small": float("inf")}
    (inf / "dataset.json").write_text(json.dumps(doc))
    one_line(dcorr("pretrain", "--shards", str(inf), "--out", str(tmp_path / "r"), "--preset", "tiny", "--quiet",
                   check=False), 2, f"{inf / 'dataset.json'}: source_weights must map source ids to finite numbers")


def test_stats_and_verify_say_when_a_build_is_unfinished(small, tmp_path):
    ds = copy_dataset(small, tmp_path / "ds")
    doc = json.loads((ds / "dataset.json").read_text())
    (ds / "dataset.json").write_text(json.dumps({**doc, "complete": False}))
    for cmd in (["stats", str(ds)], ["stats", str(ds), "--json"], ["verify", str(ds)]):
        assert "not finished (dataset.json complete: false)" in dcorr(*cmd).stderr
