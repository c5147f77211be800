"""Object storage against a local folder, side by side in one run: the same build into a folder and
into s3:// (a real S3 endpoint on localhost: moto's server), then the pre-training loader streaming
the same shards from each. Alternated A/B, median of --repeats.
Targets: build s3 ÷ local ≥ 0.9 (throughput), loader s3 ÷ local ≥ 0.8.

    pip install '.[s3]' 'moto[server]'
    python bench/object_store_bench.py [--repeats 3] [--batches 40] [--loader-only]

The S3 server (moto) runs in its own process, as a real endpoint would: its request handling is not
charged to the loader's process (in-process, its Python request handling shares the loader's GIL).
Localhost has no network latency: each object costs a request but no round trip. See the README
("Object storage") for what a real network changes.
"""
from __future__ import annotations

import argparse
import os
import shutil
import socket
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

BIN = Path(sys.executable).parent
SOURCE = ["--source", "synthetic:default", "--stride", "3", "--gaps", "5,10,20", "--matcher", "sift-nn"]


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def build(out: str, env: dict) -> float:
    t = time.perf_counter()
    subprocess.run([str(BIN / "dcorr"), "build", *SOURCE, "--unit-pairs", str(UNIT_PAIRS), "--out", out, "--quiet"],
                   check=True, env=env,
                   stdout=subprocess.DEVNULL)
    return time.perf_counter() - t


UNIT_PAIRS = 128  # --unit-pairs: 128 is the build's default (one ~8 MB shard per unit at N = 2000)


def _no_prefetch(urls, typed=False):
    """Each shard opened when the loader reaches it (what the loader did before manifests/prefetch.py)."""
    import functools

    from dcorr.manifests.reader import open_shard

    for u in urls:
        yield u, functools.partial(open_shard, u, typed)


def loader_rate(shards: str, batches: int, prefetch: bool = True) -> float:
    import dcorr.model.data as data
    from dcorr.manifests.prefetch import shard_files
    from dcorr.model.conf import LoaderConf
    from dcorr.model.data import make_pipeline

    data.shard_files = shard_files if prefetch else _no_prefetch

    pipe = make_pipeline(LoaderConf(shards=(shards,), mode="pretrain", batch=32, num_kept=512,
                                    epoch_batches=batches + 2))
    it = iter(pipe)
    next(it)
    t = time.perf_counter()
    for _ in range(batches):
        next(it)
    return batches * 32 / (time.perf_counter() - t)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--batches", type=int, default=40)
    ap.add_argument("--loader-only", action="store_true", help="one local build, copied to the bucket")
    ap.add_argument("--unit-pairs", type=int, default=UNIT_PAIRS, help="shard size (pairs per unit)")
    a = ap.parse_args()
    globals()["UNIT_PAIRS"] = a.unit_pairs
    import s3fs

    port = free_port()  # the server in its own process, as a real endpoint: its CPU is not the loader's
    server = subprocess.Popen([sys.executable, "-m", "moto.server", "-H", "127.0.0.1", "-p", str(port)],
                              stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.time() + 30
    while time.time() < deadline:
        try:
            socket.create_connection(("127.0.0.1", port), timeout=0.5).close()
            break
        except OSError:
            time.sleep(0.1)
    creds = {"AWS_ACCESS_KEY_ID": "bench", "AWS_SECRET_ACCESS_KEY": "bench", "AWS_DEFAULT_REGION": "us-east-1",
             "AWS_ENDPOINT_URL": f"http://127.0.0.1:{port}"}
    os.environ.update(creds)
    env = {**os.environ, **creds}
    fs = s3fs.S3FileSystem(skip_instance_cache=True)
    fs.mkdir("dcorr-bench")
    tmp = Path(tempfile.mkdtemp(prefix="dcorr-s3-bench-"))
    t_local, t_s3 = [], []
    try:
        for r in range(1 if a.loader_only else a.repeats):
            local, url = str(tmp / f"ds{r}"), f"s3://dcorr-bench/ds{r}"
            t_local.append(build(local, env))
            if a.loader_only:  # the same bytes in the bucket, without a second build
                fs.put(local, "dcorr-bench/ds0", recursive=True)
            else:
                t_s3.append(build(url, env))
        from dcorr.manifests.reader import Dataset

        pairs = Dataset(str(tmp / "ds0")).doc["pairs_attempted"]
        l_local, l_s3, l_plain = [], [], []
        for _ in range(a.repeats):
            l_local.append(loader_rate(str(tmp / "ds0"), a.batches))
            l_s3.append(loader_rate("s3://dcorr-bench/ds0", a.batches))
            l_plain.append(loader_rate("s3://dcorr-bench/ds0", a.batches, prefetch=False))
    finally:
        server.terminate()
        server.wait()
        shutil.rmtree(tmp, ignore_errors=True)
    ll, ls = statistics.median(l_local), statistics.median(l_s3)
    print(f"\n{pairs} pairs ({' '.join(SOURCE)} --unit-pairs {UNIT_PAIRS}), {os.cpu_count()} workers; median of "
          f"{a.repeats}, alternated")
    print(f"{'what':34} {'local':>10} {'s3 (localhost)':>15} {'s3 ÷ local':>11}")
    if not a.loader_only:
        bl, bs = statistics.median(t_local), statistics.median(t_s3)
        print(f"{'build, pairs/s':34} {pairs / bl:10.2f} {pairs / bs:15.2f} {bl / bs:11.2f}   (target ≥ 0.9)")
    lp = statistics.median(l_plain)
    print(f"{'pre-training loader, samples/s':34} {ll:10.1f} {ls:15.1f} {ls / ll:11.2f}   (target ≥ 0.8)")
    print(f"{'  the same without prefetch':34} {'':10} {lp:15.1f} {lp / ll:11.2f}   prefetch ÷ none: {ls / lp:.2f}")
    if not a.loader_only:
        print("build runs: local " + ", ".join(f"{t:.2f}" for t in t_local) + " s; s3 " +
              ", ".join(f"{t:.2f}" for t in t_s3) + " s")


if __name__ == "__main__":
    main()
