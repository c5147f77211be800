"""Ctrl-C and SIGTERM at any moment are one line and exit 130, and a build resumes after them;
an optional executor that is not installed is one line before anything is written."""
from __future__ import annotations

import os
import signal
import subprocess
import sys
import time

import pytest

from helpers import EXE, dcorr, manifest, one_line

pytestmark = pytest.mark.faults


def _as_from_a_terminal() -> None:
    """In the child before exec: SIGINT deliverable, as from a terminal. A test runner started as a
    background job of a non-interactive shell (CI scripts) has SIGINT ignored, every child inherits
    that, and Python then rightly keeps ignoring it: the build finished with exit 0 (CI, SIGINT)."""
    signal.signal(signal.SIGINT, signal.SIG_DFL)


def _start(args) -> subprocess.Popen:
    return subprocess.Popen([EXE, *args], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            start_new_session=True, preexec_fn=_as_from_a_terminal)


def _interrupted_build(out, sig):
    """Start a build, signal it once two units are committed; (args, returncode, stderr)."""
    args = ["build", "--out", str(out), "--max-pairs", "60", "--unit-pairs", "2", "--workers", "2", "--quiet"]
    p = _start(args)
    deadline = time.time() + 120
    while time.time() < deadline and len(list((out / "manifests").glob("*.parquet"))) < 2:
        time.sleep(0.05)
    os.killpg(p.pid, sig)
    _, err = p.communicate(timeout=60)
    return args, p.returncode, err


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_interrupt_is_one_line_and_resumable(tmp_path, sig):
    # A build that finished before the signal took effect (exit 0, every unit committed; seen in CI
    # runs, not reproduced alone) checks nothing: such a try is repeated in a fresh folder.
    for attempt in range(3):
        out = tmp_path / f"o{attempt}"
        args, rc, err = _interrupted_build(out, sig)
        if rc != 0:
            break
        assert len(manifest(out)) == 60, err  # exit 0 only for a finished build
    assert rc == 130, err
    assert err.strip().startswith("error: interrupted: ") and "re-run the same command to resume" in err
    assert "Traceback" not in err and "leaked" not in err and len(err.strip().splitlines()) == 1, err
    dcorr(*args)
    assert len(manifest(out)) == 60 and dcorr("verify", str(out)).returncode == 0


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_interrupt_at_any_moment_is_one_line(tmp_path, sig):
    """Ctrl-C / SIGTERM at start-up moments: during the CLI's imports (was: a traceback, or killed by
    the signal), while the forkserver imports the worker (was: its traceback), while the pool starts
    (was: workers' unpickling tracebacks), during planning (was: a silent exit 130)."""
    for k, delay in enumerate((0.3, 0.7, 1.0, 1.3, 1.7, 2.2, 3.0)):
        out = tmp_path / f"o{k}"
        args = ["build", "--out", str(out), "--max-pairs", "40", "--unit-pairs", "2", "--workers", "2", "--quiet"]
        p = _start(args)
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
