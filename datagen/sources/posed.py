"""Posed image collections: a small JSON file lists the images with intrinsics, poses and optional
depth / disparity maps, plus optional explicit pairs. Importers (datagen/importers/) write it for
TUM RGB-D, ScanNet exports, MegaDepth, COLMAP models, calibrated stereo rigs and rectified
disparity pairs; it is also the one door for any other layout (README: a worked example).

Format `dcorr-posed/1` (paths relative to the JSON file's folder unless absolute; local paths only):
{
  "format": "dcorr-posed/1",
  "frames": [{"image": "rgb/1.png",
              "K": [[fx,0,cx],[0,fy,cy],[0,0,1]],       # intrinsics of the image (required for GT)
              "dist": [k1,k2,p1,p2,k3],                  # optional OpenCV distortion (4, 5, 8, 12 or 14)
              "T_cw": [[...4×4...]],                     # optional world-to-camera pose (x_cam = T_cw x_world)
              "depth": "depth/1.png", "depth_scale": 5000, # optional depth image, units per metre (0 = unknown);
                                                         # or an .h5 file with dataset `depth` (MegaDepth)
              "depth_K": [[...]],                        # optional intrinsics of a depth map of another size
              "disparity": "disp.png", "disparity_scale": 1, # optional left disparity (rectified pairs, 0 = unknown)
              "H": [[...3×3...]],                        # optional homography reference → this image (planar
                                                         # scenes, HPatches H_1_k; the reference has I)
              "timestamp": 0.0}],
  "pairs": [[0, 1], ...],                                # optional; else the sequential gap rule
  "overlap": [0.42, ...],                                # optional, one per pair (COLMAP / MegaDepth covisibility)
  "fps": null
}
The whole file is validated when the build plans it: a field of the wrong type or shape makes this
source one recorded skip (status error, the file and the field named), and the other sources build.
A frame whose pose is non-finite or not a rigid transform is read without a pose (its pairs get no
GT, never a wrong one); a depth map that cannot be read or has the wrong size without depth_K is
dropped the same way, and the reason is recorded in the frame's `extra['gt_note']`.
"""
from __future__ import annotations

import numbers
from functools import lru_cache
from pathlib import Path

import cv2
import numpy as np

from dcorr.manifests.errors import DcorrError
from dcorr.manifests.store import parse_json

from ..frames import make_frame

FORMAT = "dcorr-posed/1"
DIST_LENGTHS = (4, 5, 8, 12, 14)  # what OpenCV's undistortPoints accepts
PATH_FIELDS = ("image", "depth", "disparity")


class PosedError(DcorrError):
    """A posed JSON that breaks the format; the message names the file, the frame and the field."""


def _is_num(v) -> bool:
    return isinstance(v, numbers.Real) and not isinstance(v, bool)


def _matrix(v, shape: tuple[int, int]) -> bool:
    return (isinstance(v, list) and len(v) == shape[0] and
            all(isinstance(r, list) and len(r) == shape[1] and all(_is_num(x) for x in r) for r in v))


def _check_paths(f: dict, where: str) -> None:
    from dcorr.manifests.reader import local_path

    if not isinstance(f.get("image"), str):
        raise PosedError(f"{where}: 'image' must be a file path")
    for k in PATH_FIELDS:
        if f.get(k) is not None:
            if not isinstance(f[k], str):
                raise PosedError(f"{where}: {k!r} must be a file path, got {f[k]!r:.40}")
            local_path(f[k], where, repr(k))


def _check_numbers(f: dict, where: str) -> None:
    for k, shape in (("K", (3, 3)), ("depth_K", (3, 3)), ("T_cw", (4, 4)), ("H", (3, 3))):
        if f.get(k) is not None and not _matrix(f[k], shape):
            raise PosedError(f"{where}: {k!r} must be a {shape[0]}×{shape[1]} matrix of numbers, got {f[k]!r:.40}")
    d = f.get("dist")
    if d is not None and not (isinstance(d, list) and len(d) in DIST_LENGTHS and all(_is_num(x) for x in d)):
        raise PosedError(f"{where}: 'dist' must be 4, 5, 8, 12 or 14 numbers (OpenCV), got {d!r:.60}")
    for k in ("depth_scale", "disparity_scale"):
        if f.get(k) is not None and not (_is_num(f[k]) and f[k] > 0):
            raise PosedError(f"{where}: {k!r} must be a number > 0, got {f[k]!r:.40}")
    if f.get("timestamp") is not None and not _is_num(f["timestamp"]):
        raise PosedError(f"{where}: 'timestamp' must be a number, got {f['timestamp']!r:.40}")


def _check_frame(f, i: int, path: str) -> None:
    where = f"{path}: frame {i}"
    if not isinstance(f, dict):
        raise PosedError(f"{where} is not an object")
    _check_paths(f, where)
    _check_numbers(f, where)


def _check_pairs(doc: dict, n: int, path: str) -> None:
    pairs = doc.get("pairs")
    if pairs is not None and not isinstance(pairs, list):
        raise PosedError(f"{path}: 'pairs' must be a list of [i, j]")
    for p in pairs or []:
        if not (isinstance(p, list) and len(p) == 2 and all(isinstance(k, int) and not isinstance(k, bool)
                                                            and 0 <= k < n for k in p) and p[0] != p[1]):
            raise PosedError(f"{path}: bad pair {p!r} (indices into frames, 0 … {n - 1})")
    ov = doc.get("overlap")
    if ov is not None and not (isinstance(ov, list) and len(ov) == len(pairs or []) and all(_is_num(v) for v in ov)):
        raise PosedError(f"{path}: 'overlap' must be one number per pair")


def validate(doc, path: str) -> dict:
    if not isinstance(doc, dict) or doc.get("format") != FORMAT:
        got = doc.get("format") if isinstance(doc, dict) else type(doc).__name__
        raise PosedError(f"{path}: not a {FORMAT} file (format = {got!r})")
    if not isinstance(doc.get("frames"), list) or not doc["frames"]:
        raise PosedError(f"{path}: 'frames' must be a non-empty list")
    for i, f in enumerate(doc["frames"]):
        _check_frame(f, i, path)
    _check_pairs(doc, len(doc["frames"]), path)
    if doc.get("fps") is not None and not (_is_num(doc["fps"]) and doc["fps"] > 0):
        raise PosedError(f"{path}: 'fps' must be a number > 0 or null, got {doc['fps']!r:.40}")
    return doc


@lru_cache(maxsize=8)
def load(path: str) -> dict:
    from ..frames import not_regular

    if not_regular(path):
        raise PosedError(f"{path}: {not_regular(path)}")
    try:
        data = Path(path).read_bytes()
    except OSError as e:
        raise PosedError(f"{path}: not readable ({e.strerror or e})") from None
    return validate(parse_json(data, path, PosedError), path)


def probe(path: str) -> dict:
    doc = load(path)
    pairs = [tuple(sorted(p)) for p in doc.get("pairs") or []]
    overlap = dict(zip(pairs, doc["overlap"], strict=False)) if doc.get("overlap") is not None else {}
    return {"n_frames": len(doc["frames"]), "fps": doc.get("fps"), "pairs": pairs or None, "overlap": overlap}


def _resolve(base: Path, p: str) -> str:
    q = Path(p)
    return str(q if q.is_absolute() else base / q)


def check_pose(T) -> tuple[np.ndarray | None, str | None]:
    if T is None:
        return None, "no pose"
    T = np.asarray(T, np.float64)
    if T.shape != (4, 4) or not np.all(np.isfinite(T)):
        return None, "pose not a finite 4×4 matrix"
    R = T[:3, :3]
    if abs(np.linalg.det(R) - 1) > 1e-3 or np.abs(R @ R.T - np.eye(3)).max() > 1e-3:
        return None, "pose rotation not orthonormal (det ≠ 1 or RRᵀ ≠ I)"
    return T, None


def read_map(path: str, max_pixels: int | None = None) -> np.ndarray | str:
    """A depth / disparity map: an image (first channel) or an .h5 file's `depth` dataset; or why
    not (not a regular file, over the pixel limit — checked from the header before decoding —,
    unreadable)."""
    from ..frames import MAX_PIXELS, image_size, not_regular

    limit = max_pixels or MAX_PIXELS
    why = not_regular(path)
    if why:
        return why
    if path.lower().endswith((".h5", ".hdf5")):
        import h5py

        try:
            with h5py.File(path, "r") as h5:
                d = h5["depth"]
                if int(np.prod(d.shape)) > limit:
                    return f"{d.shape} depth exceeds {limit / 1e6:.0f} MP (decompression-bomb guard)"
                return np.asarray(d, np.float32)
        except (OSError, KeyError):
            return "unreadable"
    size = image_size(path)
    if size is None:
        return "unreadable"
    if size[0] * size[1] > limit:
        return f"{size[0]}×{size[1]} exceeds {limit / 1e6:.0f} MP (decompression-bomb guard)"
    img = cv2.imread(path, cv2.IMREAD_UNCHANGED)
    if img is None:
        return "unreadable"
    return img[..., 0] if img.ndim == 3 else img


def _map(base: Path, f: dict, key: str, scale_key: str, size, max_pixels=None) -> tuple[np.ndarray | None, str | None]:
    if not f.get(key):
        return None, None
    img = read_map(_resolve(base, f[key]), max_pixels)
    if isinstance(img, str):
        return None, f"{key} {img}: {f[key]}"
    v = img.astype(np.float32) / float(f.get(scale_key) or 1.0)
    v[img == 0] = np.nan
    if key == "depth" and f.get("depth_K") is None and (v.shape[1], v.shape[0]) != tuple(size):
        return None, f"depth size {v.shape[1]}×{v.shape[0]} ≠ image {size[0]}×{size[1]} and no depth_K"
    if key == "disparity" and (v.shape[1], v.shape[0]) != tuple(size):
        return None, f"disparity size {v.shape[1]}×{v.shape[0]} ≠ image {size[0]}×{size[1]}"
    return v, None


def _intrinsics(f: dict, notes: list[str]) -> np.ndarray | None:
    K = np.asarray(f["K"], np.float64) if f.get("K") is not None else None
    if K is not None and (not np.all(np.isfinite(K)) or K[0, 0] <= 0 or K[1, 1] <= 0):
        notes.append("K invalid")
        return None
    return K


def _homography(f: dict, notes: list[str]) -> np.ndarray | None:
    if f.get("H") is None:
        return None
    H = np.asarray(f["H"], np.float64)
    if np.all(np.isfinite(H)) and abs(np.linalg.det(H)) > 1e-12:
        return H
    notes.append("H not a finite invertible 3×3 matrix")
    return None


def read_frame(path: str, i: int, long_side: int | None, max_pixels: int | None = None):
    """Frame i of a posed JSON, or an error string."""
    from ..frames import load_image

    doc = load(path)
    base = Path(path).resolve().parent
    f = doc["frames"][i]
    got = load_image(_resolve(base, f["image"]), max_pixels, long_side)
    if isinstance(got, str):
        return got
    img, size = got
    notes: list[str] = []
    K = _intrinsics(f, notes)
    T, why = check_pose(f.get("T_cw"))
    if why and f.get("T_cw") is not None:
        notes.append(why)
    depth, why_d = _map(base, f, "depth", "depth_scale", size, max_pixels)
    disp, why_p = _map(base, f, "disparity", "disparity_scale", size, max_pixels)
    if why_d:  # say what the pair's labels become without it
        notes.append(f"{why_d} (depth not used: labels from the pose only, epipolar)")
    if why_p:
        notes.append(f"{why_p} (disparity not used)")
    fr = make_frame(i, img, long_side, orig_size=size, name=_resolve(base, f["image"]), timestamp=f.get("timestamp"),
                    K=K, pose=T,
                    depth=depth, disparity=disp,
                    depth_K=np.asarray(f["depth_K"],
                                       np.float64) if f.get("depth_K") is not None and depth is not None else None,
                    dist=np.asarray(f["dist"], np.float64) if f.get("dist") is not None else None)
    H = _homography(f, notes)
    if H is not None:
        fr.extra["H"] = H
    if notes:
        fr.extra["gt_note"] = "; ".join(notes)
    return fr


def read(path: str, indices: list[int], long_side: int | None, max_pixels: int | None = None):
    for i in sorted(set(indices)):
        yield i, read_frame(path, i, long_side, max_pixels)


# --- the source-kind interface (registry in sources/__init__.py) ---------------------------------

def plan(spec) -> dict:
    return probe(spec.path)


def frames(spec, indices: list[int], long_side: int | None, seed: int, max_pixels: int | None = None):
    return read(spec.path, indices, long_side, max_pixels)


def inputs(spec) -> list[str]:
    """The JSON and every image, depth and disparity map it names: a resume compares their sizes and
    mtimes (a changed image or depth map changes the labels under the old keys), and --out may not
    overlap any of them. A JSON that does not validate: itself only (the build records the skip)."""
    try:
        doc = load(spec.path)
    except DcorrError:
        return [spec.path]
    base = Path(spec.path).resolve().parent
    return [spec.path, *(_resolve(base, f[k]) for f in doc["frames"] for k in PATH_FIELDS if f.get(k))]


def image(meta: dict, side: int):
    """Frame `side` of a sample re-read from its image file (RGB), or None (as for image folders)."""
    from .images import image as from_file

    return from_file(meta, side)


def geometry(spec, indices: list[int], seed: int) -> dict:
    """Plan-time views (K, pose, depth) for --pairs overlap; None where a frame lacks them."""
    from ..overlap import view_of_frame

    return {i: (None if isinstance(f, str) else view_of_frame(f)) for i, f in read(spec.path, indices, None)}
