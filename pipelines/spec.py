"""Build options → BuildConf, shared by the CLI flags and `--spec FILE.toml` (so the two are equivalent).

A spec file describes a DiverseCorr-style mixture: defaults in `[build]`, one `[[source]]` table per
part, each with its own `path` (a string or a list), `domain`, `weight` and any build option under its
flag name with `_` for `-`:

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

Relative paths are taken from the spec file's folder.
"""
from __future__ import annotations

import tomllib
from pathlib import Path

from dcorr.datagen.filters import FilterConf
from dcorr.datagen.matchers import MatcherConf
from dcorr.datagen.pairs import PairConf
from dcorr.datagen.worker import UnitConf

from .build import BuildConf, BuildError, Mixture

# option → default (the CLI flags' defaults; `dcorr build --help` documents each)
OPTIONS: dict[str, object] = {
    "matcher": "sift-nn", "device": "auto", "weights": None, "max_side": None, "batch": 8,
    "filter": "ransac", "checkpoint": None, "pruner_th": 1e-4, "seed": 0, "pairs": "sequential",
    "stride": None, "gaps": None, "max_pairs": None, "resize": None, "num_corr": 2000, "ransac_px": 1.0,
    "min_motion": 2.0, "min_matches": 30, "unit_pairs": 128, "shard_maxcount": 1000, "shard_maxsize": 512e6,
    "domain": "", "sfm": False, "min_covisible": 50, "weight": 1.0,
}


def make_conf(sources, **opts) -> BuildConf:
    unknown = set(opts) - set(OPTIONS)
    if unknown:
        raise BuildError(f"unknown build option(s): {', '.join(sorted(unknown))}; known: {', '.join(OPTIONS)}")
    o = {**OPTIONS, **opts}
    gaps = o["gaps"]
    if isinstance(gaps, str):
        try:
            gaps = tuple(int(x) for x in gaps.split(",")) if gaps else None
        except ValueError:
            raise BuildError(f"gaps: expected comma-separated integers, got {gaps!r}") from None
    elif gaps is not None:
        gaps = tuple(int(x) for x in gaps)
    res = lambda p: str(Path(p).resolve()) if p else None  # noqa: E731 - absolute: workers may run elsewhere
    mconf = MatcherConf(name=o["matcher"], num_corr=o["num_corr"], device=o["device"], max_side=o["max_side"],
                        batch=o["batch"], weights=res(o["weights"]))
    fconf = FilterConf(name=o["filter"], threshold_px=o["ransac_px"], checkpoint=res(o["checkpoint"]),
                       pruner_th=o["pruner_th"])
    uconf = UnitConf(mconf, fconf, resize=o["resize"], min_motion_px=o["min_motion"], min_matches=o["min_matches"],
                     seed=o["seed"], shard_maxcount=o["shard_maxcount"], shard_maxsize=o["shard_maxsize"])
    pconf = PairConf(o["pairs"], o["stride"], gaps, o["max_pairs"], o["min_covisible"])
    return BuildConf(tuple(str(s) for s in sources), uconf, pconf, o["unit_pairs"], o["domain"], sfm=o["sfm"],
                     weight=float(o["weight"]))


def load_spec(path: Path, **overrides) -> Mixture:
    """A spec file → Mixture. overrides (e.g. seed from the command line) apply to every part."""
    path = Path(path)
    try:
        doc = tomllib.loads(path.read_text())
    except (OSError, tomllib.TOMLDecodeError) as e:
        raise BuildError(f"{path}: {e}") from None
    base = doc.get("build", {})
    parts = []
    for k, src in enumerate(doc.get("source", [])):
        src = dict(src)
        if "path" not in src:
            raise BuildError(f"{path}: [[source]] #{k + 1} has no path")
        paths = src.pop("path")
        paths = [paths] if isinstance(paths, str) else list(paths)
        paths = [p if ":" in p.split("/")[0] else str((path.parent / p)) for p in paths]  # synthetic:NAME, colmap:…
        parts.append(make_conf(paths, **{**base, **src, **overrides}))
    if not parts:
        raise BuildError(f"{path}: no [[source]] tables")
    return Mixture(tuple(parts))
