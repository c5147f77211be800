"""Sources: where frames come from. `discover` turns CLI strings into source specs; `open_source` reads them.

A source spec is small and picklable (it travels to worker processes); the heavy state (decoders,
renderers) is opened inside the worker.
"""
from __future__ import annotations

import glob
import re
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


class SourceError(ValueError):
    """A --source string that names nothing usable (missing path, unknown scheme)."""


def _media_in_folder(folder: Path) -> tuple[list[Path], list[Path]]:
    entries = sorted(p for p in folder.iterdir() if p.is_file() and not p.name.startswith("."))
    vids = [p for p in entries if p.suffix.lower() in VIDEO_EXTS]
    imgs = [p for p in entries if p.suffix.lower() in IMAGE_EXTS]
    return vids, imgs


def discover(sources: list[str]) -> list[SourceSpec]:
    """Expand --source strings into specs, in a deterministic order.

    A video file → one source; a folder → one source per video in it plus one ordered image
    sequence of its images; a glob → each match as above; `synthetic:NAME` → a rendered scene.
    A folder with no media yields an 'invalid' spec (recorded as a skip, the build goes on);
    a path that does not exist raises SourceError (a user typo deserves a clear stop).
    """
    specs: list[SourceSpec] = []
    for s in sources:
        if s.startswith("synthetic:"):
            name = s.split(":", 1)[1] or "default"
            if name not in synthetic.SCENES:
                raise SourceError(f"unknown synthetic scene {name!r}; known: {', '.join(sorted(synthetic.SCENES))}")
            specs.append(SourceSpec("synthetic", name))
            continue
        if any(ch in s for ch in "*?["):
            matches = sorted(glob.glob(s))
            if not matches:
                raise SourceError(f"--source {s!r}: the glob matches nothing")
            paths = [Path(m) for m in matches]
            files = [p for p in paths if p.is_file()]
            imgs = [p for p in files if p.suffix.lower() in IMAGE_EXTS]
            for p in paths:
                if p.is_dir():
                    specs.extend(_folder_specs(p))
                elif p.suffix.lower() not in IMAGE_EXTS:
                    specs.append(SourceSpec("video", str(p)))
            if imgs:
                specs.append(SourceSpec("images", s, tuple(str(p) for p in imgs)))
            continue
        if s.startswith("colmap:"):
            model, _, imgs = s.split(":", 1)[1].partition("@")
            if not Path(model).is_dir():
                raise SourceError(f"--source {s!r}: no COLMAP model folder {model!r}")
            imgs = imgs or str(Path(model).parent.parent / "images" if Path(model).parent.name == "sparse"
                               else Path(model).parent / "images")
            specs.append(SourceSpec("colmap", model, (imgs,)))
            continue
        p = Path(s)
        if not p.exists():
            raise SourceError(f"--source {s!r}: no such file or folder")
        if p.is_file() and p.suffix.lower() == ".json":
            specs.append(SourceSpec("posed", str(p)))
            continue
        if p.is_dir():
            specs.extend(_folder_specs(p))
        else:
            specs.append(SourceSpec("video", str(p)))
    return specs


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
    stem = Path(spec.path).stem if spec.kind != "synthetic" else f"synthetic-{spec.path}"
    stem = re.sub(r"[^A-Za-z0-9_-]+", "_", stem)[:40] or "src"
    return f"s{index:03d}-{stem}"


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


def read_frames(spec: SourceSpec, indices: list[int], long_side: int | None, seed: int):
    """Yield (index, Frame | error string) for the sorted `indices`, streaming."""
    if spec.kind == "video":
        yield from video.read(spec.path, indices, long_side)
    elif spec.kind == "images":
        yield from images.read(spec.files, indices, long_side)
    elif spec.kind == "synthetic":
        yield from synthetic.read(spec.path, indices, long_side, seed)
    elif spec.kind == "posed":
        yield from posed.read(spec.path, indices, long_side)
    else:
        for i in indices:
            yield i, spec.error


__all__ = ["SourceSpec", "SourceError", "discover", "source_id", "probe", "read_frames"]
