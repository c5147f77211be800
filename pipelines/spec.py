"""Build options → BuildConf, shared by the CLI flags and `--spec FILE.toml` (so the two are equivalent).

A spec file describes a DiverseCorr-style mixture: defaults in `[build]`, one `[[source]]` table per
part, each with its own `path` (a string or a non-empty list), `domain`, `weight` and any build
option under its flag name with `_` for `-` (the keys and types of `options.collect(BuildConf)`;
execution options such as workers or device are given on the command line):

    [build]
    matcher = "sift-nn"
    seed = 0

    [[source]]
    path = "videos/indoor/"
    domain = "indoor"
    stride = 5
    gaps = [5, 10, 20]

    [[source]]
    path = ["photos/outdoor/"]
    domain = "outdoor"
    matcher = "sift-ratio"
    pairs = "exhaustive"
    max_pairs = 200
    weight = 2.0

Relative paths are taken from the spec file's folder. Every value is checked against the option's
type and range; a wrong one is one line naming the file, the table and the key. A part with
`optional = true` is left out where one of its paths does not exist (data only some machines have).
"""
from __future__ import annotations

import tomllib
from pathlib import Path

from dcorr.manifests.reader import local_path

from .conf import BuildConf, BuildError, ExecConf, Mixture
from .options import OptionError, check, collect, make

OPTIONS = {o.key: o for o in collect(BuildConf) if o.spec}  # key → Option (type, range, default, help)
EXECUTION = {o.key for o in collect(ExecConf)}
SCHEMES = ("synthetic:", "colmap:")  # source schemes dcorr itself handles (never shell / network)


def make_conf(sources, where: str = "", **opts) -> BuildConf:
    """Flat option values (CLI or spec keys) → a checked BuildConf."""
    unknown = set(opts) - set(OPTIONS)
    if unknown:
        k = sorted(unknown)[0]
        hint = " (an execution option: give it on the command line)" if k in EXECUTION else \
            f"; known: {', '.join(OPTIONS)}"
        raise BuildError(f"{where}unknown build option {k!r}{hint}")
    try:
        values = {k: check(OPTIONS[k], v, where) for k, v in opts.items()}
    except OptionError as e:
        raise BuildError(str(e)) from None
    for k in ("weights", "checkpoint"):  # absolute: workers may run elsewhere
        if values.get(k):
            values[k] = str(Path(local_path(values[k], where.rstrip(": ") or "option", k)).resolve())
    return make(BuildConf, values, sources=tuple(str(s) for s in sources))


def _paths(src: dict, k: int, path: Path) -> list[str]:
    where = f"{path}: [[source]] #{k + 1}"
    if "path" not in src:
        raise BuildError(f"{where} has no path")
    paths = src.pop("path")
    paths = [paths] if isinstance(paths, str) else paths
    if not isinstance(paths, list) or not paths or not all(isinstance(p, str) and p for p in paths):
        raise BuildError(f"{where}: path must be a string or a non-empty list of strings")
    out = []
    for p in paths:
        if not p.startswith(SCHEMES):
            local_path(p, where, "path")
            p = str(path.parent / p)
        out.append(p)
    return out


def load_spec(path: Path, **overrides) -> Mixture:
    """A spec file → Mixture. overrides (e.g. seed from the command line) apply to every part."""
    path = Path(path)
    if not path.is_file():
        raise BuildError(f"{path}: {'not a regular file' if path.exists() else 'no such file'}")
    try:
        doc = tomllib.loads(path.read_text())
    except (OSError, UnicodeDecodeError, tomllib.TOMLDecodeError, RecursionError) as e:
        raise BuildError(f"{path}: not a readable TOML file ({e})") from None
    base, sources = doc.get("build", {}), doc.get("source", [])
    if not isinstance(base, dict):
        raise BuildError(f"{path}: [build] must be a table")
    if not isinstance(sources, list) or not all(isinstance(s, dict) for s in sources):
        raise BuildError(f"{path}: [[source]] must be tables")
    extra = sorted(set(doc) - {"build", "source"})
    if extra:
        raise BuildError(f"{path}: unknown table {extra[0]!r} (only [build] and [[source]])")
    parts = []
    for k, src in enumerate(sources):
        src = dict(src)
        optional = src.pop("optional", False)
        if not isinstance(optional, bool):
            raise BuildError(f"{path}: [[source]] #{k + 1}: optional must be true or false")
        paths = _paths(src, k, path)
        if optional and not all(p.startswith(SCHEMES) or Path(p).exists() for p in paths):
            continue  # a part that fits only where its data is (e.g. ../shared/data): skipped elsewhere
        parts.append(make_conf(paths, f"{path}: [[source]] #{k + 1}: ", **{**base, **src, **overrides}))
    if not parts:
        raise BuildError(f"{path}: no [[source]] tables")
    return Mixture(tuple(parts))
