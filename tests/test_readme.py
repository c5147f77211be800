"""The README's tour, run exactly as printed (each `$ …` line of "A tour in ten commands", then the "From
Python" block) in a fresh folder, in the environment the set-up command makes: `dcorr` is the set-up's
`.venv/bin/dcorr` (here: this interpreter's), `.venv/bin/python` this interpreter, `bench/` the
repository's. Every command must succeed; the printed lines it shows must be the kind it prints."""
from __future__ import annotations

import os
import re
import subprocess
import sys
import time
from pathlib import Path

import pytest

from helpers import REPO

pytestmark = pytest.mark.slow


def tour_commands() -> list[str]:
    text = (REPO / "README.md").read_text()
    tour = text.split("## A tour in ten commands", 1)[1].split("\n## ", 1)[0]
    # each line ends in its wall time as a shell comment ("  # 8.4 s", "  # 4 min 23 s")
    return [re.sub(r"\s+#\s[\d. mins]*$", "", ln[2:]).strip() for ln in tour.splitlines() if ln.startswith("$ ")]


def python_block() -> str:
    text = (REPO / "README.md").read_text()
    return re.search(r"## From Python\n\n```python\n(.*?)```", text, re.S).group(1)


def _as_run(cmd: str) -> list[str]:
    import shlex

    bin_ = Path(sys.executable).parent
    args = shlex.split(cmd)
    if args[0] == "dcorr":
        args[0] = str(bin_ / "dcorr")
    elif args[0] == ".venv/bin/python":
        args[0] = sys.executable
    return [str(REPO / a) if a.startswith(("bench/", "examples/")) else a for a in args]


def test_the_tour_runs_as_printed(tmp_path):
    cmds = tour_commands()
    assert len(cmds) >= 10 and cmds[0].startswith("dcorr build")
    env = {**os.environ, "GLOG_minloglevel": "2"}
    for cmd in cmds:
        t0 = time.perf_counter()
        p = subprocess.run(_as_run(cmd), cwd=tmp_path, capture_output=True, text=True, env=env, timeout=1800)
        assert p.returncode == 0, f"$ {cmd}\n{p.stdout[-2000:]}\n{p.stderr[-2000:]}"
        print(f"tour {time.perf_counter() - t0:8.1f} s  $ {cmd}\n{p.stdout[-3000:]}")  # pytest -s: the README's
    assert (tmp_path / "out" / "demo" / "README.md").is_file()
    code = python_block() + "\nprint(len(ds), ds[0]['__key__'])\n"
    p = subprocess.run([sys.executable, "-c", code], cwd=tmp_path, capture_output=True, text=True, env=env, timeout=600)
    assert p.returncode == 0, p.stderr[-2000:]
    n, key = p.stdout.split()[-2:]
    assert int(n) > 0 and key.startswith("s000-synthetic-default-")
