"""Nothing read from a data file executes, unpickles, leaves the dataset, or is written through a
link; nothing hangs on a FIFO."""
from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
import pytest

from helpers import copy_dataset, dcorr, hostile_dataset, manifest, npy_bytes, one_line

pytestmark = pytest.mark.faults


def test_subset_file_cannot_run_shell_commands(small, tmp_path):
    real = next((small / "shards").glob("*.tar"))
    marker = tmp_path / "PWNED"
    sub = tmp_path / "subset.json"
    sub.write_text(json.dumps({"format": "dcorr-subset/1", "datasets": [str(small)],
                               "shards": {f"pipe:touch {marker}; cat {real}": ["k"]}}))
    p = dcorr("pretrain", "--shards", str(small), "--subset", str(sub), "--out", str(tmp_path / "run"), "--preset",
              "tiny", "--quiet", check=False)
    one_line(p, 2, f"{sub}: shard 'pipe:touch")
    assert not marker.exists()


def test_a_typed_pipe_url_is_the_users_choice(small, tmp_path):
    real = next((small / "shards").glob("*.tar"))
    dcorr("pretrain", "--shards", f"pipe:cat {real}", "--out", str(tmp_path / "run"), "--preset", "tiny", "--steps",
          "2", "--resample", "--quiet", "--min-kept", "16")
    assert (tmp_path / "run" / "last.ckpt").exists()


def test_spec_and_posed_paths_cannot_be_pipes(tmp_path):
    marker = tmp_path / "PWNED"
    spec = tmp_path / "s.toml"
    spec.write_text(f'[[source]]\npath = "pipe:touch {marker}"\n')
    one_line(dcorr("build", "--spec", str(spec), "--out", str(tmp_path / "o"), check=False), 2, "not a local path")
    posed = tmp_path / "p.json"
    posed.write_text(json.dumps({"format": "dcorr-posed/1", "frames": [{"image": "a.png",
                                                                        "depth": f"pipe:touch {marker}"},
                                                                       {"image": "b.png"}]}))
    p = dcorr("build", "--source", str(posed), "--out", str(tmp_path / "o2"), "--quiet", check=False)
    assert p.returncode == 1 and "no pair was built" in p.stderr  # every pair refused for one input error
    (row,) = manifest(tmp_path / "o2")
    assert row["status"] == "error" and "not a local path" in row["error"] and not marker.exists()


@pytest.mark.parametrize("name", ["../../escaped.corr.npy", "/tmp/dcorr-abs-escape.corr.npy"])
def test_hostile_member_names_on_every_reader(small, tmp_path, name):
    members = {name: npy_bytes(np.zeros((4, 4), np.float32)), "ok-key.meta.json": b"{}"}
    ds = hostile_dataset(small, tmp_path, members)
    key = manifest(ds)[0]["pair_key"]
    v = dcorr("verify", str(ds), check=False)
    assert v.returncode == 1 and f"<member {name!r}> refused" in v.stdout
    assert dcorr("stats", str(ds), "--json").returncode == 0  # manifests only: never opens the tar
    one_line(dcorr("show", str(ds), key, "--out", str(tmp_path / "s.png"), check=False), 2, "not found")
    p = dcorr("pretrain", "--shards", str(ds), "--out", str(tmp_path / "run"), "--preset", "tiny", "--quiet",
              check=False)
    one_line(p, 2, "samples refused")
    assert not (tmp_path.parent / "escaped.corr.npy").exists() and not Path("/tmp/dcorr-abs-escape.corr.npy").exists()


def test_a_lock_symlink_is_never_written_through(small, tmp_path):
    """Regression: build and compact opened DIR/.lock following symlinks and wrote "pid … on …" into
    the link's target."""
    victim = tmp_path / "victim.txt"
    victim.write_text("precious")
    ds = copy_dataset(small, tmp_path / "ds")
    (ds / ".lock").unlink(missing_ok=True)
    os.symlink(victim, ds / ".lock")
    one_line(dcorr("build", "--source", "synthetic:small", "--max-pairs", "4", "--out", str(ds), "--quiet",
                   check=False), 2, ".lock is a symlink")
    one_line(dcorr("compact", str(ds), check=False), 2, ".lock is a symlink")
    new = tmp_path / "new"
    new.mkdir()
    os.symlink(victim, new / ".lock")
    one_line(dcorr("build", "--max-pairs", "2", "--out", str(new), "--quiet", check=False), 2, "symlink")
    tmp = copy_dataset(small, tmp_path / "ds2")  # a planted .tmp link would receive the units being written
    (tmp_path / "elsewhere").mkdir()
    os.symlink(tmp_path / "elsewhere", tmp / ".tmp")
    one_line(dcorr("build", "--source", "synthetic:small", "--max-pairs", "4", "--out", str(tmp), "--quiet",
                   check=False), 2, ".tmp is a symlink")
    assert victim.read_text() == "precious" and not list((tmp_path / "elsewhere").iterdir())


def test_compact_never_writes_into_a_foreign_folder(tmp_path):
    """Regression: `dcorr compact` on a folder that is not a dataset overwrote its own .lock first."""
    foreign = tmp_path / "project"
    foreign.mkdir()
    (foreign / ".lock").write_text("someone else's lock")
    one_line(dcorr("compact", str(foreign), check=False), 2, "not a dcorr dataset")
    assert (foreign / ".lock").read_text() == "someone else's lock" and sorted(os.listdir(foreign)) == [".lock"]


def _poison_shard_column(ds: Path, shard: str) -> None:
    import pyarrow as pa
    import pyarrow.parquet as pq

    (mf,) = (ds / "manifests").glob("*.parquet")
    t = pq.read_table(mf)
    t = t.set_column(t.schema.get_field_index("shard"), "shard", pa.array([shard] * len(t), pa.string()))
    pq.write_table(t, mf)


def test_a_manifest_shard_path_outside_the_dataset_is_refused(small, tmp_path):
    """Regression: a row pointing to ../../other/shards/x.tar was followed by show, copied into subset
    files by select and read by pretrain --subset."""
    other = copy_dataset(small, tmp_path / "other")
    ds = copy_dataset(small, tmp_path / "ds")
    (real,) = (other / "shards").glob("*.tar")
    _poison_shard_column(ds, f"../../other/shards/{real.name}")
    key = manifest(ds)[0]["pair_key"]
    one_line(dcorr("show", str(ds), key, "--out", str(tmp_path / "x.png"), check=False), 2, "paths are refused")
    one_line(dcorr("select", str(ds), "--select", "count=2", "--out", str(tmp_path / "sub.json"), check=False), 2,
             "paths are refused")
    one_line(dcorr("pretrain", "--shards", str(ds), "--out", str(tmp_path / "r"), "--preset", "tiny", "--quiet",
                   check=False), 2, "paths are refused")
    v = dcorr("verify", str(ds), check=False)
    assert v.returncode == 1 and "paths are refused" in v.stdout
    # a hand-made subset file naming a shard of another folder
    sub = tmp_path / "sub2.json"
    sub.write_text(json.dumps({"format": "dcorr-subset/1", "datasets": [str(ds)],
                               "shards": {str(real): [key]}}))
    one_line(dcorr("pretrain", "--shards", str(ds), "--subset", str(sub), "--out", str(tmp_path / "r2"), "--preset",
                   "tiny", "--quiet", check=False), 2, "outside the file's datasets")


def test_fifos_never_hang_a_reader(small, tmp_path):
    """Regression: a FIFO named x.tar in shards/, a FIFO as the subset file, or a FIFO as a posed
    JSON's image or depth map hung verify, pretrain and the build."""
    ds = copy_dataset(small, tmp_path / "ds")
    fifo_tar = ds / "shards" / "zz-extra-u00000-000.tar"
    os.mkfifo(fifo_tar)
    v = dcorr("verify", str(ds), timeout=120)
    assert "uncommitted shard" in v.stderr  # listed, never opened
    dcorr("pretrain", "--shards", str(ds), "--out", str(tmp_path / "r"), "--preset", "tiny", "--steps", "2",
          "--quiet", timeout=120)  # reads committed shards only
    sub = tmp_path / "sub.json"
    os.mkfifo(sub)
    one_line(dcorr("pretrain", "--shards", str(ds), "--subset", str(sub), "--out", str(tmp_path / "r2"), "--preset",
                   "tiny", "--quiet", check=False, timeout=120), 2, "not a regular file")
    import cv2

    from dcorr.datagen.sources import synthetic

    sc = synthetic.SCENES["small"]
    frames = []
    for k in (0, 10):
        img, _ = synthetic.render(sc, synthetic.pose(sc, k, 0), 0, k)
        cv2.imwrite(str(tmp_path / f"{k}.png"), img[..., ::-1])
        frames.append({"image": f"{k}.png", "K": synthetic.intrinsics(sc).tolist(),
                       "T_cw": synthetic.pose(sc, k, 0).tolist(), "depth": "d.png", "depth_scale": 1000.0})
    os.mkfifo(tmp_path / "d.png")
    frames[1]["image"] = "img_fifo.png"
    os.mkfifo(tmp_path / "img_fifo.png")
    (tmp_path / "p.json").write_text(json.dumps({"format": "dcorr-posed/1", "frames": frames, "pairs": [[0, 1]]}))
    p = dcorr("build", "--source", str(tmp_path / "p.json"), "--out", str(tmp_path / "o"), "--quiet", timeout=120,
              check=False)
    assert p.returncode == 1 and "not a regular file" in p.stderr  # the one pair's input error, and no hang
    (row,) = manifest(tmp_path / "o")
    assert row["status"] == "decode_error" and "not a regular file" in row["error"]


def test_checkpoints_that_are_not_plain_tensors_are_refused(small, tmp_path):
    import argparse
    import pickle

    import torch

    evil = tmp_path / "evil.ckpt"
    torch.save({"model": {}, "x": argparse.Namespace(a=1)}, evil)  # an arbitrary class: not weights_only loadable
    raw = tmp_path / "raw.ckpt"
    raw.write_bytes(pickle.dumps({"model": {}}))  # a raw pickle: torch printed a UserWarning first
    for ck in (evil, raw):
        one_line(dcorr("eval", "--shards", str(small), "--checkpoint", str(ck), check=False), 2,
                 "not a plain tensor checkpoint")
        one_line(dcorr("finetune", "--shards", str(small), "--init", str(ck), "--out", str(tmp_path / "f"),
                       check=False), 2, "not a plain tensor checkpoint")
