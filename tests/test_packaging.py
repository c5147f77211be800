"""The installed layout: every package folder is listed, nothing generic lands on sys.path."""
from __future__ import annotations

import importlib
import subprocess
import sys
import tomllib

import pytest

from helpers import REPO


def test_every_package_folder_is_listed():
    conf = tomllib.loads((REPO / "pyproject.toml").read_text())["tool"]["setuptools"]
    listed, dirs = set(conf["packages"]), conf["package-dir"]
    assert listed == set(dirs), "packages and package-dir disagree"
    for top in ("datagen", "pipelines", "model", "manifests"):
        for init in (REPO / top).rglob("__init__.py"):
            rel = init.parent.relative_to(REPO).as_posix()
            name = "dcorr." + rel.replace("/", ".")
            assert name in listed, f"{rel}/ has an __init__.py but {name} is not in pyproject's package list"
            assert dirs[name] == rel


@pytest.mark.parametrize("bare", ["model", "datagen", "pipelines", "manifests"])
def test_bare_names_are_not_importable(bare):
    # a fresh interpreter outside the repo: only what pip installed is visible
    code = f"import importlib.util, sys; sys.exit(0 if importlib.util.find_spec({bare!r}) is None else 1)"
    assert subprocess.run([sys.executable, "-c", code], cwd="/").returncode == 0, f"`import {bare}` works"


def test_namespaced_packages_import():
    for name in ("dcorr.datagen", "dcorr.model", "dcorr.pipelines.cli", "dcorr.manifests"):
        importlib.import_module(name)


def test_module_entry_point_has_every_command():
    """`python -m dcorr.pipelines.cli` (what torchrun runs) registers the same commands as `dcorr`."""
    from dcorr.pipelines.cli import app

    names = {c.name or c.callback.__name__.replace("_", "-") for c in app.registered_commands}
    names |= {g.name for g in app.registered_groups}
    p = subprocess.run([sys.executable, "-m", "dcorr.pipelines.cli", "--help"], capture_output=True, text=True,
                       env={**__import__("os").environ, "COLUMNS": "200"})
    assert p.returncode == 0, p.stderr[-500:]
    listed = {ln.split()[1] for ln in p.stdout.splitlines() if ln.startswith("│ ") and len(ln.split()) > 2}
    assert names <= listed, names - listed
    for name in ("build", "import"):  # and a command's own help through the module path
        cmd = [sys.executable, "-m", "dcorr.pipelines.cli", name, "--help"]
        assert subprocess.run(cmd, capture_output=True).returncode == 0
