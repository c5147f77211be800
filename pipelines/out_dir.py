"""--out safety: dcorr never writes into or around its inputs, never into a folder it did not make,
and a resumed build must be the same build. (--overwrite itself happens in build.main, under the
build lock, and removes only dcorr's own members.)"""
from __future__ import annotations

import json
from pathlib import Path

from dcorr.datagen.sources import SourceSpec
from dcorr.manifests.layout import Layout


def _error(msg: str):
    from .build import BuildError

    return BuildError(msg)


def check_config(out: Path, conf) -> None:
    meta = Layout(out).dataset_json
    if meta.exists():
        try:
            old = json.loads(meta.read_text()).get("config")
        except (ValueError, AttributeError):
            raise _error(f"{meta}: not a readable dataset.json; use a new --out") from None
        if old != json.loads(json.dumps(conf.to_json())):
            raise _error(f"{out} holds a dataset built with a different config; use a new --out or --overwrite")


def _local_sources(specs: list[SourceSpec], given: tuple[str, ...] = ()) -> list[Path]:
    """Every local path a build reads: the --source arguments themselves (a folder, not only its
    videos) and what they expanded to."""
    paths = [Path(g).resolve() for g in given if Path(g).exists()]
    for s in specs:
        if s.kind in ("video", "images", "posed", "colmap", "invalid"):
            paths.append(Path(s.path).resolve())
            paths += [Path(f).resolve() for f in s.files if s.kind == "colmap"]
    return paths


def prepare_out(out: Path, specs: list[SourceSpec], overwrite: bool, given: tuple[str, ...] = ()) -> None:
    """Refuse an --out that would mix with or destroy user data (overlapping a source, a foreign
    folder); create it. --overwrite itself happens later, under the build lock."""
    target = out.resolve()
    for src in _local_sources(specs, given):
        if target == src or src.is_relative_to(target) or target.is_relative_to(src):
            raise _error(f"--out {out} overlaps the source {src}: dcorr never writes into or around its inputs")
    if out.exists() and not out.is_dir():
        raise _error(f"--out {out} exists and is not a folder")
    lay = Layout(out)
    foreign = lay.foreign() if out.is_dir() else []
    listed = ", ".join(foreign[:5]) + (" …" if len(foreign) > 5 else "")
    if foreign and not lay.is_dataset() and not lay.manifests.is_dir():
        raise _error(f"--out {out} is not empty and not a dcorr dataset (holds {listed}); use an empty or new folder")
    if foreign and overwrite:
        raise _error(f"--overwrite: {out} holds files dcorr did not write ({listed}); remove them yourself or "
                     "use a new --out")
    try:
        out.mkdir(parents=True, exist_ok=True)
        lay.lock.touch()  # the lock file doubles as the write test
    except OSError as e:
        raise _error(f"--out {out}: cannot write there ({e.strerror or e})") from None
