"""Bad inputs are a recorded skip, a counted refusal or one line — never a hang, a traceback, a
silently wrong label, or a NaN that trains."""
from __future__ import annotations

import io
import json
import os
import re
import struct
import subprocess
import sys
import zlib

import cv2
import numpy as np
import pytest

from helpers import copy_dataset, dcorr, hostile_dataset, manifest, npy_bytes, one_line

pytestmark = pytest.mark.faults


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


def _posed(tmp_path, frames_extra=None) -> dict:
    from dcorr.datagen.sources import synthetic

    sc = synthetic.SCENES["small"]
    frames = []
    for k in (0, 10):
        img, _ = synthetic.render(sc, synthetic.pose(sc, k, 0), 0, k)
        cv2.imwrite(str(tmp_path / f"{k}.png"), img[..., ::-1])
        frames.append({"image": f"{k}.png", "K": synthetic.intrinsics(sc).tolist(), "T_cw": synthetic.pose(sc, k,
                                                                                                           0).tolist()})
    return {"format": "dcorr-posed/1", "frames": frames, "pairs": [[0, 1]]}


@pytest.mark.parametrize("field,value,needle", [
    ("T_cw", "identity", "'T_cw' must be a 4×4 matrix of numbers"),
    ("K", [[1, 0, 0], [0, 1]], "'K' must be a 3×3 matrix of numbers"),
    ("timestamp", "noon", "'timestamp' must be a number"),
    ("dist", [0.0] * 20, "'dist' must be 4, 5, 8, 12 or 14 numbers"),
    ("fps", "thirty", "'fps' must be a number > 0"),
])
def test_bad_posed_json_is_one_recorded_row(tmp_path, field, value, needle):
    doc = _posed(tmp_path)
    (doc if field == "fps" else doc["frames"][1])[field] = value
    (tmp_path / "bad.json").write_text(json.dumps(doc))
    out = tmp_path / "o"
    dcorr("build", "--source", str(tmp_path / "bad.json"), "--source", "synthetic:small", "--max-pairs", "2",
          "--out", str(out), "--quiet")
    rows = manifest(out)
    bad = [r for r in rows if r["source"].endswith("bad.json")]
    assert len(bad) == 1 and bad[0]["status"] == "error" and needle in bad[0]["error"] and "bad.json" in bad[0]["error"]
    assert sum(r["status"] == "ok" for r in rows) == 2  # the other source built


def _chunk(t: bytes, d: bytes) -> bytes:
    return struct.pack(">I", len(d)) + t + d + struct.pack(">I", zlib.crc32(t + d))


def _png_header(w: int, h: int, depth: int = 8, colour: int = 2, data: bytes = b"") -> bytes:
    ihdr = struct.pack(">IIBBBBB", w, h, depth, colour, 0, 0, 0)
    idat = _chunk(b"IDAT", data) if data else b""
    return b"\x89PNG\r\n\x1a\n" + _chunk(b"IHDR", ihdr) + idat + _chunk(b"IEND", b"")


def _zero_png_16bit(w: int, h: int) -> bytes:
    """A real, decodable all-zero 16-bit grey PNG: w·h·2 bytes of pixels in well under a megabyte."""
    z = zlib.compressobj(9)
    row = b"\x00" * (1 + 2 * w)
    data = b"".join(z.compress(row) for _ in range(h)) + z.flush()
    return _png_header(w, h, 16, 0, data)


# peak resident memory of this process (kB): VmHWM starts afresh at exec, unlike ru_maxrss, which keeps the
# high-water mark of the (forked) pytest process
HWM = "int(next(x for x in open('/proc/self/status') if x.startswith('VmHWM')).split()[1])"


def test_decompression_bomb_and_truncated_jpeg_are_skips(tmp_path):
    imgs = tmp_path / "imgs"
    imgs.mkdir()
    (imgs / "a_bomb.png").write_bytes(_png_header(30000, 30000))  # 900 MP claimed, almost no data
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


def test_a_depth_map_bomb_is_refused_from_its_header(tmp_path):
    """Regression: a 761 KB, 20000×20000 depth PNG peaked at 4.27 GB even with --max-pixels 1000000."""
    doc = _posed(tmp_path)
    (tmp_path / "bomb.png").write_bytes(_zero_png_16bit(20000, 20000))  # decodes to 800 MB
    doc["frames"][0]["depth"] = "bomb.png"
    (tmp_path / "p.json").write_text(json.dumps(doc))
    out = tmp_path / "o"
    code = ("import sys; from dcorr.pipelines.cli import main; sys.argv = ['dcorr', 'build', '--source', "
            f"{str(tmp_path / 'p.json')!r}, '--out', {str(out)!r}, '--max-pixels', '1000000', '--quiet', "
            "'--workers', '1']\ntry:\n    main()\nexcept SystemExit:\n    pass\n"
            f"print('PEAK', {HWM})")
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    peak_mb = int(p.stdout.split("PEAK")[1]) / 1024
    (row,) = manifest(out)
    assert "depth" in (row["error"] or "") and "decompression-bomb guard" in row["error"], row
    assert peak_mb < 1500, peak_mb  # the PNG would decode to 800 MB as uint16 and 1.6 GB as float32


def test_sampling_a_few_pairs_of_many_images_does_not_list_them_all():
    """Regression: --pairs exhaustive --max-pairs 10 on 6 000 images listed all 18 M pairs (2.14 GB)."""
    code = ("from dcorr.datagen.conf import PairConf; from dcorr.datagen.pairs import select_pairs\n"
            "p = select_pairs(6000, None, PairConf(mode='exhaustive', max_pairs=10), 0)\n"
            "assert len(p) == 10 and all(0 <= i < j < 6000 for i, j in p)\n"
            f"print('PEAK', {HWM})")
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert p.returncode == 0, p.stderr[-1000:]
    assert int(p.stdout.split("PEAK")[1]) / 1024 < 300


def _meta(key: str, **over) -> dict:
    frame = {"index": 0, "name": "f", "size": [640, 480], "K": [[500.0, 0, 320], [0, 500.0, 240], [0, 0, 1]]}
    meta = {"key": key, "source": "x", "source_kind": "synthetic", "frames": [dict(frame), dict(frame)],
            "matcher": {}, "filter": {}, "normalisation": {"kind": "intrinsics"},
            "gt": {"R": np.eye(3).tolist(), "t": [1.0, 0, 0]}, "seed": 0}
    for k, v in over.items():
        if k == "K":
            meta["frames"][0]["K"] = v
        else:
            meta["gt"][k] = v
    return meta


def _sample(key: str, n: int, case: str) -> dict:
    rng = np.random.default_rng(0)
    corr = rng.uniform(0, 400, (n, 4)).astype(np.float32)
    gt_err = rng.uniform(0, 1e-3, n).astype(np.float32)
    meta = _meta(key)
    if case == "nan":
        corr[:] = np.nan
    elif case == "third_nan":
        corr[: n // 3] = np.nan
    elif case == "huge":
        corr[0, 0] = 3e38
    elif case == "zero_K":
        meta = _meta(key, K=[[0.0, 0, 0], [0, 0, 0], [0, 0, 1]])
    elif case == "string_K":
        meta = _meta(key, K=[["a", 0, 320], [0, 500, 240], [0, 0, 1]])
    elif case == "nan_R":
        meta = _meta(key, R=[[np.nan, 0, 0], [0, 1, 0], [0, 0, 1]])
    elif case == "gt_nan":
        gt_err[3] = np.nan
    elif case == "gt_negative":
        gt_err[3] = -1.0
    members = {"corr.npy": corr, "kept.npy": np.ones(n, bool), "score.npy": np.ones(n, np.float32),
               "gt_err.npy": gt_err}
    out = {f"{key}.{k}": npy_bytes(v, allow_pickle=False) for k, v in members.items()}
    out[f"{key}.meta.json"] = json.dumps(meta).encode()
    return out


CASES = [("nan", "corr.npy: 1600 value(s) not finite"), ("third_nan", "corr.npy: 532 value(s) not finite"),
         ("huge", "beyond 4× the image side"), ("zero_K", "focal lengths 0, 0 are outside"),
         ("string_K", "frame K is not a matrix of numbers"), ("nan_R", "gt.R is not a finite 3×3 matrix"),
         ("gt_nan", "gt_err.npy: 1 value(s) not a finite distance ≥ 0"),
         ("gt_negative", "gt_err.npy: 1 value(s) not a finite distance ≥ 0")]


@pytest.mark.parametrize("case,needle", CASES)
def test_non_finite_and_absurd_values_are_refused_everywhere(small, tmp_path, case, needle):
    """Regression: all-NaN, ⅓-NaN or 3e38 corr, a zero K, a NaN R, a NaN or −1 gt_err passed verify;
    pretrain then exited 0 with NaN losses (13 566 of 13 576 parameters NaN), finetune / eval stopped in
    eigh naming no sample, and a string K was a traceback."""
    rows = manifest(small)
    members = {}
    for r in rows:
        members |= _sample(r["pair_key"], 400, case if r is rows[0] else "ok")
    ds = hostile_dataset(small, tmp_path, members)
    import pyarrow.parquet as pq

    (mf,) = (ds / "manifests").glob("*.parquet")  # the rows match the replaced samples' counts
    t = pq.read_table(mf).to_pylist()
    for r in t:
        r.update(n_putative=400, n_kept=400, shard_sha256=None)
    from dcorr.manifests.codec import table

    pq.write_table(table(t), mf)
    v = dcorr("verify", str(ds), check=False)
    assert v.returncode == 1 and needle in v.stdout, v.stdout
    for cmd in ("pretrain", "finetune"):
        extra = ["--min-kept", "16"] if cmd == "pretrain" else ["--num-corr", "64"]
        p = dcorr(cmd, "--shards", str(ds), "--out", str(tmp_path / cmd), "--preset", "tiny", "--steps", "3", *extra,
                  check=False, timeout=300)
        assert p.returncode == 0, p.stderr[-2000:]
        assert re.search(r"\b1 distinct samples refused", p.stdout) and needle.split(": ", 1)[-1][:20] in p.stdout, \
            p.stdout[-1000:]  # one bad sample, however often resampling reads it
        losses = [json.loads(x)["loss"] for x in (tmp_path / cmd / "metrics.jsonl").read_text().splitlines()]
        assert losses and all(np.isfinite(losses))


def test_changed_sources_are_refused_on_resume(tmp_path):
    """Regression: images added to a folder and the same command re-run mixed frame index 5 = f005.jpg
    (old samples) with 5 = f003.jpg (new ones), and verify said ok."""
    from dcorr.datagen.sources import synthetic

    imgs = tmp_path / "imgs"
    imgs.mkdir()
    sc = synthetic.SCENES["small"]
    for k in (0, 2, 4, 6):
        img, _ = synthetic.render(sc, synthetic.pose(sc, 5 * k, 0), 0, k)
        cv2.imwrite(str(imgs / f"f{k:03d}.jpg"), img[..., ::-1])
    out = tmp_path / "o"
    args = ["build", "--source", str(imgs), "--out", str(out), "--quiet", "--gaps", "1"]
    dcorr(*args)
    dcorr(*args)  # unchanged: resumes (nothing to do)
    img, _ = synthetic.render(sc, synthetic.pose(sc, 15, 0), 0, 3)
    cv2.imwrite(str(imgs / "f003.jpg"), img[..., ::-1])
    one_line(dcorr(*args, check=False), 2, "the sources changed since this dataset was built (source")
    assert "added" in dcorr(*args, check=False).stderr and "f003.jpg" in dcorr(*args, check=False).stderr


def test_a_flipped_byte_is_caught_by_the_shard_checksum(small, tmp_path):
    """Regression: a flipped byte inside corr.npy (a value became 1.1e-38) passed verify and show."""
    ds = copy_dataset(small, tmp_path / "ds")
    (tar,) = (ds / "shards").glob("*.tar")
    data = bytearray(tar.read_bytes())
    at = data.index(b"corr.npy") + 512 + 128 + 40  # inside the first corr.npy's array data
    data[at] ^= 0x01
    tar.write_bytes(bytes(data))
    v = dcorr("verify", str(ds), check=False)
    assert v.returncode == 1 and "sha256" in v.stdout and "the file changed after it was written" in v.stdout
    assert dcorr("verify", "--quick", str(ds)).returncode == 0  # --quick: keys only, no checksums


def test_verify_and_stats_on_broken_manifests(small, tmp_path):
    import pyarrow as pa
    import pyarrow.parquet as pq

    empty = copy_dataset(small, tmp_path / "empty")
    for p in (empty / "manifests").glob("*"):
        p.unlink()
    for cmd in ("verify", "stats"):
        one_line(dcorr(cmd, str(empty), check=False), 2, f"no manifests yet in {empty}")
    bad = copy_dataset(small, tmp_path / "bad")
    (mf,) = (bad / "manifests").glob("*.parquet")
    mf.write_bytes(b"PAR1 not really")
    v = dcorr("verify", str(bad), check=False)
    assert v.returncode == 1 and "unreadable" in v.stdout and "moves it aside" in v.stdout
    pq.write_table(pa.table({"pair_key": ["a"], "n_putative": ["many"]}), mf)
    one_line(dcorr("stats", str(bad), check=False), 2, "does not match dcorr's schema")


def _meta_ok(key: str) -> bytes:
    frames = [{"size": [4, 4]}, {"size": [4, 4]}]
    return json.dumps({"key": key, "source": "x", "source_kind": "video", "frames": frames,
                       "matcher": {}, "filter": {}, "normalisation": {"kind": "image_size"}, "gt": {},
                       "seed": 0}).encode()


@pytest.mark.parametrize("case,needle", [
    ("pickle", "refusing member 'payload.pyd'"), ("object", "dtype object"), ("bomb", "header claims"),
    ("meta", "meta.json: not valid JSON"), ("deep", "meta.json: JSON nested too deeply"),
    ("lengths", "rows, corr.npy has"), ("row", "manifest says"),
])
def test_verify_checks_sample_contents(small, tmp_path, case, needle):
    import pickle

    key = manifest(small)[0]["pair_key"]
    n = manifest(small)[0]["n_putative"]
    corr, kept, score = np.zeros((n, 4), np.float32), np.ones(n, bool), np.zeros(n, np.float32)
    m = {f"{key}.corr.npy": npy_bytes(corr), f"{key}.kept.npy": npy_bytes(kept), f"{key}.score.npy": npy_bytes(score),
         f"{key}.meta.json": _meta_ok(key)}
    if case == "pickle":
        m[f"{key}.payload.pyd"] = pickle.dumps({"x": 1})
    elif case == "object":
        m[f"{key}.score.npy"] = npy_bytes(np.array([{"a": 1}] * n, dtype=object))
    elif case == "bomb":  # a header claiming 10⁹ rows over n rows of data
        buf = io.BytesIO()
        np.lib.format.write_array_header_1_0(buf, {"descr": "<f4", "fortran_order": False, "shape": (10**9,)})
        m[f"{key}.score.npy"] = buf.getvalue() + np.zeros(n, np.float32).tobytes()
    elif case == "meta":
        m[f"{key}.meta.json"] = b"{not json"
    elif case == "deep":  # the recursion limit of json.loads: it was a traceback in verify and show
        m[f"{key}.meta.json"] = b"[" * 100_000 + b"]" * 100_000
    elif case == "lengths":
        m[f"{key}.kept.npy"] = npy_bytes(np.ones(n - 1, bool))
    elif case == "row":
        m[f"{key}.kept.npy"] = npy_bytes(np.zeros(n, bool))
    ds = hostile_dataset(small, tmp_path, m)
    v = dcorr("verify", str(ds), check=False)
    assert v.returncode == 1 and needle in v.stdout, v.stdout
    assert "manifest keys missing" in v.stdout  # the other keys of the replaced shard are reported, not hidden
    assert dcorr("verify", "--quick", str(ds), check=False).stdout.count(needle) == 0  # --quick: keys only
    if case == "deep":
        one_line(dcorr("show", str(ds), key, "--out", str(tmp_path / "s.png"), check=False), 2, "nested too deeply")
