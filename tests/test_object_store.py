"""Datasets in object storage, on a real S3 endpoint on localhost (moto's server, started here), and
read by Hugging Face `datasets`: the same commit, resume and safety guarantees as a local folder.
`pytest -m extras` (pip install '.[s3,hub]' 'moto[server]'), run by .ci/run."""
from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from helpers import dcorr, read_samples

pytestmark = pytest.mark.extras
EXE = str(Path(sys.executable).with_name("dcorr"))
BUILD = ["--source", "synthetic:small", "--max-pairs", "8", "--unit-pairs", "2", "--quiet"]


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture(scope="module")
def s3():
    """A moto S3 server on 127.0.0.1; yields (environment for dcorr, fs, restart())."""
    pytest.importorskip("s3fs", reason="pip install '.[s3]'")
    server_mod = pytest.importorskip("moto.server", reason="pip install 'moto[server]'")
    port = _free_port()
    state = {"server": server_mod.ThreadedMotoServer(ip_address="127.0.0.1", port=port, verbose=False)}
    state["server"].start()
    env = {"AWS_ACCESS_KEY_ID": "testing", "AWS_SECRET_ACCESS_KEY": "testing", "AWS_DEFAULT_REGION": "us-east-1",
           "AWS_ENDPOINT_URL": f"http://127.0.0.1:{port}"}
    old = {k: os.environ.get(k) for k in env}
    os.environ.update(env)
    import s3fs

    fs = s3fs.S3FileSystem(skip_instance_cache=True)
    fs.mkdir("dcorr-test")

    def restart():
        state["server"] = server_mod.ThreadedMotoServer(ip_address="127.0.0.1", port=port, verbose=False)
        state["server"].start()

    yield {"env": {**os.environ, **env}, "fs": fs, "restart": restart, "state": state}
    state["server"].stop()
    for k, v in old.items():
        os.environ.pop(k) if v is None else os.environ.__setitem__(k, v)


@pytest.fixture(scope="module")
def local_ref(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("s3ref") / "ds"
    dcorr("build", *BUILD, "--out", str(out), "--workers", "1")
    return out


def _tars(fs, url: str) -> dict[str, bytes]:
    key = url.split("://", 1)[1]
    return {p.rsplit("/", 1)[-1]: fs.cat(p) for p in sorted(fs.ls(f"{key}/shards")) if p.endswith(".tar")}


def test_build_into_s3_has_the_local_build_keys_and_bytes(s3, local_ref):
    url = "s3://dcorr-test/one"
    dcorr("build", *BUILD, "--out", url, "--workers", "2", env=s3["env"])
    local = {p.name: p.read_bytes() for p in sorted((local_ref / "shards").glob("*.tar"))}
    assert _tars(s3["fs"], url) == local and len(local) == 4
    assert not s3["fs"].exists("dcorr-test/one/.lock")  # the lease is released
    rep = json.loads(dcorr("stats", url, "--json", env=s3["env"]).stdout)
    assert rep["overall"]["pairs_ok"] == 8
    assert dcorr("verify", url, env=s3["env"]).stdout.startswith("ok: 4 units, 4 shards, 8 samples")
    sel = json.loads(dcorr("select", url, "--select", "count=3;seed=1", env=s3["env"]).stdout)
    assert sel["pairs"] == 3
    run = Path(os.environ.get("TMPDIR", "/tmp")) / f"dcorr-s3-run-{os.getpid()}"
    p = dcorr("pretrain", "--shards", url, "--out", str(run), "--preset", "tiny", "--steps", "3", "--quiet",
              env=s3["env"])
    assert "checkpoint:" in p.stdout and (run / "last.ckpt").exists()
    seen = json.loads((run / "shards_seen.json").read_text())
    assert seen and all(u.startswith(f"{url}/shards/") for u in seen)  # streamed through fsspec, no pipe:


def test_kill_9_mid_build_then_resume_is_exact(s3, local_ref):
    url = "s3://dcorr-test/killed"
    p = subprocess.Popen([EXE, "build", *BUILD, "--out", url, "--workers", "1"], env=s3["env"],
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, start_new_session=True)
    deadline = time.time() + 120
    while time.time() < deadline and len([x for x in s3["fs"].ls("dcorr-test/killed/manifests", refresh=True)
                                          if x.endswith(".parquet")] if s3["fs"].exists("dcorr-test/killed/manifests")
                                         else []) < 1:
        time.sleep(0.1)
    os.killpg(p.pid, signal.SIGKILL)
    p.wait()
    dcorr("build", *BUILD, "--out", url, "--workers", "1", env=s3["env"])  # the dead build's lease is stale at once
    local = {x.name: x.read_bytes() for x in sorted((local_ref / "shards").glob("*.tar"))}
    assert _tars(s3["fs"], url) == local
    assert dcorr("verify", url, env=s3["env"]).returncode == 0


def test_a_second_build_is_refused_by_a_fresh_lease(s3):
    url = "s3://dcorr-test/leased"
    dcorr("build", *BUILD, "--out", url, "--workers", "1", env=s3["env"])
    lease = {"pid": 1, "host": "another-host", "since": "2026-12-16 10:00:00", "heartbeat": time.time()}
    s3["fs"].pipe("dcorr-test/leased/.lock", json.dumps(lease).encode())
    p = dcorr("build", *BUILD, "--out", url, "--workers", "1", env=s3["env"], check=False)
    assert p.returncode == 2 and "leased by a running build (pid 1 on another-host" in p.stderr
    assert len(p.stderr.strip().splitlines()) == 1
    s3["fs"].pipe("dcorr-test/leased/.lock", json.dumps({**lease, "heartbeat": time.time() - 3600}).encode())
    dcorr("build", *BUILD, "--out", url, "--workers", "1", env=s3["env"])  # a stale lease is taken over


def _take(lay, k, go, won, lost) -> None:
    from dcorr.manifests.errors import DatasetError
    from dcorr.manifests.lease import _acquire, _holder

    go.wait()
    try:
        _acquire(lay, {**_holder(), "taker": k})  # a live pid: a dead one's lease is stale at once
        won.append(k)
    except DatasetError as e:
        lost.append(str(e))


def test_two_builds_at_the_same_instant_cannot_both_take_the_lease(s3):
    """Regression: read-then-write let both of two simultaneous builds take the lease (1 of 2 tries).
    The lease is now created with the store's conditional write: of 8 racing takers exactly one wins,
    in every round, also when they race to replace a stale lease."""
    import threading

    from dcorr.manifests.layout import Layout

    for stale in (False, True):
        for r in range(3):
            url = f"s3://dcorr-test/race-{int(stale)}-{r}"
            if stale:
                s3["fs"].pipe(url.split("://")[1] + "/.lock", json.dumps({"heartbeat": time.time() - 3600}).encode())
            lay, won, lost, go = Layout(url), [], [], threading.Barrier(8)
            threads = [threading.Thread(target=_take, args=(lay, k, go, won, lost)) for k in range(8)]
            for t in threads:
                t.start()
            for t in threads:
                t.join()
            assert len(won) == 1 and len(lost) == 7, (stale, won, lost[:2])
            held = json.loads(s3["fs"].cat(url.split("://")[1] + "/.lock"))
            assert held["taker"] == won[0]


@pytest.mark.parametrize("lease", [b'"just a string"', b"[1, 2, 3]", b'{"heartbeat": "soon", "pid": 1}',
                                   b"not json at all", b'{"pid": 1, "host": "h", "heartbeat": 1e12}'])
def test_a_malformed_lease_is_stale_not_a_traceback_or_a_lock_for_good(s3, lease):
    """Regression: a string heartbeat or a JSON list was a traceback; a heartbeat far in the future
    locked the prefix for good."""
    url = f"s3://dcorr-test/malformed-{abs(hash(lease)) % 10_000}"
    s3["fs"].pipe(url.split("://")[1] + "/.lock", lease)
    p = dcorr("build", *BUILD, "--out", url, "--workers", "1", env=s3["env"], check=False)
    assert p.returncode == 0, p.stderr[-1500:]
    assert not s3["fs"].exists(url.split("://")[1] + "/.lock")  # taken over, then released


def test_file_outputs_at_an_object_store_url_go_through_the_store(s3, tmp_path):
    """Regression: select --out / stats --plot / show --out at s3://… wrote a local folder named s3:."""
    url = "s3://dcorr-test/outputs-ds"
    dcorr("build", *BUILD, "--out", url, "--workers", "1", env=s3["env"])
    dcorr("select", url, "--select", "count=3;seed=0", "--out", "s3://dcorr-test/outputs/sub.json", env=s3["env"],
          cwd=tmp_path)
    assert json.loads(s3["fs"].cat("dcorr-test/outputs/sub.json"))["pairs"] == 3
    dcorr("stats", url, "--plot", "s3://dcorr-test/outputs/stats.png", env=s3["env"], cwd=tmp_path)
    assert s3["fs"].cat("dcorr-test/outputs/stats.png")[:4] == b"\x89PNG"
    dcorr("show", url, "--worst", "2", "--out", "s3://dcorr-test/outputs/worst", env=s3["env"], cwd=tmp_path)
    assert len([p for p in s3["fs"].ls("dcorr-test/outputs/worst") if p.endswith(".png")]) == 2
    assert not any(p.name.endswith(":") for p in tmp_path.iterdir())


def test_wrong_bucket_and_missing_credentials_are_one_line_before_any_write(s3):
    p = dcorr("build", *BUILD, "--out", "s3://no-such-bucket/ds", env=s3["env"], check=False)
    assert p.returncode == 2 and "no-such-bucket" in p.stderr and len(p.stderr.strip().splitlines()) == 1
    env = {k: v for k, v in s3["env"].items() if not k.startswith("AWS_ACCESS") and not k.startswith("AWS_SECRET")}
    env |= {"AWS_SHARED_CREDENTIALS_FILE": "/nonexistent", "AWS_CONFIG_FILE": "/nonexistent",
            "AWS_EC2_METADATA_DISABLED": "true"}
    p = dcorr("build", *BUILD, "--out", "s3://dcorr-test/nocreds", env=env, check=False)
    assert p.returncode == 2 and "Traceback" not in p.stderr and len(p.stderr.strip().splitlines()) == 1
    assert not s3["fs"].exists("dcorr-test/nocreds")


def test_a_dropped_connection_is_one_line_and_the_build_resumes(s3, local_ref):
    url = "s3://dcorr-test/dropped"
    p = subprocess.Popen([EXE, "build", *BUILD, "--out", url, "--workers", "1"], env=s3["env"],
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.time() + 120
    while time.time() < deadline and not (s3["fs"].exists("dcorr-test/dropped/manifests") and
                                          s3["fs"].ls("dcorr-test/dropped/manifests", refresh=True)):
        time.sleep(0.05)
    s3["state"]["server"].stop()  # the endpoint goes away mid-build
    try:
        _, err = p.communicate(timeout=300)
    finally:
        s3["restart"]()  # moto's state lives in this process: the bucket comes back as it was
    assert p.returncode == 2 and "Traceback" not in err and len(err.strip().splitlines()) == 1, err[-2000:]
    assert "dcorr-test/dropped" in err
    dcorr("build", *BUILD, "--out", url, "--workers", "1", env=s3["env"])
    local = {x.name: x.read_bytes() for x in sorted((local_ref / "shards").glob("*.tar"))}
    assert _tars(s3["fs"], url) == local


def test_ray_builds_into_s3_without_a_shared_folder(s3, local_ref):
    pytest.importorskip("ray", reason="pip install '.[ray]'")
    url = "s3://dcorr-test/ray"
    dcorr("build", *BUILD, "--out", url, "--workers", "2", "--executor", "ray", env=s3["env"])
    local = {x.name: x.read_bytes() for x in sorted((local_ref / "shards").glob("*.tar"))}
    assert _tars(s3["fs"], url) == local


@pytest.fixture(scope="module")
def mixed(tmp_path_factory) -> Path:
    """A dataset mixing a GT source (synthetic) with a no-GT one (a video), and its card."""
    pytest.importorskip("datasets", reason="pip install '.[hub]'")
    from dcorr.datagen.sources import synthetic

    root = tmp_path_factory.mktemp("hub")
    clip = root / "clip.mp4"
    synthetic.write_video("small", str(clip), seed=0, n_frames=41)
    out = root / "ds"
    dcorr("build", "--source", str(clip), "--source", "synthetic:small", "--max-pairs", "6", "--out", str(out),
          "--quiet", "--workers", "1")
    dcorr("card", str(out), "--license", "cc-by-4.0")
    return out


def test_datasets_loads_a_mixed_dataset_in_any_shard_order(mixed, tmp_path):
    import datasets
    import yaml

    ours = read_samples(mixed)
    tars = sorted(str(p) for p in (mixed / "shards").glob("*.tar"))
    assert "clip" in tars[0]  # the no-GT shard first: the order plain inference fails on
    head = (mixed / "README.md").read_text().split("---\n")[1]
    feats = datasets.Features._from_yaml_list(yaml.safe_load(head)["dataset_info"]["features"])
    for k, order in enumerate((tars, tars[::-1])):
        d = datasets.load_dataset("webdataset", data_files={"train": order}, features=feats, split="train",
                                  cache_dir=str(tmp_path / f"c{k}"))
        _check(d, ours)
    _check(datasets.load_dataset(str(mixed), split="train", cache_dir=str(tmp_path / "card")), ours)


def _check(d, ours: dict) -> None:
    assert len(d) == len(ours) == 12
    by_key = {row["meta.json"]["key"]: row for row in d}
    assert by_key.keys() == ours.keys()
    for key, s in ours.items():
        row = by_key[key]
        for m in ("corr", "kept", "score", "gt_err", "gt_reproj", "gt_px"):
            if m in s:
                np.testing.assert_array_equal(np.asarray(row[f"{m}.npy"], s[m].dtype), s[m])
            else:
                assert row.get(f"{m}.npy") is None  # absent GT reads as None
        assert row["meta.json"]["frames"][0]["size"] == s["meta"]["frames"][0]["size"]


def test_the_card_is_byte_stable(mixed):
    before = (mixed / "README.md").read_bytes(), (mixed / "card.png").read_bytes()
    dcorr("card", str(mixed), "--license", "cc-by-4.0")
    assert ((mixed / "README.md").read_bytes(), (mixed / "card.png").read_bytes()) == before
    text = before[0].decode()
    assert "license: cc-by-4.0" in text and "size_categories:" in text and "12 pairs" in text
    assert "sift-nn" in text and "dcorr 0" in text and "shards/s000-clip-u00000-000.tar" in text


def test_rows_keep_their_keys_and_join_the_manifests(mixed, tmp_path):
    """Regression: the declared features left out __key__ / __url__, so rows loaded through the card
    could be joined to the manifests only through meta.json. The shards (through the card) and the
    manifests (the parquet builder, as the card shows) load with the real `datasets` package and
    join on the key."""
    import datasets

    rows = datasets.load_dataset(str(mixed), split="train", cache_dir=str(tmp_path / "a"))
    man = datasets.load_dataset("parquet", data_files=str(mixed / "manifests" / "*.parquet"), split="train",
                                cache_dir=str(tmp_path / "b"))
    assert 'data_files="PATH/manifests/*.parquet"' in (mixed / "README.md").read_text()
    assert len(rows) == 12 and all(r["__key__"] == r["meta.json"]["key"] for r in rows)
    assert all(r["__url__"].endswith(".tar") for r in rows)
    by_key = {r["pair_key"]: r for r in man}
    from helpers import manifest

    assert len(man) == len(manifest(mixed))  # every attempted pair, ok or not
    for r in rows:
        m = by_key[r["__key__"]]
        assert m["status"] == "ok" and m["n_putative"] == len(r["corr.npy"])
        assert m["shard"] == r["__url__"].rsplit("/", 1)[-1]


def test_the_printed_upload_sends_exactly_the_public_files(mixed):
    """`hf upload` as dcorr card prints it (huggingface-cli upload no longer exists): its include /
    exclude patterns, applied by huggingface_hub's own filter, select the card, dataset.json, the
    committed shards and the manifests — never .lock (a pid and host), temp files or moved-aside
    manifests."""
    import shlex

    from huggingface_hub.utils import filter_repo_objects

    out = dcorr("card", str(mixed), "--license", "cc-by-4.0").stdout
    cmd = shlex.split(out.split("publish the public files only: ", 1)[1].strip())
    assert cmd[:2] == ["hf", "upload"] and "--repo-type" in cmd
    inc = [cmd[i + 1] for i, a in enumerate(cmd) if a == "--include"]
    exc = [cmd[i + 1] for i, a in enumerate(cmd) if a == "--exclude"]
    (mixed / "manifests" / ".broken-x.parquet").write_bytes(b"x")  # a moved-aside manifest: private
    (mixed / ".tmp").mkdir(exist_ok=True)
    (mixed / ".tmp" / "u.tar").write_bytes(b"x")
    try:
        files = sorted(str(p.relative_to(mixed)) for p in mixed.rglob("*") if p.is_file())
        assert ".lock" in files
        sent = sorted(filter_repo_objects(files, allow_patterns=inc, ignore_patterns=exc))
    finally:
        (mixed / "manifests" / ".broken-x.parquet").unlink()
        (mixed / ".tmp" / "u.tar").unlink()
    public = sorted(["README.md", "card.png", "dataset.json"]
                    + [f"shards/{p.name}" for p in (mixed / "shards").glob("*.tar")]
                    + [f"manifests/{p.name}" for p in (mixed / "manifests").glob("*.parquet")])
    assert sent == public
    assert "huggingface-cli" not in (mixed / "README.md").read_text()


def test_card_never_replaces_a_readme_it_did_not_write(mixed, tmp_path):
    import shutil

    ds = tmp_path / "ds"
    shutil.copytree(mixed, ds)
    (ds / "README.md").write_text("# my notes about this data\n")
    p = dcorr("card", str(ds), check=False)
    assert p.returncode == 2 and "not written by dcorr card" in p.stderr and p.stderr.count("\n") == 1
    assert (ds / "README.md").read_text() == "# my notes about this data\n"  # kept, byte for byte
    (ds / "README.md").unlink()
    (ds / "card.png").write_bytes(b"\x89PNG my own plot")
    p = dcorr("card", str(ds), check=False)
    assert p.returncode == 2 and "card.png" in p.stderr and (ds / "card.png").read_bytes() == b"\x89PNG my own plot"
    (ds / "card.png").unlink()
    dcorr("card", str(ds))  # dcorr's own card is made again freely
    dcorr("card", str(ds))
