"""The fourth hostile battery (issue 34): one rule for what an output may replace, importers that never
read outside their input nor allocate more than it justifies, values checked by what they must be,
every option checked before the first expensive step. Each test fails on the code the issue ran."""
from __future__ import annotations

import json
import os
import pickle
import shutil
import stat

import numpy as np
import pytest

from helpers import copy_dataset, dcorr, one_line

pytestmark = pytest.mark.faults


def _snapshot(folder):
    return {p: p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file() and not p.is_symlink()}


# --- 1–2: outputs -------------------------------------------------------------------------------------

def test_a_fifo_or_a_device_at_an_output_path_is_never_replaced(small, tmp_path):
    """Regression: Store.write_bytes os.replace'd a temp file over whatever was at the path: a character
    device (mknod c 1 7, /dev/full) or a FIFO became a PNG."""
    fifo = tmp_path / "fifo.png"
    os.mkfifo(fifo)
    one_line(dcorr("stats", str(small), "--plot", str(fifo), check=False), 2, "not a regular file")
    assert stat.S_ISFIFO(os.lstat(fifo).st_mode)
    dev = tmp_path / "dev.png"
    try:
        os.mknod(dev, 0o600 | stat.S_IFCHR, os.makedev(1, 7))  # a /dev/full of our own (needs root)
    except PermissionError:
        pytest.skip("mknod needs root")
    one_line(dcorr("stats", str(small), "--plot", str(dev), check=False), 2, "not a regular file")
    assert stat.S_ISCHR(os.lstat(dev).st_mode)
    from dcorr.manifests.errors import DatasetError
    from dcorr.manifests.store import Store

    with pytest.raises(DatasetError, match="device, FIFO or socket"):  # the store itself, under every writer
        Store(str(tmp_path)).write_bytes("dev.png", b"x")
    assert stat.S_ISCHR(os.lstat(dev).st_mode)


def test_outputs_never_land_on_or_in_the_commands_inputs(small, tmp_path):
    """Regression: `stats ob --plot ob/manifests/<unit>.parquet` replaced a manifest with a PNG;
    `select ob --out ob/dataset.json` replaced the dataset's own dataset.json."""
    ob = copy_dataset(small, tmp_path / "ob")
    before = _snapshot(ob)
    (manifest,) = (ob / "manifests").glob("*.parquet")
    one_line(dcorr("stats", str(ob), "--plot", str(manifest), check=False), 2, "overlaps the input")
    one_line(dcorr("select", str(ob), "--select", "count=2", "--out", str(ob / "dataset.json"), check=False), 2,
             "overlaps the input")
    key = next(r["pair_key"] for r in __import__("helpers").manifest(ob) if r["status"] == "ok")
    one_line(dcorr("show", str(ob), key, "--out", str(ob / "p.png"), check=False), 2, "overlaps the input")
    assert _snapshot(ob) == before


def test_a_users_file_at_an_output_path_is_kept_and_dcorrs_own_is_replaced(small, tmp_path):
    """Regression: a user's mine.json / mine.png at --out / --plot was overwritten (only `card` checked
    dcorr's mark). dcorr's own output (its mark) is replaced on a re-run."""
    mine_json, mine_png = tmp_path / "mine.json", tmp_path / "mine.png"
    mine_json.write_text('{"my": "notes"}')
    mine_png.write_bytes(b"\x89PNG\r\n\x1a\n" + b"\x00" * 64)
    one_line(dcorr("select", str(small), "--select", "count=2", "--out", str(mine_json), check=False), 2,
             "was not written by dcorr")
    one_line(dcorr("stats", str(small), "--plot", str(mine_png), check=False), 2, "was not written by dcorr")
    assert mine_json.read_text() == '{"my": "notes"}' and len(mine_png.read_bytes()) == 72
    ours = tmp_path / "sub.json"
    for _ in range(2):  # written, then replaced: it carries dcorr's mark
        dcorr("select", str(small), "--select", "count=2", "--out", str(ours))
    plot = tmp_path / "plot.png"
    for _ in range(2):
        dcorr("stats", str(small), "--plot", str(plot))
    from dcorr.manifests.output import dcorr_wrote

    assert dcorr_wrote(ours) and dcorr_wrote(plot) and not dcorr_wrote(mine_png)


def test_importers_never_overwrite_their_input(tmp_path):
    """Regression: `import pairs LIST --out LIST` and `import megadepth-npz F --out F` overwrote the input."""
    lst = tmp_path / "pairs.txt"
    lst.write_text("a.png b.png 0 0 " + " ".join(["1"] * 34) + "\n")
    (tmp_path / "imgs").mkdir()
    before = lst.read_bytes()
    one_line(dcorr("import", "pairs", str(lst), "--images", str(tmp_path / "imgs"), "--out", str(lst), check=False),
             2, "is the input")
    assert lst.read_bytes() == before
    npz = tmp_path / "scene.npz"
    npz.write_bytes(pickle.dumps({"image_paths": []}, protocol=4))
    raw = npz.read_bytes()
    one_line(dcorr("import", "megadepth-npz", str(npz), "--root", str(tmp_path / "imgs"), "--out", str(npz),
                   check=False), 2, "is the input")
    assert npz.read_bytes() == raw
    one_line(dcorr("import", "pairs", str(lst), "--images", str(tmp_path / "imgs"), "--out",
                   str(tmp_path / "imgs" / "posed.json"), check=False), 2, "overlaps the input")  # not into images


def test_import_hdf5_refuses_a_symlinked_out_and_nesting_in_datasets_and_runs(small, tmp_path):
    """Regression: `import hdf5 --out` followed a symlinked --out and nested datasets inside datasets
    and run folders."""
    from test_conformance import oanet_dump

    oanet_dump(tmp_path / "d.hdf5", n_pairs=2)
    real = tmp_path / "real"
    real.mkdir()
    (tmp_path / "link").symlink_to(real)
    one_line(dcorr("import", "hdf5", str(tmp_path / "d.hdf5"), "--out", str(tmp_path / "link"), check=False), 2,
             "is a symlink")
    ds = copy_dataset(small, tmp_path / "ds")
    one_line(dcorr("import", "hdf5", str(tmp_path / "d.hdf5"), "--out", str(ds / "inner"), check=False), 2,
             "inside the dcorr dataset")
    run = tmp_path / "run"
    run.mkdir()
    (run / "config.json").write_text("{}")
    (run / "metrics.jsonl").write_text("")
    one_line(dcorr("import", "hdf5", str(tmp_path / "d.hdf5"), "--out", str(run / "x"), check=False), 2,
             "inside the dcorr run")
    assert list(real.iterdir()) == [] and not (ds / "inner").exists() and not (run / "x").exists()


def test_memory_urls_are_refused_and_the_file_hint_keeps_its_slash(small, tmp_path):
    one_line(dcorr("select", str(small), "--select", "count=1", "--out", "memory://x/sub.json", check=False), 2,
             "memory://")
    p = dcorr("select", str(small), "--select", "count=1", "--out", "file:/tmp/x/sub.json", check=False)
    one_line(p, 2, "file:///tmp/x/sub.json")


# --- 3: HDF5 never reads outside the file --------------------------------------------------------------

def _dump(tmp_path, edit):
    import h5py

    from test_conformance import oanet_dump

    path = tmp_path / "d.hdf5"
    oanet_dump(path, n_pairs=2)
    with h5py.File(path, "a") as h5:
        edit(h5, tmp_path)
    return path


def _external_link(h5, tmp):
    import h5py

    secret = tmp / "secret.hdf5"
    with h5py.File(secret, "w") as s:
        s["x"] = np.arange(16, dtype=np.float32).reshape(1, 4, 4)
    del h5["xs"]["0"]
    h5["xs"]["0"] = h5py.ExternalLink(str(secret), "x")


def _external_storage(h5, tmp):
    raw = tmp / "raw.bin"
    raw.write_bytes(np.arange(4 * 500, dtype=np.float32).tobytes())
    del h5["xs"]["0"]
    h5["xs"].create_dataset("0", shape=(1, 500, 4), dtype=np.float32, external=[(str(raw), 0, 4 * 4 * 500)])


def _virtual(h5, tmp):
    import h5py

    other = tmp / "other.hdf5"
    with h5py.File(other, "w") as s:
        s["x"] = np.ones((1, 500, 4), np.float32)
    layout = h5py.VirtualLayout(shape=(1, 500, 4), dtype=np.float32)
    layout[:] = h5py.VirtualSource(str(other), "x", shape=(1, 500, 4))
    del h5["xs"]["0"]
    h5["xs"].create_virtual_dataset("0", layout)


def _soft_loop(h5, tmp):
    import h5py

    del h5["xs"]["0"]
    h5["xs"]["0"] = h5py.SoftLink("/xs/0")


@pytest.mark.parametrize("edit,needle", [(_external_link, "ExternalLink"), (_external_storage, "external or virtual"),
                                         (_virtual, "external or virtual"), (_soft_loop, "SoftLink")])
def test_hdf5_links_external_storage_and_virtual_datasets_are_refused(tmp_path, edit, needle):
    """Regression: a dump whose xs/0 was stored in another file imported with rc 0 and that file's bytes
    became the sample's correspondences (a soft-link loop was a traceback)."""
    path = _dump(tmp_path, edit)
    out = tmp_path / "out"
    one_line(dcorr("import", "hdf5", str(path), "--out", str(out), check=False), 2, needle)
    assert not out.exists()


def test_hdf5_shapes_names_and_empty_pairs_are_checked_before_reading(tmp_path):
    """Regression: a (1, 4e8, 4) dataset with no storage was read whole (11.9 GiB); the names 1 / 01 / 001
    collapsed to one key and verify said ok; a 0-correspondence pair was committed ok; the pair name
    '²' was a traceback."""
    def huge(h5, tmp):
        del h5["xs"]["1"]
        h5["xs"].create_dataset("1", shape=(1, 400_000_000, 4), dtype=np.float32)  # declared, never stored

    path = _dump(tmp_path, huge)
    out = tmp_path / "out"
    dcorr("import", "hdf5", str(path), "--out", str(out))
    rows = {r["frame0"]: r for r in __import__("helpers").manifest(out)}
    assert rows[1]["status"] == "error" and "(1, 400000000, 4)" in rows[1]["error"] and rows[0]["status"] == "ok"

    def empty(h5, tmp):
        for g in ("xs", "ys"):
            del h5[g]["1"]
        h5["xs"]["1"] = np.zeros((1, 0, 4), np.float32)
        h5["ys"]["1"] = np.zeros((0, 1), np.float32)

    (tmp_path / "e").mkdir()
    dcorr("import", "hdf5", str(_dump(tmp_path / "e", empty)), "--out", str(tmp_path / "out2"))
    rows = {r["frame0"]: r for r in __import__("helpers").manifest(tmp_path / "out2")}
    assert rows[1]["status"] == "error" and rows[1]["error"] == "no correspondences"

    for name in ("01", "²"):
        def rename(h5, tmp, name=name):
            for g in h5:
                h5[g][name] = h5[g]["1"]
                del h5[g]["1"]

        (tmp_path / name).mkdir()
        one_line(dcorr("import", "hdf5", str(_dump(tmp_path / name, rename)), "--out", str(tmp_path / name / "o"),
                       check=False), 2, "pair name")


def test_a_failed_hdf5_import_leaves_nothing_and_can_be_rerun(tmp_path, monkeypatch):
    """Regression: a failed import left .tmp and blocked the re-run."""
    from test_conformance import oanet_dump

    from dcorr.datagen import writer

    oanet_dump(tmp_path / "d.hdf5", n_pairs=2)
    real = writer.UnitWriter.commit

    def full_disk(self, rows):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(writer.UnitWriter, "commit", full_disk)
    out = tmp_path / "out"
    one_line(dcorr("import", "hdf5", str(tmp_path / "d.hdf5"), "--out", str(out), check=False), 2,
             "No space left on device")
    assert not out.exists()
    monkeypatch.setattr(writer.UnitWriter, "commit", real)
    dcorr("import", "hdf5", str(tmp_path / "d.hdf5"), "--out", str(out))
    assert dcorr("verify", str(out)).returncode == 0


# --- 4: the pickle reader's limits ---------------------------------------------------------------------

def _npz(tmp_path, data: bytes):
    p = tmp_path / "bomb.npz"
    p.write_bytes(data)
    (tmp_path / "root").mkdir(exist_ok=True)
    return dcorr("import", "megadepth-npz", str(p), "--root", str(tmp_path / "root"), "--out",
                 str(tmp_path / "o.json"), check=False)


def _dag(depth: int) -> bytes:
    """A ~100-byte pickle of `depth` nested lists, each holding the previous twice (shared, memoised):
    a tree expansion is 2^depth lists."""
    out = bytearray(b"\x80\x04]\x94")  # PROTO 4, EMPTY_LIST, MEMOIZE (memo 0)
    for k in range(depth):
        out += b"(h" + bytes([k]) + b"h" + bytes([k]) + b"l\x94"  # MARK, BINGET k ×2, LIST, MEMOIZE (k + 1)
    out += b"."
    return bytes(out)


def test_a_shared_reference_dag_stays_a_dag(tmp_path):
    """Regression: 22 nested lists of shared references took 43 s and 1.68 GB (40: unbounded). Now
    the unpickler's memo keeps them shared: one line at once (not a dict), no expansion."""
    import time

    from dcorr.datagen.importers.safe_npz import load_pickle_data

    t = time.perf_counter()
    v = load_pickle_data(_dag(40))
    assert time.perf_counter() - t < 2 and v[0] is v[1]
    one_line(_npz(tmp_path, _dag(40)), 2, "not a dict of arrays")


@pytest.mark.parametrize("data,needle", [
    (b"\x80\x04\x8e" + (1200 << 20).to_bytes(8, "little") + b"x" * 250 + b".", "malformed pickle"),  # bytes(1.2 GB)
    (b"\x80\x04\x8e" + (8 << 40).to_bytes(8, "little") + b".", "malformed pickle"),  # 8 TB
    (b"\x80\x04cos\nsystem\n(S'touch PWNED'\ntR.", "refused pickle global os.system"),
    (b"\x80\x04\x81.", "refused pickle opcode NEWOBJ"),
    (pickle.dumps({k: 5 for k in ("image_paths", "intrinsics", "poses", "pair_infos")}, protocol=4),
     "pair_infos is a int"),  # members of the wrong kind
    (pickle.dumps({"image_paths": ["a"], "intrinsics": [{"x": 1}], "poses": [np.eye(4)],
                   "pair_infos": [((0, 0), 0.5, None)]}, protocol=4), "intrinsics / pose are not"),
    (b"\x80\x04K\x05.", "holds a int"),
])
def test_hostile_or_lying_pickles_are_one_line_without_allocating(tmp_path, data, needle):
    """Regression: sizes came from the file (bytes(N) for a 250-byte member allocated 1.2 GB; headers
    claiming 8 TB were tracebacks); members of the wrong type were tracebacks."""
    import resource

    before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    p = _npz(tmp_path, data)
    one_line(p, 2, needle)
    assert resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - before < 200 << 10  # KiB: < 200 MiB more
    assert not (tmp_path / "PWNED").exists() and not (tmp_path / "o.json").exists()


def test_an_npz_whose_members_together_exceed_the_limit_is_refused(tmp_path, monkeypatch):
    """Regression: the 256 MB limit was per member (eight deflated 200 MB members loaded at 1.87 GB);
    it is now the members' total, checked from the zip directory before any is read."""
    from dcorr.datagen.importers import safe_npz

    monkeypatch.setattr(safe_npz, "MAX_FILE", 1 << 20)
    path = tmp_path / "many.npz"
    np.savez_compressed(path, **{f"m{k}": np.zeros(200_000, np.float32) for k in range(8)})  # 8 × 800 kB, tiny on disk
    with pytest.raises(safe_npz.NpzError, match="more than 1048576 bytes decompressed"):
        safe_npz.read_npz(str(path))


def test_an_npz_member_header_claiming_more_than_it_holds_is_refused(tmp_path):
    from dcorr.datagen.importers import safe_npz

    raw = bytearray(__import__("helpers").npy_bytes(np.zeros(4, np.float64), allow_pickle=False))
    raw[raw.index(b"(4,)"):raw.index(b"(4,)") + 4] = b"(9,)"
    import zipfile

    with zipfile.ZipFile(tmp_path / "x.npz", "w") as z:
        z.writestr("a.npy", bytes(raw))
    with pytest.raises(safe_npz.NpzError, match="header claims"):
        safe_npz.read_npz(str(tmp_path / "x.npz"))


# --- 5: values checked by what they must be -----------------------------------------------------------

def test_a_zero_translation_gt_is_not_a_perfect_score(tmp_path):
    """Regression: a GT with t = 0 scored a translation error of 0° in `benchmark`. Such a pair is left
    out of every row and listed; a source with no scorable pair is refused."""
    from test_benchmark import pair_list

    truth = pair_list(tmp_path, pairs=[(0, 8), (10, 20)])
    posed = tmp_path / "posed.json"
    dcorr("import", "pairs", str(tmp_path / "pairs.txt"), "--images", str(tmp_path / "imgs"), "--out", str(posed))
    doc = json.loads(posed.read_text())
    doc["frames"][3]["T_cw"] = doc["frames"][2]["T_cw"]  # pair 2: the same camera twice, t = 0
    doc["format"] = "dcorr-posed/1"
    posed.write_text(json.dumps(doc))
    assert truth
    out = tmp_path / "b"
    p = dcorr("benchmark", "--source", str(posed), "--matcher", "sift-nn+none", "--protocol", "superglue", "--out",
              str(out), "--quiet", "--workers", "1")
    rep = json.loads((out / "benchmark.json").read_text())
    assert rep["rows"][0]["pairs"] == 1 and len(rep["unscored"]) == 1 and "left out" in p.stdout
    doc["frames"][1]["T_cw"] = doc["frames"][0]["T_cw"]
    posed.write_text(json.dumps(doc))
    one_line(dcorr("benchmark", "--source", str(posed), "--matcher", "sift-nn+none", "--protocol", "superglue",
                   "--out", str(tmp_path / "b2"), "--quiet", "--workers", "1", check=False), 2, "no pair of the source")


def test_absurd_thresholds_and_sizes_are_one_line(small, tmp_path):
    """Regression: --pose-th inf was accepted; benchmark --num-corr 99999999 was not capped;
    import pairs --resize 100000 100000 asked OpenCV for 30 GB."""
    one_line(dcorr("benchmark", "--source", str(small), "--matcher", "stored+none", "--pose-th", "inf", "--out",
                   str(tmp_path / "b"), check=False), 2, "")
    one_line(dcorr("benchmark", "--source", str(small), "--checkpoint", str(small / "dataset.json"), "--num-corr",
                   "99999999", "--out", str(tmp_path / "b"), check=False), 2, "")
    (tmp_path / "imgs").mkdir()
    (tmp_path / "l.txt").write_text("x")
    one_line(dcorr("import", "pairs", str(tmp_path / "l.txt"), "--images", str(tmp_path / "imgs"), "--out",
                   str(tmp_path / "p.json"), "--resize", "100000", "100000", check=False), 2, "at most 8192 px")


def test_duplicate_manifest_rows_are_counted_once_and_verify_reports_them(small, tmp_path):
    """Regression: a duplicated manifest row was counted twice by read_manifests, stats and select."""
    ds = copy_dataset(small, tmp_path / "ds")
    (m,) = (ds / "manifests").glob("*.parquet")
    shutil.copy(m, m.with_name("s999-copied-u00000.parquet"))
    from dcorr.manifests import read_manifests

    t = read_manifests(str(ds), ["pair_key"])
    assert len(t) == 4 == len(set(t["pair_key"].to_pylist()))
    rep = json.loads(dcorr("stats", str(ds), "--json").stdout)
    assert rep["overall"]["pairs_attempted"] == 4
    p = dcorr("verify", str(ds), check=False)
    assert p.returncode == 1 and "4 duplicated pair keys" in p.stdout + p.stderr


def test_eval_shards_equal_to_the_training_shards_are_not_held_out(small, tmp_path):
    """Regression: `pretrain --eval-shards` equal to the training shards was reported as held out."""
    one_line(dcorr("pretrain", "--shards", str(small), "--eval-shards", str(small), "--out", str(tmp_path / "r"),
                   "--preset", "tiny", "--quiet", check=False), 2, "not held out")
    assert not (tmp_path / "r").exists()


# --- 6–7: racers, options checked before the expensive steps -------------------------------------------

def test_each_racer_probes_the_store_with_its_own_key(tmp_path, monkeypatch):
    """Regression: four S3 builds racing into one prefix shared one `.lock.probe` key and three died with
    FileNotFoundError. Each probe is the racer's own now."""
    from dcorr.manifests.store import Store
    from dcorr.pipelines import out_dir

    keys = []
    real = Store.write_bytes

    def spy(self, rel, data):
        keys.append(rel)
        return real(self, rel, data)

    monkeypatch.setattr(Store, "write_bytes", spy)
    for _ in range(2):  # fsspec's in-memory store: an object store with no server
        out_dir.prepare_out(f"memory://racers-{tmp_path.name}/ds", [], False)
    probes = [k for k in keys if k.startswith(".lock.probe")]
    assert len(probes) == 2 and probes[0] != probes[1]


def test_ablate_refuses_a_bad_training_option_before_any_build(tmp_path):
    out = tmp_path / "abl"
    one_line(dcorr("ablate", "--source", "synthetic:small@1", "--finetune-source", "synthetic:small@2",
                   "--eval-source", "synthetic:small@3", "--matchers", "sift-nn", "--preset", "tiny",
                   "--lr-schedule", "nope", "--out", str(out), check=False), 2, "lr_schedule")
    assert not out.exists()


def test_refilter_refuses_a_bad_shard_before_writing_into_dst(small, tmp_path):
    """Regression (from round 3): a FIFO shard still left .lock, .tmp and dataset.json in DST."""
    ds = copy_dataset(small, tmp_path / "ds")
    (tar,) = (ds / "shards").glob("*.tar")
    tar.unlink()
    os.mkfifo(tar)
    dst = tmp_path / "dst"
    one_line(dcorr("refilter", str(ds), "--out", str(dst), check=False), 2, "not a regular file")
    assert not dst.exists() or list(dst.iterdir()) == []


def test_a_symlinked_input_file_the_user_names_is_followed(tmp_path):
    """Regression: a symlinked pair list the user named was refused ("not followed"); only links planted
    inside outputs are a risk."""
    from test_benchmark import pair_list

    pair_list(tmp_path, pairs=[(0, 8)])
    (tmp_path / "link.txt").symlink_to(tmp_path / "pairs.txt")
    dcorr("import", "pairs", str(tmp_path / "link.txt"), "--images", str(tmp_path / "imgs"), "--out",
          str(tmp_path / "posed.json"))
    assert json.loads((tmp_path / "posed.json").read_text())["pairs"] == [[0, 1]]
