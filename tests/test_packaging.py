"""The installed layout: every package folder is listed, nothing generic lands on sys.path."""
from __future__ import annotations

import importlib
import importlib.util
import subprocess
import sys
import tomllib
from pathlib import Path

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


LAYERS = {"manifests": 0, "model": 1, "datagen": 2, "pipelines": 3}  # an import may only point down (or level)


def _modules() -> dict[str, Path]:
    mods = {}
    for top in LAYERS:
        for p in (REPO / top).rglob("*.py"):
            parts = list(p.relative_to(REPO).with_suffix("").parts)
            mods[".".join(["dcorr", *(parts[:-1] if parts[-1] == "__init__" else parts)])] = p
    return mods


def _imported(m: str, node, pkg: bool) -> list[str]:
    """The dotted names an import statement of module `m` may refer to."""
    import ast

    if isinstance(node, ast.Import):
        return [a.name for a in node.names]
    if not isinstance(node, ast.ImportFrom):
        return []
    base = node.module
    if node.level:
        parts = m.split(".") if pkg else m.split(".")[:-1]
        parts = parts[:len(parts) - node.level + 1]
        base = ".".join(parts + ([node.module] if node.module else []))
    return [base, *(f"{base}.{a.name}" for a in node.names)]


def _import_graph() -> dict[str, set[str]]:
    """dcorr module → the dcorr modules it imports (top-level and inside functions; not the
    `if TYPE_CHECKING:` blocks, which never run)."""
    import ast

    mods = _modules()
    graph = {m: set() for m in mods}
    for m, p in mods.items():
        tree = ast.parse(p.read_text())
        skip = {id(n) for node in ast.walk(tree) if isinstance(node, ast.If) and
                getattr(node.test, "id", "") == "TYPE_CHECKING" for n in ast.walk(node)}
        for node in (n for n in ast.walk(tree) if id(n) not in skip):
            for t in _imported(m, node, p.name == "__init__.py"):
                while t and t not in mods:
                    t = t.rsplit(".", 1)[0] if "." in t else ""
                if t and t != m:
                    graph[m].add(t)
    return graph


def test_no_import_circles_and_layers_point_one_way():
    """manifests ← model ← datagen ← pipelines: no module imports a higher layer, and no two modules
    import each other, directly or around a loop (function-level imports count)."""
    graph = _import_graph()
    layer = lambda m: LAYERS[m.split(".")[1]]  # noqa: E731
    up = sorted(f"{a} → {b}" for a, bs in graph.items() for b in bs if layer(b) > layer(a))
    assert not up, up
    state: dict[str, int] = {}

    def visit(v, path):
        state[v] = 1
        for w in sorted(graph[v]):
            if state.get(w) == 1:
                raise AssertionError("import circle: " + " → ".join(path[path.index(w):] + [w]))
            if w not in state:
                visit(w, path + [w])
        state[v] = 2

    for v in sorted(graph):
        if v not in state:
            visit(v, [v])


LIGHT = """
import sys
from dcorr.pipelines.cli import app
for args in {commands!r}:
    try:
        app(args, standalone_mode=False)
    except SystemExit:
        pass
heavy = sorted(m for m in ("torch", "cv2", "webdataset", "kornia") if m in sys.modules)
print("HEAVY", heavy)
"""


@pytest.mark.slow
def test_inspection_commands_import_no_torch(tmp_path):
    """--help, stats, verify, select, show (listing), compact and card run without importing torch
    (a command's start-up was ~2.5 s of torch and OpenCV imports), in a process of their own."""
    ds = tmp_path / "ds"
    subprocess.run([sys.executable, "-m", "dcorr.pipelines.cli", "build",
                    "--source", "synthetic:small", "--max-pairs", "2", "--out", str(ds), "--quiet", "--workers", "1"],
                   check=True, capture_output=True)
    commands = [["--help"], ["build", "--help"], ["pretrain", "--help"], ["stats", str(ds), "--json"],
                ["verify", str(ds)], ["select", str(ds), "--select", "count=1"], ["show", str(ds)],
                ["compact", str(ds)]]
    if importlib.util.find_spec("datasets") is not None:
        commands.append(["card", str(ds)])
    p = subprocess.run([sys.executable, "-c", LIGHT.format(commands=commands)], capture_output=True, text=True)
    assert p.returncode == 0, p.stderr[-2000:]
    assert "HEAVY []" in p.stdout, p.stdout[-500:]


@pytest.mark.slow
def test_a_sift_build_imports_no_torch(tmp_path):
    """A SIFT + RANSAC build (every process of it) runs without torch: its import was ~1.3 s of a
    short build's serial part, paid once in the CLI and once per pool worker."""
    code = LIGHT.replace('("torch", "cv2", "webdataset", "kornia")', '("torch", "webdataset", "kornia")')
    args = [["build", "--source", "synthetic:small", "--max-pairs", "2", "--out", str(tmp_path / "ds"), "--quiet",
             "--workers", "1"]]
    p = subprocess.run([sys.executable, "-c", code.format(commands=args)], capture_output=True, text=True)
    assert p.returncode == 0, p.stderr[-2000:]
    assert "HEAVY []" in p.stdout, p.stdout[-500:]
    assert (tmp_path / "ds" / "dataset.json").exists()
