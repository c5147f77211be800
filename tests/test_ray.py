"""`dcorr build --executor ray` on a real local Ray cluster (no mocks): the same bytes as the local
pool, a killed worker retried, a killed driver resumed, and a build half local, half Ray."""
from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from helpers import dcorr, manifest

pytestmark = pytest.mark.ray
ray = pytest.importorskip("ray", reason="Ray is an optional extra: pip install '.[ray]'")
EXE = str(Path(sys.executable).with_name("dcorr"))
ARGS = ["--source", "synthetic:default", "--max-pairs", "12", "--unit-pairs", "2", "--quiet", "--workers", "2"]


def shards(root: Path) -> dict[str, bytes]:
    return {p.name: p.read_bytes() for p in sorted((root / "shards").glob("*.tar"))}


def rows(root: Path) -> list[dict]:
    return sorted(manifest(root), key=lambda r: r["pair_key"])


@pytest.fixture(scope="module")
def reference(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("ray") / "local"
    dcorr("build", "--out", str(out), *ARGS)
    return out


def test_ray_gives_the_local_bytes_and_manifests(reference, tmp_path):
    out = tmp_path / "ray"
    dcorr("build", "--out", str(out), *ARGS, "--executor", "ray")
    assert shards(out) == shards(reference) and len(shards(out)) == 6
    assert rows(out) == rows(reference)
    assert dcorr("verify", str(out)).returncode == 0 and not (out / ".tmp").exists()


def _wait_for(path: Path, pattern: str, n: int, timeout: float = 120) -> list[Path]:
    deadline = time.time() + timeout
    while time.time() < deadline:
        hits = sorted(path.glob(pattern))
        if len(hits) >= n:
            return hits
        time.sleep(0.05)
    raise AssertionError(f"no {pattern} in {path} after {timeout} s")


def test_a_killed_worker_is_retried_and_the_bytes_are_unchanged(reference, tmp_path):
    pids = tmp_path / "pids"
    pids.mkdir()
    out = tmp_path / "ray"
    env = {**os.environ, "DCORR_RAY_PID_DIR": str(pids)}
    p = subprocess.Popen([EXE, "build", "--out", str(out), *ARGS, "--executor", "ray"], env=env,
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    first = _wait_for(pids, "*.pid", 1)[0]
    victim = int(first.read_text())
    os.kill(victim, signal.SIGKILL)  # mid-unit: the task wrote its PID when it started
    _, err = p.communicate(timeout=300)
    assert p.returncode == 0, err[-2000:]
    assert shards(out) == shards(reference) and rows(out) == rows(reference)
    assert not (out / ".tmp").exists()
    assert first.read_text() != str(victim)  # the unit ran again (Ray's retry wrote its new PID)


def test_a_killed_driver_resumes_to_the_same_keys(reference, tmp_path):
    out = tmp_path / "ray"
    p = subprocess.Popen([EXE, "build", "--out", str(out), *ARGS, "--executor", "ray"], start_new_session=True,
                         stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    _wait_for(out / "manifests", "*.parquet", 1, timeout=180)
    os.killpg(p.pid, signal.SIGKILL)  # the driver and the local cluster it started
    p.wait()
    dcorr("build", "--out", str(out), *ARGS, "--executor", "ray")
    assert [r["pair_key"] for r in rows(out)] == [r["pair_key"] for r in rows(reference)]
    assert shards(out) == shards(reference)


def test_half_local_half_ray_equals_local(reference, tmp_path):
    out = tmp_path / "mixed"
    p = subprocess.Popen([EXE, "build", "--out", str(out), *ARGS[:-2], "--workers", "1"], start_new_session=True,
                         stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    _wait_for(out / "manifests", "*.parquet", 2, timeout=180)
    os.killpg(p.pid, signal.SIGKILL)
    p.wait()
    done = len(list((out / "manifests").glob("*.parquet")))
    assert 2 <= done < 6
    dcorr("build", "--out", str(out), *ARGS, "--executor", "ray")
    assert shards(out) == shards(reference) and rows(out) == rows(reference)
