"""Hostile inputs, kills and interrupts (`pytest -m faults`, run by .ci/run): every case asserts the
exact outcome — exit code, the one-line message, manifest status, files untouched, marker absent."""
from __future__ import annotations

import io
import json
import os
import signal
import subprocess
import sys
import tarfile
import time
from contextlib import contextmanager
from pathlib import Path

import cv2
import numpy as np
import pytest

from helpers import dcorr, manifest

pytestmark = pytest.mark.faults
EXE = str(Path(sys.executable).with_name("dcorr"))


def one_line(p, code: int = 2, needle: str = "") -> str:
    """The process failed with `code` and said one line containing `needle`, no traceback."""
    err = p.stderr.strip()
    assert p.returncode == code, (p.returncode, p.stdout[-500:], err[-1500:])
    assert "Traceback" not in err and len(err.splitlines()) == 1, err[-1500:]
    assert needle in err, err
    return err


@pytest.fixture(scope="module")
def small(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("faults") / "ds"
    dcorr("build", "--source", "synthetic:small", "--out", str(out), "--max-pairs", "4", "--quiet", "--workers", "1")
    return out


def _npy(a) -> bytes:
    b = io.BytesIO()
    np.save(b, a, allow_pickle=True)
    return b.getvalue()


def write_tar(path: Path, members: dict[str, bytes]) -> Path:
    with tarfile.open(path, "w") as tf:
        for name, data in members.items():
            ti = tarfile.TarInfo(name)
            ti.size = len(data)
            tf.addfile(ti, io.BytesIO(data))
    return path


def hostile_dataset(small: Path, tmp: Path, members: dict[str, bytes]) -> Path:
    """A copy of `small` whose one shard is replaced by a tar of `members` (manifests unchanged)."""
    import shutil

    ds = tmp / "hostile"
    shutil.copytree(small, ds)
    (shard,) = (ds / "shards").glob("*.tar")
    write_tar(shard, members)
    return ds


# --- §1 nothing read from a data file executes ---------------------------------------------------

def test_subset_file_cannot_run_shell_commands(small, tmp_path):
    real = next((small / "shards").glob("*.tar"))
    marker = tmp_path / "PWNED"
    sub = tmp_path / "subset.json"
    sub.write_text(json.dumps({"format": "dcorr-subset/1", "shards": {f"pipe:touch {marker}; cat {real}": ["k"]}}))
    p = dcorr("pretrain", "--shards", str(small), "--subset", str(sub), "--out", str(tmp_path / "run"), "--preset",
              "tiny", "--quiet", check=False)
    one_line(p, 2, f"{sub}: shard 'pipe:touch")
    assert "not a local path" in p.stderr and not marker.exists()


def test_a_typed_pipe_url_is_the_users_choice(small, tmp_path):
    real = next((small / "shards").glob("*.tar"))
    dcorr("pretrain", "--shards", f"pipe:cat {real}", "--out", str(tmp_path / "run"), "--preset", "tiny", "--steps",
          "2",
          "--resample", "--quiet", "--min-kept", "16")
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
    dcorr("build", "--source", str(posed), "--out", str(tmp_path / "o2"), "--quiet")
    (row,) = manifest(tmp_path / "o2")
    assert row["status"] == "error" and "not a local path" in row["error"] and not marker.exists()


@pytest.mark.parametrize("name", ["../../escaped.corr.npy", "/tmp/dcorr-abs-escape.corr.npy"])
def test_hostile_member_names_on_every_reader(small, tmp_path, name):
    members = {name: _npy(np.zeros((4, 4), np.float32)), "ok-key.meta.json": b"{}"}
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


# --- §2 --overwrite never touches what dcorr did not write ---------------------------------------

def test_out_overlapping_a_source_is_refused(plane_video, tmp_path):
    src = tmp_path / "srcdir"
    src.mkdir()
    clip = src / "clip.mp4"
    clip.write_bytes(plane_video.read_bytes())
    for out in (src, tmp_path, src / "inside"):
        for extra in ([], ["--overwrite"]):
            one_line(dcorr("build", "--source", str(src), "--out", str(out), *extra, check=False), 2,
                     "overlaps the source")
    assert clip.read_bytes() == plane_video.read_bytes()


def test_overwrite_removes_only_dcorr_datasets(small, tmp_path):
    foreign = tmp_path / "thesis"
    foreign.mkdir()
    (foreign / "thesis.txt").write_text("years of work")
    for extra in ([], ["--overwrite"]):
        p = dcorr("build", "--out", str(foreign), "--max-pairs", "2", *extra, check=False)
        one_line(p, 2, "not a dcorr dataset (holds thesis.txt)")
    assert (foreign / "thesis.txt").read_text() == "years of work"
    import shutil

    ds = tmp_path / "ds"
    shutil.copytree(small, ds)
    (ds / "notes.txt").write_text("mine")
    one_line(dcorr("build", "--out", str(ds), "--overwrite", "--max-pairs", "2", check=False), 2,
             "files dcorr did not write (notes.txt)")
    (ds / "notes.txt").unlink()
    dcorr("build", "--out", str(ds), "--overwrite", "--max-pairs", "2", "--quiet")  # a clean dcorr dataset: replaced
    assert len(manifest(ds)) == 2


def test_second_build_into_one_out_is_refused_naming_the_holder(tmp_path):
    out = tmp_path / "o"
    first = subprocess.Popen([EXE, "build", "--out", str(out), "--max-pairs", "30", "--unit-pairs", "2", "--quiet",
                              "--workers", "1"], stderr=subprocess.PIPE, text=True)
    deadline = time.time() + 60
    while time.time() < deadline and not (out / ".lock").exists():
        time.sleep(0.05)
    time.sleep(0.5)
    p = dcorr("build", "--out", str(out), "--max-pairs", "30", "--unit-pairs", "2", "--quiet", check=False)
    one_line(p, 2, f"locked by a running build (pid {first.pid}")
    assert first.wait(timeout=300) == 0, first.stderr.read()


# --- §3 nothing hangs ----------------------------------------------------------------------------

def test_finetune_on_shards_without_gt_stops_with_a_reason(plane_video, tmp_path):
    out = tmp_path / "nogt"
    dcorr("build", "--source", str(plane_video), "--out", str(out), "--max-pairs", "3", "--quiet")
    p = dcorr("finetune", "--shards", str(out), "--out", str(tmp_path / "ft"), "--preset", "tiny", "--quiet",
              check=False, timeout=120)
    one_line(p, 2, "no GT labels in these shards: finetune / eval need gt_err and a GT pose (3 of 3 samples lack them)")


def test_pretrain_with_too_few_kept_stops_with_a_reason(small, tmp_path):
    p = dcorr("pretrain", "--shards", str(small), "--out", str(tmp_path / "r"), "--preset", "tiny", "--min-kept",
              "100000", "--quiet", check=False, timeout=120)
    one_line(p, 2, "4 of 4 samples have < --min-kept 100000 kept matches")


def test_fifo_source_is_a_recorded_skip(tmp_path):
    fifo = tmp_path / "stream.mp4"
    os.mkfifo(fifo)
    out = tmp_path / "o"
    dcorr("build", "--source", str(fifo), "--source", "synthetic:small", "--max-pairs", "2", "--out", str(out),
          "--quiet", timeout=120)
    rows = {r["source"]: r for r in manifest(out)}
    assert rows[str(fifo)]["status"] == "error" and "not a regular file" in rows[str(fifo)]["error"]
    assert sum(r["status"] == "ok" for r in manifest(out)) == 2


# --- §4 one bad source never stops a build -------------------------------------------------------

@pytest.mark.parametrize("field,value,needle", [
    ("T_cw", "identity", "'T_cw' must be a 4×4 matrix of numbers"),
    ("K", [[1, 0, 0], [0, 1]], "'K' must be a 3×3 matrix of numbers"),
    ("timestamp", "noon", "'timestamp' must be a number"),
    ("dist", [0.0] * 20, "'dist' must be 4, 5, 8, 12 or 14 numbers"),
    ("fps", "thirty", "'fps' must be a number > 0"),
])
def test_bad_posed_json_is_one_recorded_row(tmp_path, field, value, needle):
    from dcorr.datagen.sources import synthetic

    sc = synthetic.SCENES["small"]
    frames = []
    for k in (0, 10):
        img, _ = synthetic.render(sc, synthetic.pose(sc, k, 0), 0, k)
        cv2.imwrite(str(tmp_path / f"{k}.png"), img[..., ::-1])
        frames.append({"image": f"{k}.png", "K": synthetic.intrinsics(sc).tolist(), "T_cw": synthetic.pose(sc, k,
                                                                                                           0).tolist()})
    doc = {"format": "dcorr-posed/1", "frames": frames, "pairs": [[0, 1]]}
    (doc if field == "fps" else frames[1])[field] = value
    (tmp_path / "bad.json").write_text(json.dumps(doc))
    out = tmp_path / "o"
    dcorr("build", "--source", str(tmp_path / "bad.json"), "--source", "synthetic:small", "--max-pairs", "2",
          "--out", str(out), "--quiet")
    rows = manifest(out)
    bad = [r for r in rows if r["source"].endswith("bad.json")]
    assert len(bad) == 1 and bad[0]["status"] == "error" and needle in bad[0]["error"] and "bad.json" in bad[0]["error"]
    assert sum(r["status"] == "ok" for r in rows) == 2  # the other source built


# --- §5 memory ------------------------------------------------------------------------------------

def test_decompression_bomb_and_truncated_jpeg_are_skips(tmp_path):
    import struct
    import zlib

    imgs = tmp_path / "imgs"
    imgs.mkdir()
    # a PNG header claiming 30000 × 30000 (900 MP) with almost no data
    ihdr = struct.pack(">IIBBBBB", 30000, 30000, 8, 2, 0, 0, 0)
    chunk = lambda t, d: struct.pack(">I", len(d)) + t + d + struct.pack(">I", zlib.crc32(t + d))  # noqa: E731
    (imgs / "a_bomb.png").write_bytes(b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr) + chunk(b"IEND", b""))
    from dcorr.datagen.sources import synthetic

    sc = synthetic.SCENES["small"]
    for k in (1, 2):
        img, _ = synthetic.render(sc, synthetic.pose(sc, 10 * k, 0), 0, k)
        cv2.imwrite(str(imgs / f"b{k}.jpg"), img[..., ::-1], [cv2.IMWRITE_JPEG_QUALITY, 95])
    data = (imgs / "b2.jpg").read_bytes()
    (imgs / "b2.jpg").write_bytes(data[: len(data) // 2])  # cut in half: libjpeg would only warn
    out = tmp_path / "o"
    dcorr("build", "--source", str(imgs), "--out", str(out), "--quiet", "--gaps", "1,2")
    errs = {(r["frame0"], r["frame1"]): (r["status"], r["error"]) for r in manifest(out)}
    assert errs[(0, 1)][0] == "decode_error" and "decompression-bomb guard" in errs[(0, 1)][1]
    assert errs[(1, 2)][0] == "decode_error" and "truncated JPEG" in errs[(1, 2)][1]


# --- §6 every mistake is one line ------------------------------------------------------------------

@contextmanager
def tmpfs(path: Path, opts: str):
    path.mkdir()
    if subprocess.run(["mount", "-t", "tmpfs", "-o", opts, "tmpfs", str(path)], capture_output=True).returncode:
        pytest.skip("cannot mount a tmpfs here (needs root): disk-full and read-only cases not run")
    try:
        yield path
    finally:
        subprocess.run(["umount", str(path)], capture_output=True)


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
    spec = tmp_path / "s.toml"
    spec.write_bytes(text if isinstance(text, bytes) else text.encode())
    one_line(dcorr("build", "--spec", str(spec), "--out", str(tmp_path / "o"), check=False), 2, needle)
    assert not (tmp_path / "o").exists()  # nothing written before validation


@pytest.mark.parametrize("args,needle", [
    (["--stride", "0"], "'--stride'"), (["--stride", "-1"], "'--stride'"), (["--gaps", "0"], "gaps: 0 is out of range"),
    (["--gaps", "-10"], "gaps: -10 is out of range"), (["--max-pairs", "0"], "'--max-pairs'"),
    (["--resize", "-100"], "'--resize'"), (["--resize", "1"], "resize: 1 is out of range (0 for off"),
    (["--num-corr", "0"], "'--num-corr'"), (["--num-corr", "-5"], "'--num-corr'"), (["--shard-maxcount", "0"],
                                                                                    "'--shard-maxcount'"),
    (["--workers", "0"], "'--workers'"), (["--workers", "-2"], "'--workers'"), (["--min-motion", "nan"],
                                                                                "'--min-motion'"),
    (["--ransac-px", "-1"], "'--ransac-px'"), (["--batch", "0"], "'--batch'"), (["--overlap", "0.7:0.1"],
                                                                                "LO 0.7 is above HI 0.1"),
])
def test_numeric_options_are_range_checked(tmp_path, args, needle):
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


def test_checkpoint_that_is_not_plain_tensors_is_refused(small, tmp_path):
    import argparse

    import torch

    evil = tmp_path / "evil.ckpt"
    torch.save({"model": {}, "x": argparse.Namespace(a=1)}, evil)  # an arbitrary class: not weights_only loadable
    one_line(dcorr("eval", "--shards", str(small), "--checkpoint", str(evil), check=False), 2,
             "not a plain tensor checkpoint")
    one_line(dcorr("finetune", "--shards", str(small), "--init", str(evil), "--out", str(tmp_path / "f"),
                   check=False), 2,
             "not a plain tensor checkpoint")


def test_verify_and_stats_on_broken_manifests(small, tmp_path):
    import shutil

    import pyarrow as pa
    import pyarrow.parquet as pq

    empty = tmp_path / "empty"
    shutil.copytree(small, empty)
    for p in (empty / "manifests").glob("*"):
        p.unlink()
    for cmd in ("verify", "stats"):
        one_line(dcorr(cmd, str(empty), check=False), 2, f"no manifests yet in {empty}")
    bad = tmp_path / "bad"
    shutil.copytree(small, bad)
    (mf,) = (bad / "manifests").glob("*.parquet")
    mf.write_bytes(b"PAR1 not really")
    one_line(dcorr("verify", str(bad), check=False), 2, "does not match dcorr's schema or is unreadable")
    pq.write_table(pa.table({"pair_key": ["a"], "n_putative": ["many"]}), mf)
    one_line(dcorr("stats", str(bad), check=False), 2, "does not match dcorr's schema")


# --- §7 verify checks contents ----------------------------------------------------------------------

def _meta_ok(key: str) -> bytes:
    frames = [{"size": [4, 4]}, {"size": [4, 4]}]
    return json.dumps({"key": key, "source": "x", "source_kind": "video", "frames": frames,
                       "matcher": {}, "filter": {}, "normalisation": {"kind": "image_size"}, "gt": {},
                       "seed": 0}).encode()


@pytest.mark.parametrize("case,needle", [
    ("pickle", "refusing member 'payload.pyd'"), ("object", "dtype object"), ("bomb", "header claims"),
    ("meta", "meta.json does not parse"), ("lengths", "rows, corr.npy has"), ("row", "manifest says"),
])
def test_verify_checks_sample_contents(small, tmp_path, case, needle):
    import pickle

    key = manifest(small)[0]["pair_key"]
    n = manifest(small)[0]["n_putative"]
    corr, kept, score = np.zeros((n, 4), np.float32), np.ones(n, bool), np.zeros(n, np.float32)
    m = {f"{key}.corr.npy": _npy(corr), f"{key}.kept.npy": _npy(kept), f"{key}.score.npy": _npy(score),
         f"{key}.meta.json": _meta_ok(key)}
    if case == "pickle":
        m[f"{key}.payload.pyd"] = pickle.dumps({"x": 1})
    elif case == "object":
        m[f"{key}.score.npy"] = _npy(np.array([{"a": 1}] * n, dtype=object))
    elif case == "bomb":  # a header claiming 10⁹ rows over n rows of data
        buf = io.BytesIO()
        np.lib.format.write_array_header_1_0(buf, {"descr": "<f4", "fortran_order": False, "shape": (10**9,)})
        m[f"{key}.score.npy"] = buf.getvalue() + np.zeros(n, np.float32).tobytes()
    elif case == "meta":
        m[f"{key}.meta.json"] = b"{not json"
    elif case == "lengths":
        m[f"{key}.kept.npy"] = _npy(np.ones(n - 1, bool))
    elif case == "row":
        m[f"{key}.kept.npy"] = _npy(np.zeros(n, bool))
    ds = hostile_dataset(small, tmp_path, m)
    v = dcorr("verify", str(ds), check=False)
    assert v.returncode == 1 and needle in v.stdout, v.stdout
    assert "manifest keys missing" in v.stdout  # the other keys of the replaced shard are reported, not hidden
    assert dcorr("verify", "--quick", str(ds), check=False).stdout.count(needle) == 0  # --quick: keys only


# --- kill -9 and interrupts -----------------------------------------------------------------------

@pytest.mark.parametrize("trial", range(4))
def test_kill_9_at_random_points_resumes_exactly(plane_video, tmp_path, trial):
    args = ["--source", str(plane_video), "--unit-pairs", "1", "--workers", "1", "--quiet"]
    ref = tmp_path / "ref"
    dcorr("build", "--out", str(ref), *args)
    out = tmp_path / "killed"
    p = subprocess.Popen([EXE, "build", "--out", str(out), *args], start_new_session=True)
    time.sleep(2.0 + 0.8 * trial + np.random.default_rng(trial).uniform(0, 0.7))
    os.killpg(p.pid, signal.SIGKILL)
    p.wait()
    dcorr("build", "--out", str(out), *args)
    assert sorted(r["pair_key"] for r in manifest(out)) == sorted(r["pair_key"] for r in manifest(ref))
    assert not (out / ".tmp").exists() and dcorr("verify", str(out)).returncode == 0
    for x in sorted((ref / "shards").glob("*.tar")):
        assert (out / "shards" / x.name).read_bytes() == x.read_bytes()


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_interrupt_is_one_line_and_resumable(tmp_path, sig):
    out = tmp_path / "o"
    args = ["build", "--out", str(out), "--max-pairs", "40", "--unit-pairs", "2", "--workers", "2", "--quiet"]
    p = subprocess.Popen([EXE, *args], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                         start_new_session=True)
    deadline = time.time() + 120
    while time.time() < deadline and len(list((out / "manifests").glob("*.parquet"))) < 2:
        time.sleep(0.05)
    os.killpg(p.pid, sig)
    _, err = p.communicate(timeout=60)
    assert p.returncode == 130, err
    assert err.strip().startswith("error: interrupted: ") and "re-run the same command to resume" in err
    assert "Traceback" not in err and "leaked" not in err and len(err.strip().splitlines()) == 1, err
    dcorr(*args)
    assert len(manifest(out)) == 40 and dcorr("verify", str(out)).returncode == 0


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_interrupt_at_any_moment_is_one_line(tmp_path, sig):
    """Ctrl-C / SIGTERM at start-up moments: during the CLI's imports (was: a traceback, or killed by
    the signal), while the forkserver imports the worker (was: its traceback), while the pool starts
    (was: workers' unpickling tracebacks), during planning (was: a silent exit 130)."""
    for k, delay in enumerate((0.3, 0.7, 1.0, 1.3, 1.7, 2.2, 3.0)):
        out = tmp_path / f"o{k}"
        args = ["build", "--out", str(out), "--max-pairs", "40", "--unit-pairs", "2", "--workers", "2", "--quiet"]
        p = subprocess.Popen([EXE, *args], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                             start_new_session=True)
        time.sleep(delay)
        os.killpg(p.pid, sig)
        _, err = p.communicate(timeout=60)
        if p.returncode == 0:  # finished first (a fast machine): nothing to check at this moment
            continue
        assert p.returncode == 130, (delay, p.returncode, err[-2000:])
        assert "Traceback" not in err and len(err.strip().splitlines()) == 1 and "interrupted" in err, (delay, err)


def test_executor_ray_without_ray_is_one_line_and_writes_nothing(tmp_path):
    """Ray is an optional extra: without it, `--executor ray` names the extra and `--out` stays absent
    (it used to be left holding an incomplete dataset.json)."""
    out = tmp_path / "ds"
    code = ("import sys; sys.modules['ray'] = None; from dcorr.pipelines.cli import main; "
            f"sys.argv = ['dcorr', 'build', '--out', {str(out)!r}, '--executor', 'ray', '--quiet']; main()")
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    one_line(p, 2, "--executor ray needs Ray: pip install 'dcorr[ray]'")
    assert not out.exists()
