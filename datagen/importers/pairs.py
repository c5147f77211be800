"""Pair lists with ground truth → `dcorr-posed/1` with explicit pairs: the SuperGlue / LoFTR text
format of ScanNet-1500 and YFCC (`img0 img1 rot0 rot1 K0(9) K1(9) T_0to1(16)`, one pair a line,
T_0to1 mapping camera-0 to camera-1 coordinates) and LoFTR's MegaDepth-1500 scene-info `.npz`.

Each pair becomes two frames of its own (a list may give one image different poses in different
pairs: only relative poses are known), camera 0 at the world origin. As SuperGlue's match_pairs.py
does: `--resize W H` (or a long side) resizes each image (cv2.INTER_AREA) and scales K by the
factors; an EXIF rotation rot ∈ {0, 1, 2, 3} turns the image by rot × 90° (np.rot90) and rotates K
and the pose with it (`rotate_intrinsics`, `rotate_pose_inplane`). Images that need either are
written beside the JSON (OUT_images/, PNG); others are referenced where they are.

Every line is checked before anything is written (one error naming the file and line); the images
and the JSON are written under temporary names and renamed at the end, so a failure leaves nothing
half-written.
"""
from __future__ import annotations

import math
import os
import shutil
from pathlib import Path

import cv2
import numpy as np

from dcorr.manifests.reader import local_path
from dcorr.manifests.values import intrinsics_problem, rotation_problem, translation_problem

from ..frames import load_image
from ..sources.posed import FORMAT
from .common import ImporterError, rel, write_posed

TOKENS = 38  # img0 img1 rot0 rot1 K0(9) K1(9) T_0to1(16)
MARK = ".dcorr-import"  # in OUT_images/: dcorr wrote it, so a later import may replace it


def _numbers(parts: list[str], where: str) -> np.ndarray:
    try:
        v = np.array([float(p) for p in parts], np.float64)
    except ValueError:
        raise ImporterError(f"{where}: expected numbers after the two names and rotations") from None
    if not np.all(np.isfinite(v)):
        raise ImporterError(f"{where}: non-finite number")
    return v


def _check_K(K: np.ndarray, where: str) -> None:
    why = intrinsics_problem(K)
    if why:
        raise ImporterError(f"{where}: {why}")


def _check_T(T: np.ndarray, where: str, name: str = "T_0to1") -> None:
    if not (np.isfinite(T).all() and np.allclose(T[3], [0, 0, 0, 1])) or rotation_problem(T[:3, :3]):
        raise ImporterError(f"{where}: {name} is not a rigid transform (rotation block and last row 0 0 0 1)")


def _check_direction(T: np.ndarray, where: str) -> None:
    why = translation_problem(T[:3, 3])
    if why:
        raise ImporterError(f"{where}: T_0to1's {why} (the benchmark scores a translation direction)")


def _name(name: str, images: Path, where: str, must_exist: bool = False) -> Path:
    """An image name of the list, resolved inside `images` (never outside it); must_exist: a regular
    file there, checked when the list is read (a missing image names its line, not a later build)."""
    local_path(name, where, "image")
    p = (images / name).resolve()
    if images.resolve() not in p.parents:
        raise ImporterError(f"{where}: image {name!r} is outside --images {images}")
    if must_exist and not p.is_file():
        raise ImporterError(f"{where}: image {name!r} is {'not a regular file' if p.exists() else 'missing'} in "
                            f"--images {images}")
    return p


def parse_line(line: str, images: Path, where: str) -> dict:
    """One pair of the text format, checked."""
    parts = line.split()
    if len(parts) != TOKENS:
        raise ImporterError(f"{where}: expected {TOKENS} fields (img0 img1 rot0 rot1 K0(9) K1(9) T_0to1(16)), "
                            f"got {len(parts)}")
    v = _numbers(parts[2:], where)
    rot = v[:2]
    if not all(r in (0, 1, 2, 3) for r in rot):
        raise ImporterError(f"{where}: rotations must be 0, 1, 2 or 3 (× 90°), got {rot.tolist()}")
    K0, K1, T = v[2:11].reshape(3, 3), v[11:20].reshape(3, 3), v[20:36].reshape(4, 4)
    _check_K(K0, where)
    _check_K(K1, where)
    _check_T(T, where)
    _check_direction(T, where)
    return {"images": (_name(parts[0], images, where, True), _name(parts[1], images, where, True)),
            "rot": (int(rot[0]), int(rot[1])), "K": (K0, K1), "T": T}


MAX_LIST_BYTES = 64 << 20  # ScanNet-1500's list is 1 MB; a pair line ~ 600 bytes
MAX_PAIRS = 100_000
MAX_LINE = 8192


def read_pair_list(path: Path, images: Path) -> list[dict]:
    """Every line of the list, checked (one error naming the file and line); at most MAX_PAIRS pairs
    from at most MAX_LIST_BYTES, streamed line by line (a huge list is refused, never read whole)."""
    from dcorr.manifests.store import open_regular

    pairs = []
    with open_regular(str(path), follow=True) as f:
        for k, raw in enumerate(iter(lambda: f.readline(MAX_LINE + 1), b""), start=1):
            if len(raw) > MAX_LINE:
                raise ImporterError(f"{path} line {k}: longer than {MAX_LINE} bytes (a pair line has 38 numbers)")
            if f.tell() > MAX_LIST_BYTES or len(pairs) >= MAX_PAIRS:
                raise ImporterError(f"{path}: more than {MAX_PAIRS} pairs or {MAX_LIST_BYTES >> 20} MiB (the standard "
                                    "lists have 1 500): split it")
            line = raw.decode("utf-8", errors="replace")
            if line.strip() and not line.lstrip().startswith("#"):
                pairs.append(parse_line(line, images, f"{path} line {k}"))
    if not pairs:
        raise ImporterError(f"{path}: no pairs")
    return pairs


def rotate_intrinsics(K: np.ndarray, shape_after: tuple[int, int], rot: int) -> np.ndarray:
    """K of an image turned by rot × 90° counter-clockwise (np.rot90), whose shape after turning is
    (h, w) — SuperGlue's `rotate_intrinsics`."""
    h, w = shape_after[::-1] if rot % 2 else shape_after
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    if rot == 1:
        return np.array([[fy, 0, cy], [0, fx, w - 1 - cx], [0, 0, 1.0]])
    if rot == 2:
        return np.array([[fx, 0, w - 1 - cx], [0, fy, h - 1 - cy], [0, 0, 1.0]])
    return np.array([[fy, 0, h - 1 - cy], [0, fx, cx], [0, 0, 1.0]])


def rotate_pose_inplane(T: np.ndarray, rot: int) -> np.ndarray:
    """The camera turned about its axis with the image: SuperGlue's `rotate_pose_inplane`."""
    r = math.radians((0, 270, 180, 90)[rot])
    Rz = np.eye(4)
    Rz[:2, :2] = [[math.cos(r), -math.sin(r)], [math.sin(r), math.cos(r)]]
    return Rz @ T


def _size(resize, w: int, h: int) -> tuple[int, int]:
    if not resize:
        return w, h
    if len(resize) == 1:
        s = resize[0] / max(w, h)
        return int(round(w * s)), int(round(h * s))
    return int(resize[0]), int(resize[1])


def _frame(img_path: Path, K: np.ndarray, rot: int, resize, dirs: tuple[Path, Path], name: str, base: Path) -> dict:
    """One frame: the image as the protocol sees it (resized, rotated; written to dirs[0], named as it
    will be under dirs[1]) and its K."""
    if not resize and rot == 0:
        return {"image": rel(img_path, base), "K": K.tolist()}
    got = load_image(str(img_path))
    if isinstance(got, str):
        raise ImporterError(got)
    img, (w, h) = got
    nw, nh = _size(resize, w, h)
    if (nw, nh) != (w, h):
        img = cv2.resize(img, (nw, nh), interpolation=cv2.INTER_AREA)
        K = np.diag([nw / w, nh / h, 1.0]) @ K  # SuperGlue's scale_intrinsics with scales (w / nw, h / nh)
    if rot:
        img = np.ascontiguousarray(np.rot90(img, k=rot))
        K = rotate_intrinsics(K, img.shape[:2], rot)
    dst = dirs[0] / f"{name}.png"
    if not cv2.imwrite(str(dst), cv2.cvtColor(img, cv2.COLOR_RGB2BGR)):
        raise ImporterError(f"{dst}: cannot write the image")
    return {"image": rel(dirs[1] / dst.name, base), "K": K.tolist()}


def write_pairs(pairs: list[dict], out: Path, resize=None, what: str = "pairs") -> dict:
    """Posed JSON for checked pairs; images that need resizing or turning go to OUT_images/."""
    out = Path(out)
    base = out.resolve().parent
    final = out.parent / f"{out.stem}_images"
    if final.exists() and not (final / MARK).is_file():
        raise ImporterError(f"{final} exists and was not written by dcorr import: move it, or choose another --out")
    tmp = out.parent / f".{out.stem}_images.tmp"
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir(parents=True)
    frames, index = [], []
    try:
        for k, p in enumerate(pairs):
            T0, T1 = np.eye(4), p["T"]
            for side in (0, 1):
                f = _frame(p["images"][side], p["K"][side], p["rot"][side], resize, (tmp, final), f"{k:05d}_{side}",
                           base)
                frames.append(f)
            if p["rot"][0]:
                T0 = rotate_pose_inplane(T0, p["rot"][0])
            if p["rot"][1]:
                T1 = rotate_pose_inplane(T1, p["rot"][1])
            frames[-2]["T_cw"], frames[-1]["T_cw"] = T0.tolist(), T1.tolist()
            index.append([2 * k, 2 * k + 1])
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    written = any(tmp.iterdir())
    if written:
        (tmp / MARK).write_text("written by dcorr import; replaced by the next import to the same --out\n")
        shutil.rmtree(final, ignore_errors=True)
        os.replace(tmp, final)
    else:
        tmp.rmdir()
    write_posed({"format": FORMAT, "frames": frames, "pairs": index, "fps": None, "imported_from": what}, out)
    return {"pairs": len(index), "frames": len(frames),
            "images_written": sum(1 for p in final.iterdir() if p.suffix == ".png") if written else 0}


def pairs_to_posed(path: Path, images: Path, out: Path, resize=None) -> dict:
    """A SuperGlue / LoFTR pair list → posed JSON with explicit pairs."""
    if not Path(images).is_dir():
        raise ImporterError(f"--images {images}: not a folder")
    return write_pairs(read_pair_list(Path(path), Path(images)), out, resize, f"pair list {Path(path).name}")




def _sequence(info: dict, name: str, path: Path):
    v = info[name]
    if not isinstance(v, (list, tuple)) and not (isinstance(v, np.ndarray) and v.ndim == 1):
        raise ImporterError(f"{path}: {name} is a {type(v).__name__}, not a list")
    return v


def _npz_pairs(info: dict, path: Path) -> list[tuple[int, int, float]]:
    rows = _sequence(info, "pair_infos", path)
    if len(rows) > MAX_PAIRS:
        raise ImporterError(f"{path}: {len(rows)} pairs (more than {MAX_PAIRS})")
    out = []
    for k in range(len(rows)):
        try:
            (i, j), overlap = tuple(int(x) for x in rows[k][0]), float(rows[k][1])
        except (TypeError, ValueError, IndexError, OverflowError):
            raise ImporterError(f"{path}: pair_infos[{k}] is not ((i, j), overlap, …)") from None
        if not np.isfinite(overlap):
            raise ImporterError(f"{path}: pair_infos[{k}] has overlap {overlap!r}")
        out.append((i, j, overlap))
    return out


def _npz_frame(info: dict, i: int, root: Path, path: Path, base: Path) -> dict:
    where = f"{path}: image {i}"
    n = len(_sequence(info, "image_paths", path))
    if not 0 <= i < n:
        raise ImporterError(f"{where}: index out of range (0 … {n - 1})")
    name, K, T = (_sequence(info, k, path)[i] for k in ("image_paths", "intrinsics", "poses"))
    if not isinstance(name, str) or K is None or T is None:
        raise ImporterError(f"{where}: no image path, intrinsics or pose")
    try:
        K, T = np.asarray(K, np.float64).reshape(3, 3), np.asarray(T, np.float64).reshape(4, 4)
    except (TypeError, ValueError):
        raise ImporterError(f"{where}: intrinsics / pose are not 3 × 3 / 4 × 4 numbers") from None
    _check_K(K, where)
    _check_T(T, where, "the pose")
    frame = {"image": rel(_name(name, root, where), base), "K": K.tolist(), "T_cw": T.tolist()}
    depth = info.get("depth_paths")
    if isinstance(depth, (list, np.ndarray)) and len(depth) == n and isinstance(depth[i], str) and \
            (root / depth[i]).is_file():
        frame["depth"] = rel(_name(depth[i], root, where), base)
    return frame


def megadepth_npz_to_posed(path: Path, root: Path, out: Path) -> dict:
    """LoFTR's MegaDepth-1500 scene info (`megadepth_test_1500_scene_info/*.npz`: image_paths,
    intrinsics, poses world-to-camera, pair_infos ((i, j), overlap, …)) → posed JSON whose pairs are
    the file's, T_0to1 = T_j T_i⁻¹ as LoFTR computes it. Read without unpickling (`safe_npz`)."""
    from .safe_npz import NpzError, read_npz

    path, root = Path(path), Path(root)
    try:
        info = read_npz(str(path))
    except NpzError as e:
        raise ImporterError(str(e)) from None
    missing = [k for k in ("image_paths", "intrinsics", "poses", "pair_infos") if k not in info]
    if missing:
        raise ImporterError(f"{path}: not a LoFTR scene-info file (no {', '.join(missing)})")
    base = Path(out).resolve().parent
    pairs = _npz_pairs(info, path)
    used = sorted({i for p in pairs for i in p[:2]})
    frames = [_npz_frame(info, i, root, path, base) for i in used]
    at = {i: k for k, i in enumerate(used)}
    doc = {"format": FORMAT, "frames": frames, "pairs": [[at[i], at[j]] for i, j, _ in pairs],
           "overlap": [o for _, _, o in pairs], "fps": None, "imported_from": f"LoFTR scene info {path.name}"}
    write_posed(doc, out)
    return {"pairs": len(pairs), "frames": len(frames), "with_depth": sum("depth" in f for f in frames)}


__all__ = ["megadepth_npz_to_posed", "pairs_to_posed", "read_pair_list", "rotate_intrinsics", "rotate_pose_inplane",
           "write_pairs"]
