"""Posed image collections: a small JSON file lists the images with intrinsics, poses and optional
depth / disparity maps, plus optional explicit pairs. Importers (datagen/importers.py) write it
for TUM RGB-D, ScanNet exports, calibrated stereo rigs and rectified disparity pairs.

Format `dcorr-posed/1` (paths relative to the JSON file's folder unless absolute):
{
  "format": "dcorr-posed/1",
  "frames": [{"image": "rgb/1.png",
              "K": [[fx,0,cx],[0,fy,cy],[0,0,1]],       # intrinsics of the image (required for GT)
              "dist": [k1,k2,p1,p2,k3],                  # optional OpenCV distortion
              "T_cw": [[...4×4...]],                     # optional world-to-camera pose (x_cam = T_cw x_world)
              "depth": "depth/1.png", "depth_scale": 5000, # optional depth image, units per metre (0 = unknown)
              "depth_K": [[...]],                        # optional intrinsics of a depth map of another size
              "disparity": "disp.png", "disparity_scale": 1, # optional left disparity (rectified pairs, 0 = unknown)
              "H": [[...3×3...]],                        # optional homography reference → this image (planar
                                                         # scenes, HPatches H_1_k; the reference has I)
              "timestamp": 0.0}],
  "pairs": [[0, 1], ...],                                # optional; else the sequential gap rule
  "fps": null
}
A frame whose pose is missing, non-finite or not a rigid transform is read without a pose (its
pairs get no GT, never a wrong one); a depth map that cannot be read or has the wrong size without
depth_K is dropped the same way, and the reason is recorded in the frame's `extra['gt_note']`.
"""
from __future__ import annotations

import json
from functools import lru_cache
from pathlib import Path

import cv2
import numpy as np

from ..frames import make_frame

FORMAT = "dcorr-posed/1"


@lru_cache(maxsize=8)
def load(path: str) -> dict:
    doc = json.loads(Path(path).read_text())
    if doc.get("format") != FORMAT:
        raise ValueError(f"{path}: not a {FORMAT} file (format = {doc.get('format')!r})")
    if not isinstance(doc.get("frames"), list) or not doc["frames"]:
        raise ValueError(f"{path}: no frames")
    for i, f in enumerate(doc["frames"]):
        if "image" not in f:
            raise ValueError(f"{path}: frame {i} has no 'image'")
    n = len(doc["frames"])
    for p in doc.get("pairs") or []:
        if len(p) != 2 or not all(isinstance(k, int) and 0 <= k < n for k in p) or p[0] == p[1]:
            raise ValueError(f"{path}: bad pair {p} (indices into frames, 0 … {n - 1})")
    return doc


def probe(path: str) -> dict:
    doc = load(path)
    pairs = [tuple(sorted(p)) for p in doc.get("pairs") or []]
    return {"n_frames": len(doc["frames"]), "fps": doc.get("fps"), "pairs": pairs or None}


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


def _map(base: Path, f: dict, key: str, scale_key: str, default_scale: float, size) -> tuple[np.ndarray | None, str | None]:
    if not f.get(key):
        return None, None
    img = cv2.imread(_resolve(base, f[key]), cv2.IMREAD_UNCHANGED)
    if img is None:
        return None, f"{key} unreadable: {f[key]}"
    if img.ndim == 3:
        img = img[..., 0]
    v = img.astype(np.float32) / float(f.get(scale_key, default_scale))
    v[img == 0] = np.nan
    if key == "depth" and f.get("depth_K") is None and (v.shape[1], v.shape[0]) != tuple(size):
        return None, f"depth size {v.shape[1]}×{v.shape[0]} ≠ image {size[0]}×{size[1]} and no depth_K"
    if key == "disparity" and (v.shape[1], v.shape[0]) != tuple(size):
        return None, f"disparity size {v.shape[1]}×{v.shape[0]} ≠ image {size[0]}×{size[1]}"
    return v, None


def read(path: str, indices: list[int], long_side: int | None):
    doc = load(path)
    base = Path(path).resolve().parent
    for i in sorted(set(indices)):
        f = doc["frames"][i]
        img = cv2.imread(_resolve(base, f["image"]), cv2.IMREAD_COLOR)
        if img is None:
            yield i, f"unreadable image: {f['image']}"
            continue
        img = cv2.cvtColor(img, cv2.COLOR_BGR2RGB)
        size = (img.shape[1], img.shape[0])
        notes = []
        K = np.asarray(f["K"], np.float64) if f.get("K") is not None else None
        if K is not None and (K.shape != (3, 3) or not np.all(np.isfinite(K)) or K[0, 0] <= 0 or K[1, 1] <= 0):
            K, _ = None, notes.append("K invalid")
        T, why = check_pose(f.get("T_cw"))
        if why and f.get("T_cw") is not None:
            notes.append(why)
        depth, why_d = _map(base, f, "depth", "depth_scale", 1.0, size)
        disp, why_p = _map(base, f, "disparity", "disparity_scale", 1.0, size)
        notes += [w for w in (why_d, why_p) if w]
        fr = make_frame(i, img, long_side, name=_resolve(base, f["image"]), timestamp=f.get("timestamp"), K=K, pose=T,
                        depth=depth, disparity=disp,
                        depth_K=np.asarray(f["depth_K"], np.float64) if f.get("depth_K") is not None and depth is not None else None,
                        dist=np.asarray(f["dist"], np.float64) if f.get("dist") is not None else None)
        if f.get("H") is not None:
            H = np.asarray(f["H"], np.float64)
            if H.shape == (3, 3) and np.all(np.isfinite(H)) and abs(np.linalg.det(H)) > 1e-12:
                fr.extra["H"] = H
            else:
                notes.append("H not a finite invertible 3×3 matrix")
        if notes:
            fr.extra["gt_note"] = "; ".join(notes)
        yield i, fr
