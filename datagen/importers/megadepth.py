"""MegaDepth scenes → `dcorr-posed/1` with K, T_cw and depth per image, and overlap pairs.

Layout read (the D2-Net / LoFTR preprocessing of MegaDepth):
    ROOT/Undistorted_SfM/<scene>/sparse/          COLMAP model (text or binary; PINHOLE cameras),
                                                   or its first sub-folder that holds one
    ROOT/Undistorted_SfM/<scene>/images/          the undistorted images
    ROOT/MegaDepth_v1/<scene>/dense*/depths/<image stem>.h5   depth (h5 dataset `depth`, 0 = unknown),
                                                   or ROOT/Undistorted_SfM/<scene>/depths/<stem>.h5
Pairs are the covisible ones (≥ min_covisible shared 3-D points) whose overlap (shared points over
the larger image's point count) lies in [lo, hi] (MegaDepth training pairs: 0.1–0.7).
"""
from __future__ import annotations

from pathlib import Path

from ..sources.posed import FORMAT
from .colmap import covisibility, model_frames, points_seen, read_model
from .common import ImporterError, rel, write_posed


def _model_dir(sparse: Path) -> Path:
    if any((sparse / f"cameras.{ext}").exists() for ext in ("bin", "txt")):
        return sparse
    for sub in sorted(p for p in sparse.iterdir() if p.is_dir()) if sparse.is_dir() else []:
        if any((sub / f"cameras.{ext}").exists() for ext in ("bin", "txt")):
            return sub
    raise ImporterError(f"{sparse}: no COLMAP model (cameras.bin / cameras.txt)")


def _depth_file(root: Path, scene: str, stem: str) -> Path | None:
    cands = sorted((root / "MegaDepth_v1" / scene).glob(f"dense*/depths/{stem}.h5"))
    cands.append(root / "Undistorted_SfM" / scene / "depths" / f"{stem}.h5")
    return next((c for c in cands if c.is_file()), None)


def megadepth_to_posed(root: Path, scene: str, out: Path, overlap: tuple[float, float] = (0.1, 0.7),
                       min_covisible: int = 50) -> dict:
    root = Path(root)
    sfm = root / "Undistorted_SfM" / scene
    if not sfm.is_dir():
        raise ImporterError(f"{sfm}: no such scene folder (expected ROOT/Undistorted_SfM/<scene>/)")
    rec = read_model(_model_dir(sfm / "sparse"))
    base = Path(out).resolve().parent
    frames, index, skipped = model_frames(rec, sfm / "images", base)
    n_depth = 0
    for iid, k in index.items():
        d = _depth_file(root, scene, Path(rec.image(iid).name).stem)
        if d is not None:
            frames[k]["depth"], frames[k]["depth_scale"] = rel(d, base), 1.0
            n_depth += 1
    lo, hi = overlap
    cov = [(a, b, o) for a, b, o in covisibility(points_seen(rec, index), min_covisible) if lo <= o <= hi]
    write_posed({"format": FORMAT, "frames": frames, "pairs": [[index[a], index[b]] for a, b, _ in cov],
                 "overlap": [round(o, 6) for *_, o in cov], "importer": f"megadepth/{scene}"}, out)
    return {"scene": scene, "frames": len(frames), "with_depth": n_depth, "pairs": len(cov), "skipped": skipped}
