"""Sources: where frames come from. `discover` turns CLI strings into source specs; `open_source` reads them.

A source spec is small and picklable (it travels to worker processes); the heavy state (decoders,
renderers) is opened inside the worker.
"""
from __future__ import annotations

import glob
from dataclasses import dataclass
from pathlib import Path

from . import images, posed, synthetic, video

VIDEO_EXTS = {".mp4", ".avi", ".mov", ".mkv", ".webm", ".m4v", ".mpg", ".mpeg", ".wmv", ".flv"}
IMAGE_EXTS = {".jpg", ".jpeg", ".png", ".bmp", ".tif", ".tiff", ".webp", ".ppm", ".pgm"}


@dataclass(frozen=True)
class SourceSpec:
    """kind: 'video' | 'images' | 'posed' | 'colmap' | 'synthetic' | 'invalid'; path: file, folder or
    scene name. colmap: path = sparse model folder, files = (images folder,)."""

    kind: str
    path: str
    files: tuple[str, ...] = ()  # image folder: the ordered file list
    error: str = ""  # kind == 'invalid': why
    status: str = ""  # kind == 'invalid': the manifest status to record (default no_media)


class SourceError(ValueError):
    """A --source string that names nothing usable (missing path, unknown scheme)."""


def _media_in_folder(folder: Path) -> tuple[list[Path], list[Path]]:
    entries = sorted(p for p in folder.iterdir() if p.is_file() and not p.name.startswith("."))  # regular files only
    vids = [p for p in entries if p.suffix.lower() in VIDEO_EXTS]
    imgs = [p for p in entries if p.suffix.lower() in IMAGE_EXTS]
    return vids, imgs


def _synthetic(s: str) -> list[SourceSpec]:
    name = s.split(":", 1)[1] or "default"
    try:
        synthetic.parse_name(name)
    except ValueError as e:
        raise SourceError(str(e)) from None
    return [SourceSpec("synthetic", name)]


def _glob(s: str) -> list[SourceSpec]:
    paths = [Path(m) for m in sorted(glob.glob(s))]
    if not paths:
        raise SourceError(f"--source {s!r}: the glob matches nothing")
    specs = []
    for p in paths:
        if p.is_dir():
            specs.extend(_folder_specs(p))
        elif p.suffix.lower() not in IMAGE_EXTS:
            specs.append(_file_spec(p))
    imgs = [p for p in paths if p.is_file() and p.suffix.lower() in IMAGE_EXTS]
    return specs + ([SourceSpec("images", s, tuple(str(p) for p in imgs))] if imgs else [])


def _colmap(s: str) -> list[SourceSpec]:
    model, _, imgs = s.split(":", 1)[1].partition("@")
    if not Path(model).is_dir():
        raise SourceError(f"--source {s!r}: no COLMAP model folder {model!r}")
    parent = Path(model).parent
    imgs = imgs or str(parent.parent / "images" if parent.name == "sparse" else parent / "images")
    return [SourceSpec("colmap", model, (imgs,))]


def _path(s: str) -> list[SourceSpec]:
    p = Path(s)
    if not p.exists():
        raise SourceError(f"--source {s!r}: no such file or folder")
    return _folder_specs(p) if p.is_dir() else [_file_spec(p)]


def discover(sources: list[str]) -> list[SourceSpec]:
    """Expand --source strings into specs, in a deterministic order.

    A video file → one source; a folder → one source per video in it plus one ordered image
    sequence of its images; a glob → each match as above; `synthetic:NAME[@SCENE]` → a rendered
    scene; `colmap:MODEL[@IMAGES]` → a COLMAP model. A folder with no media yields an 'invalid' spec
    (recorded as a skip, the build goes on); a path that does not exist raises SourceError (a user
    typo deserves a clear stop).
    """
    specs: list[SourceSpec] = []
    for s in sources:
        if s.startswith("synthetic:"):
            specs += _synthetic(s)
        elif any(ch in s for ch in "*?["):
            specs += _glob(s)
        elif s.startswith("colmap:"):
            specs += _colmap(s)
        else:
            specs += _path(s)
    return specs


def _file_spec(p: Path) -> SourceSpec:
    """A single file: posed JSON or video. A FIFO, socket or device is never opened (a FIFO named
    .mp4 would block the decoder forever): it becomes a recorded skip."""
    if not p.is_file():
        return SourceSpec("invalid", str(p), error=f"{p} is not a regular file (a FIFO, socket or device)",
                          status="error")
    return SourceSpec("posed" if p.suffix.lower() == ".json" else "video", str(p))


def _folder_specs(p: Path) -> list[SourceSpec]:
    vids, imgs = _media_in_folder(p)
    out = [SourceSpec("video", str(v)) for v in vids]
    if imgs:
        out.append(SourceSpec("images", str(p), tuple(str(i) for i in imgs)))
    if not out:
        out.append(SourceSpec("invalid", str(p), error=f"no video or image files in folder {p}"))
    return out


def source_id(index: int, spec: SourceSpec) -> str:
    """A short, dot-free, filesystem-safe id: s003-visp_cube."""
    from dcorr.manifests.layout import source_id as make

    return make(index, Path(spec.path).stem if spec.kind != "synthetic" else f"synthetic-{spec.path}")


def probe(spec: SourceSpec) -> dict:
    """Cheap facts needed to plan pairs: n_frames, fps. Raises on an unreadable source."""
    if spec.kind == "video":
        return video.probe(spec.path)
    if spec.kind == "images":
        return {"n_frames": len(spec.files), "fps": None}
    if spec.kind == "synthetic":
        return synthetic.probe(spec.path)
    if spec.kind == "posed":
        return posed.probe(spec.path)
    raise ValueError(spec.error or f"invalid source {spec.path}")


def read_frames(spec: SourceSpec, indices: list[int], long_side: int | None, seed: int, max_pixels: int | None = None):
    """Yield (index, Frame | error string) for the sorted `indices`, streaming."""
    if spec.kind == "video":
        yield from video.read(spec.path, indices, long_side)
    elif spec.kind == "images":
        yield from images.read(spec.files, indices, long_side, max_pixels)
    elif spec.kind == "synthetic":
        yield from synthetic.read(spec.path, indices, long_side, seed)
    elif spec.kind == "posed":
        yield from posed.read(spec.path, indices, long_side, max_pixels)
    else:
        for i in indices:
            yield i, spec.error


def views(spec: SourceSpec, indices: list[int], seed: int) -> dict:
    """Plan-time geometry of frames (overlap.View: K, pose, depth) for `--pairs overlap`; frames
    without K, pose or depth map to None. Only synthetic and posed sources can have it."""
    from ..overlap import View, map_lookup, view_of_frame

    if spec.kind == "synthetic":
        sc = synthetic.scene(spec.path)
        out = {}
        for i in sorted(set(indices)):
            T = synthetic.pose(sc, i, seed)
            depth = synthetic.render(sc, T, seed, i)[1]
            out[i] = View(synthetic.intrinsics(sc), T, (sc.width, sc.height), lambda px, d=depth: map_lookup(d, px))
        return out
    if spec.kind == "posed":
        return {i: (None if isinstance(f, str) else view_of_frame(f)) for i, f in posed.read(spec.path, indices, None)}
    from ..pairs import PairError

    raise PairError(f"--pairs overlap needs poses and depth (posed JSON with depth, synthetic, COLMAP / MegaDepth "
                     f"imports); {spec.kind} source {spec.path} has none")


__all__ = ["SourceSpec", "SourceError", "discover", "source_id", "probe", "read_frames", "views"]
