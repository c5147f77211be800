"""--out safety: dcorr never writes into or around its inputs, never into a folder (or bucket
prefix) it did not make, and never through a symlink. (--overwrite itself happens in build.main,
under the build lock, and removes only dcorr's own members; what a resumed build must match is in
resume.py.)"""
from __future__ import annotations

from pathlib import Path

from dcorr.datagen.sources import SourceSpec
from dcorr.manifests.layout import LOCK, OWN, Layout

from .conf import BuildError


def _local_sources(specs: list[SourceSpec], given: tuple[str, ...] = ()) -> list[Path]:
    """Every local path a build reads: the --source arguments themselves (a folder, not only its
    videos) and what they expanded to."""
    from dcorr.datagen.sources import inputs

    paths = [Path(g).resolve() for g in given if Path(g).exists()]
    for s in specs:
        paths += [Path(p).resolve() for p in inputs(s)]
    return paths


def _listed(names: list[str]) -> str:
    return ", ".join(names[:5]) + (" …" if len(names) > 5 else "")


def prepare_out(out: str, specs: list[SourceSpec], overwrite: bool, given: tuple[str, ...] = ()) -> None:
    """Refuse an --out that would mix with or destroy user data (overlapping a source, a foreign
    folder or prefix, a planted symlink); create it and check it is writable. --overwrite itself
    happens later, under the build lock."""
    lay = Layout(out)
    if not lay.remote:
        _local_checks(lay, out, specs, given)
    foreign = lay.foreign()
    if foreign and not lay.is_dataset():
        raise BuildError(f"--out {out} is not empty and not a dcorr dataset (holds {_listed(foreign)}); use an empty "
                         "or new folder")
    if foreign and overwrite:
        raise BuildError(f"--overwrite: {out} holds files dcorr did not write ({_listed(foreign)}); remove them "
                         "yourself or use a new --out")
    lay.check_own_entries()
    if lay.remote:  # the write test of a bucket: a small object of this build's own (racers never share one)
        import uuid

        probe = f"{LOCK}.probe-{uuid.uuid4().hex[:12]}"
        lay.store.write_bytes(probe, b"dcorr")
        if lay.store.read_bytes(probe) != b"dcorr":
            raise BuildError(f"--out {out}: an object written there does not read back")
        lay.store.remove(probe)
        return
    try:
        lay.root.mkdir(parents=True, exist_ok=True)
        if not lay.lock.exists():
            lay.lock.touch()  # the lock file doubles as the write test
    except OSError as e:
        raise BuildError(f"--out {out}: cannot write there ({e.strerror or e})") from None


def _local_checks(lay: Layout, out: str, specs, given) -> None:
    target = lay.root.resolve()
    for src in _local_sources(specs, given):
        if target == src or src.is_relative_to(target) or target.is_relative_to(src):
            raise BuildError(f"--out {out} overlaps the source {src}: dcorr never writes into or around its inputs")
    if lay.root.exists() and not lay.root.is_dir():
        raise BuildError(f"--out {out} exists and is not a folder")
    if lay.root.is_symlink():
        raise BuildError(f"--out {out} is a symlink: give the folder itself")
    from dcorr.manifests.layout import is_run

    run = next((p for p in (target, *target.parents) if is_run(p)), None)
    if run is not None:
        raise BuildError(f"--out {out} is inside the training run folder {run}: datasets and runs stay apart")


def remove_own(out: str) -> None:
    """--overwrite, under the lock: dcorr's own members only (OWN), the lock kept."""
    lay = Layout(out)
    for name in sorted(OWN - {LOCK}):
        if lay.store.exists(name):
            if lay.remote and lay.store.isdir(name):
                lay.store.fs.rm(lay.store.path(name).split("://", 1)[1], recursive=True)
            else:
                lay.store.remove(name)
