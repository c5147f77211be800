"""The third hostile battery's data-loss and garbage cases: a unit is finished only when its manifest
rows cover its planned pairs and its shards are there; readers never see uncommitted tars; every
input a resume depends on is fingerprinted; broken weights, zero baselines, missing checksums,
FIFOs and absurd sizes are one line or a counted skip."""
from __future__ import annotations

import json
import os
import re

import numpy as np
import pytest

from helpers import copy_dataset, dcorr, manifest, one_line

pytestmark = pytest.mark.faults

BUILD = ["--source", "synthetic:small", "--max-pairs", "11", "--unit-pairs", "4", "--quiet", "--workers", "1"]


def test_an_empty_unit_manifest_is_not_a_finished_unit(tmp_path):
    """Regression: a valid 0-row unit manifest counted as done: the resume reported 7 of 11 pairs."""
    import pyarrow.parquet as pq

    out = tmp_path / "o"
    dcorr("build", "--out", str(out), *BUILD)
    ref = sorted(r["pair_key"] for r in manifest(out))
    victim = sorted((out / "manifests").glob("*.parquet"))[0]
    pq.write_table(pq.read_table(victim).slice(0, 0), victim)  # valid Parquet, no rows
    (out / "dataset.json").unlink()
    dcorr("build", "--out", str(out), *BUILD)
    assert sorted(r["pair_key"] for r in manifest(out)) == ref
    assert json.loads((out / "dataset.json").read_text())["pairs_attempted"] == 11


def test_a_resume_whose_every_manifest_is_broken_starts_again(tmp_path):
    """Regression: with every manifest unreadable the resume was stuck for good ('no manifests yet')."""
    out = tmp_path / "o"
    dcorr("build", "--out", str(out), *BUILD)
    for m in (out / "manifests").glob("*.parquet"):
        m.write_bytes(b"not parquet")
    p = dcorr("build", "--out", str(out), *BUILD)
    assert p.returncode == 0 and "is unreadable" in p.stderr
    assert len(manifest(out)) == 11 and dcorr("verify", str(out)).returncode == 0


def test_shards_given_as_a_dataset_shards_folder_or_glob_skip_uncommitted_tars(small, tmp_path):
    """Regression: `--shards DIR/shards` read an uncommitted tar (`--shards DIR` did not)."""
    ds = copy_dataset(small, tmp_path / "ds")
    (real,) = (ds / "shards").glob("*.tar")
    orphan = ds / "shards" / "s000-synthetic-small-u00009-000.tar"
    orphan.write_bytes(real.read_bytes())
    from dcorr.model.data import expand_shards

    for arg in (str(ds / "shards"), str(ds / "shards" / "*.tar")):
        assert expand_shards([arg]) == [str(real)]


def test_changing_a_posed_sources_image_or_depth_stops_a_resume(tmp_path):
    """Regression: a posed JSON's images and depth maps were not fingerprinted."""
    import cv2

    from dcorr.datagen.sources import synthetic

    sc = synthetic.scene("small@2")
    K = synthetic.intrinsics(sc)
    frames = []
    for i in (0, 6, 12):
        T = synthetic.pose(sc, i, 0)
        img, depth = synthetic.render(sc, T, 0, i)
        cv2.imwrite(str(tmp_path / f"{i}.png"), img[..., ::-1])
        cv2.imwrite(str(tmp_path / f"{i}_d.png"), np.where(np.isfinite(depth), depth * 1000, 0).astype(np.uint16))
        frames.append({"image": f"{i}.png", "K": K.tolist(), "T_cw": T.tolist(), "depth": f"{i}_d.png",
                       "depth_scale": 1000})
    posed = tmp_path / "posed.json"
    posed.write_text(json.dumps({"format": "dcorr-posed/1", "frames": frames, "pairs": [[0, 1], [1, 2]]}))
    out = tmp_path / "o"
    args = ["build", "--source", str(posed), "--out", str(out), "--quiet", "--workers", "1"]
    dcorr(*args)
    for name in ("6.png", "12_d.png"):
        f = tmp_path / name
        os.utime(f, ns=(f.stat().st_atime_ns, f.stat().st_mtime_ns + 10**9))
        one_line(dcorr(*args, check=False), 2, "the sources changed")
        assert name in dcorr(*args, check=False).stderr
        os.utime(f, ns=(f.stat().st_atime_ns, f.stat().st_mtime_ns - 10**9))
    dcorr(*args)


def _torch_ckpt(path, src, edit) -> None:
    import torch

    ck = torch.load(src, weights_only=True)
    edit(ck["model"])
    torch.save(ck, path)


def test_a_pruner_checkpoint_with_nan_weights_is_refused_before_any_unit(finetuned, tmp_path):
    """Regression: NaN weights passed the start-up check and every pair was committed as an `error`
    row with a traceback each."""
    bad = tmp_path / "nan.ckpt"
    _torch_ckpt(bad, finetuned, lambda m: next(v for v in m.values() if v.is_floating_point()).fill_(float("nan")))
    out = tmp_path / "o"
    p = dcorr("build", "--source", "synthetic:small", "--max-pairs", "3", "--out", str(out), "--filter", "pruner",
              "--checkpoint", str(bad), "--quiet", "--workers", "1", check=False)
    one_line(p, 2, "non-finite values")
    assert not (out / "manifests").exists() or not list((out / "manifests").glob("*.parquet"))


def test_finetune_init_with_nan_or_wrong_shape_weights_is_one_line(small, finetuned, tmp_path):
    import torch

    nan = tmp_path / "nan.ckpt"
    _torch_ckpt(nan, finetuned, lambda m: next(v for v in m.values() if v.is_floating_point()).fill_(float("nan")))
    shape = tmp_path / "shape.ckpt"

    def reshape(m):
        k = next(k for k, v in m.items() if v.dim() == 4)
        m[k] = torch.zeros(m[k].shape[0] + 1, *m[k].shape[1:])

    _torch_ckpt(shape, finetuned, reshape)
    for ck, needle in ((nan, "non-finite values"), (shape, "do not fit this pruner")):
        p = dcorr("finetune", "--shards", str(small), "--out", str(tmp_path / ck.stem), "--preset", "tiny", "--steps",
                  "1", "--init", str(ck), "--quiet", check=False)
        one_line(p, 2, needle)


def test_a_zero_baseline_with_epipolar_labels_is_refused_by_verify_and_the_loader(small, tmp_path):
    """Regression: GT t = [0, 0, 0] passed verify; fine-tuning then stopped on a non-finite loss."""
    from helpers import read_samples, write_tar

    from dcorr.manifests.codec import json_bytes, npy_bytes

    ds = copy_dataset(small, tmp_path / "ds")
    (shard,) = (ds / "shards").glob("*.tar")
    samples = read_samples(ds)
    members = {}
    for k, (key, s) in enumerate(sorted(samples.items())):
        meta = s["meta"]
        if k == 0:  # written as a hostile writer would (dcorr's encoder refuses it)
            meta = {**meta, "gt": {**meta["gt"], "t": [0.0, 0.0, 0.0]}}
        members |= {f"{key}.{m}.npy": npy_bytes(s[m]) for m in ("corr", "kept", "score", "gt_err", "gt_reproj",
                                                                "gt_px") if m in s}
        members[f"{key}.meta.json"] = json_bytes(meta)
    write_tar(shard, members)
    _drop_sha(ds)
    v = dcorr("verify", str(ds), check=False)
    assert v.returncode == 1 and "no baseline" in v.stdout
    p = dcorr("finetune", "--shards", str(ds), "--out", str(tmp_path / "ft"), "--preset", "tiny", "--steps", "3",
              "--num-corr", "64", check=False, timeout=300)
    assert p.returncode == 0 and re.search(r"\b1 distinct samples refused", p.stdout), p.stdout[-800:] + p.stderr[-800:]


def _drop_sha(ds) -> None:
    import pyarrow.parquet as pq

    from dcorr.manifests.codec import table

    (mf,) = (ds / "manifests").glob("*.parquet")
    t = pq.read_table(mf).to_pylist()
    for r in t:
        r["shard_sha256"] = None
    pq.write_table(table(t), mf)


def test_a_null_sha256_does_not_turn_the_check_off(small, tmp_path):
    ds = copy_dataset(small, tmp_path / "ds")
    _drop_sha(ds)
    v = dcorr("verify", str(ds), check=False)
    assert v.returncode == 1 and "no sha256 recorded" in v.stdout


def test_importers_never_block_on_a_fifo(tmp_path):
    """Regression: `dcorr import arkit` blocked forever on a FIFO .pincam."""
    import sys

    sys.path.insert(0, os.path.dirname(__file__) + "/..")
    from test_importers import arkit_tree

    root = tmp_path / "capture"
    arkit_tree(root, "small@4", [0, 8, 16])
    pincam = next((root / "lowres_wide_intrinsics").glob("*.pincam"))
    pincam.unlink()
    os.mkfifo(pincam)
    p = dcorr("import", "arkit", str(root), "--out", str(tmp_path / "a.json"), timeout=60)
    assert json.loads(p.stdout.split(": ", 1)[1])["dropped"] == {"no .pincam within 1 ms": 1}
    traj = root / "lowres_wide.traj"
    traj.unlink()
    os.mkfifo(traj)
    one_line(dcorr("import", "arkit", str(root), "--out", str(tmp_path / "b.json"), check=False, timeout=60), 2,
             "lowres_wide.traj")  # a FIFO is not a trajectory file: one line, no hang


def test_a_fifo_dataset_json_is_named_as_such(small, tmp_path):
    ds = copy_dataset(small, tmp_path / "ds")
    (ds / "dataset.json").unlink()
    os.mkfifo(ds / "dataset.json")
    one_line(dcorr("stats", str(ds), check=False, timeout=60), 2, "not a regular file")


def test_numeric_options_take_their_bounds_from_what_the_code_needs(small, finetuned, tmp_path):
    """Regression: --channels 7 and eval --num-corr 1 / 7 were tracebacks; --gaps 1,,2 was accepted;
    eval --num-corr 99999999 on a few pairs padded every pair for minutes."""
    one_line(dcorr("pretrain", "--shards", str(small), "--out", str(tmp_path / "c7"), "--channels", "7", "--quiet",
                   check=False), 2, "not a multiple of 4")
    for n in ("1", "7"):
        one_line(dcorr("eval", "--shards", str(small), "--checkpoint", str(finetuned), "--num-corr", n,
                       "--allow-overlap", check=False), 2, "num_corr")
    one_line(dcorr("build", "--source", "synthetic:small", "--gaps", "1,,2", "--out", str(tmp_path / "g"),
                   check=False), 2, "an empty entry")
    p = dcorr("eval", "--shards", str(small), "--checkpoint", str(finetuned), "--num-corr", "99999999",
              "--allow-overlap", "--json", check=False, timeout=120)
    assert p.returncode == 0 and "using" in p.stderr
    assert json.loads(p.stdout)["num_corr"] == max(r["n_putative"] for r in manifest(small))


def test_shard_names_with_a_trailing_newline_are_refused():
    from dcorr.manifests.errors import DatasetError
    from dcorr.manifests.layout import check_shard_name

    assert check_shard_name("s000-x-u00000-000.tar", "t")
    with pytest.raises(DatasetError):
        check_shard_name("s000-x-u00000-000.tar\n", "t")


def test_pretrain_on_an_object_store_without_its_extra_names_the_extra_first(small, tmp_path, monkeypatch):
    """Regression: without s3fs, `pretrain --shards s3://…` said 'no samples … (1 unreadable)' after
    making the run folder; builds and verify gave the install hint."""
    import builtins

    real = builtins.__import__

    def no_s3fs(name, *a, **kw):
        if name == "s3fs" or name.startswith("s3fs."):
            raise ImportError("No module named 's3fs'")
        return real(name, *a, **kw)

    monkeypatch.setattr(builtins, "__import__", no_s3fs)
    run = tmp_path / "run"
    p = dcorr("pretrain", "--shards", "s3://bkt/ds/shards/s000-x-u00000-000.tar", "--out", str(run), "--preset",
              "tiny", "--quiet", check=False)
    one_line(p, 2, "dcorr[s3]")
    assert not run.exists()
