"""Posed layouts → `dcorr-posed/1`: TUM RGB-D, ScanNet exports, calibrated stereo rigs, rectified
disparity pairs."""
from __future__ import annotations

import json
from pathlib import Path

import io

import numpy as np

from dcorr.manifests.store import read_text

from ..sources.posed import FORMAT
from .common import ImporterError, matrix, quat_to_R, rel, write_posed

# TUM RGB-D intrinsics of the three sensors (vision.in.tum.de, "file formats"); depth is registered to RGB
TUM_K = {"fr1": (517.3, 516.5, 318.6, 255.3), "fr2": (520.9, 521.0, 325.1, 249.7), "fr3": (535.4, 539.2, 320.1, 247.6)}
TUM_DIST = {"fr1": [0.2624, -0.9531, -0.0054, 0.0026, 1.1633], "fr2": [0.2312, -0.7849, -0.0033, -0.0001, 0.9172],
            "fr3": [0, 0, 0, 0, 0]}


def _read_list(path: Path, numbers: int, names: int = 0) -> list[list]:
    """A TUM list file: each non-comment line has `numbers` numbers then `names` file names."""
    out = []
    for k, ln in enumerate(read_text(path).splitlines(), start=1):
        if not ln.strip() or ln.startswith("#"):
            continue
        parts = ln.split()
        try:
            if len(parts) < numbers + names:
                raise ValueError
            out.append([float(v) for v in parts[:numbers]] + parts[numbers:numbers + names])
        except ValueError:
            want = f"{numbers} number(s)" + (f" and {names} file name(s)" if names else "")
            raise ImporterError(f"{path} line {k}: expected {want}, got {ln.strip()[:60]!r}") from None
    return out


def tum_to_posed(root: Path, out: Path, sensor: str = "fr1", max_dt: float = 0.02) -> dict:
    """TUM RGB-D folder (rgb.txt, depth.txt, groundtruth.txt: t tx ty tz qx qy qz qw, camera-to-world)
    → posed JSON. Each RGB frame takes the nearest depth and pose within max_dt seconds; frames
    with no pose that close are left without one (their pairs get no GT)."""
    root = Path(root)
    if sensor not in TUM_K:
        raise ImporterError(f"--sensor {sensor!r}: one of {', '.join(TUM_K)}")
    fx, fy, cx, cy = TUM_K[sensor]
    rgb = _read_list(root / "rgb.txt", 1, 1)
    depth = _read_list(root / "depth.txt", 1, 1) if (root / "depth.txt").exists() else []
    gt = np.array(_read_list(root / "groundtruth.txt", 8)).reshape(-1, 8)
    d_t = np.array([r[0] for r in depth]) if depth else np.zeros(0)
    frames, n_pose, n_depth = [], 0, 0
    base = Path(out).resolve().parent
    for t, name in rgb:
        f = {"image": rel(root / name, base), "timestamp": t, "K": [[fx, 0, cx], [0, fy, cy], [0, 0, 1]],
             "dist": TUM_DIST[sensor]}
        if len(gt):
            k = int(np.argmin(np.abs(gt[:, 0] - t)))
            if abs(gt[k, 0] - t) <= max_dt:
                T_wc = np.eye(4)
                T_wc[:3, :3], T_wc[:3, 3] = quat_to_R(*gt[k, 4:8]), gt[k, 1:4]
                f["T_cw"] = np.linalg.inv(T_wc).tolist()
                n_pose += 1
        if len(d_t):
            k = int(np.argmin(np.abs(d_t - t)))
            if abs(d_t[k] - t) <= max_dt:
                f["depth"], f["depth_scale"] = rel(root / depth[k][1], base), 5000.0
                n_depth += 1
        frames.append(f)
    write_posed({"format": FORMAT, "frames": frames, "fps": 30.0, "importer": f"tum/{sensor}"}, out)
    return {"frames": len(frames), "with_pose": n_pose, "with_depth": n_depth}


def _loadtxt(path: Path, shape: tuple[int, int]) -> np.ndarray | None:
    try:
        a = np.loadtxt(io.StringIO(read_text(path)))
    except ValueError:
        raise ImporterError(f"{path}: not a whitespace-separated matrix of numbers") from None
    return a if a.shape == shape else None


def scannet_to_posed(root: Path, out: Path) -> dict:
    """ScanNet SensReader export (color/N.jpg, depth/N.png in mm, pose/N.txt camera-to-world,
    intrinsic/intrinsic_color.txt, intrinsic/intrinsic_depth.txt) → posed JSON. Depth maps keep
    their own resolution through depth_K; invalid poses (ScanNet marks them with -inf) get none."""
    root = Path(root)
    K4 = _loadtxt(root / "intrinsic" / "intrinsic_color.txt", (4, 4))
    if K4 is None:
        raise ImporterError(f"{root / 'intrinsic' / 'intrinsic_color.txt'}: expected a 4×4 matrix")
    K = K4[:3, :3]
    Kd_path = root / "intrinsic" / "intrinsic_depth.txt"
    Kd4 = _loadtxt(Kd_path, (4, 4)) if Kd_path.exists() else None
    base = Path(out).resolve().parent
    frames, n_pose = [], 0
    for img in sorted((root / "color").glob("*.jpg"), key=lambda p: int(p.stem) if p.stem.isdigit() else p.stem):
        f = {"image": rel(img, base), "K": K.tolist()}
        pose = root / "pose" / f"{img.stem}.txt"
        T_wc = _loadtxt(pose, (4, 4)) if pose.exists() else None
        if T_wc is not None and np.all(np.isfinite(T_wc)):
            f["T_cw"] = np.linalg.inv(T_wc).tolist()
            n_pose += 1
        d = root / "depth" / f"{img.stem}.png"
        if d.exists():
            f["depth"], f["depth_scale"] = rel(d, base), 1000.0
            if Kd4 is not None:
                f["depth_K"] = Kd4[:3, :3].tolist()
        frames.append(f)
    write_posed({"format": FORMAT, "frames": frames, "fps": 30.0, "importer": "scannet"}, out)
    return {"frames": len(frames), "with_pose": n_pose}


def stereo_rig_to_posed(gt_json: Path, out: Path, folder: Path | None = None) -> dict:
    """A calibrated stereo rig (OpenCV stereoCalibrate output: K1, D1, K2, D2, R_1to2, t_1to2[_m],
    and `pairs` of [left, right] file names) → posed JSON with explicit left/right pairs."""
    try:
        g = json.loads(read_text(gt_json))
    except (OSError, ValueError) as e:
        raise ImporterError(f"{gt_json}: not readable JSON ({e})") from None
    if not isinstance(g, dict):
        raise ImporterError(f"{gt_json}: not a JSON object")
    missing = [k for k in ("K1", "K2", "R_1to2", "pairs") if k not in g] + \
        ([] if ("t_1to2" in g or "t_1to2_m" in g) else ["t_1to2"])
    if missing:
        raise ImporterError(f"{gt_json}: missing {', '.join(missing)} (needs K1 D1 K2 D2 R_1to2 t_1to2 pairs)")
    R = matrix(g["R_1to2"], (3, 3), f"{gt_json}: R_1to2")
    t = matrix(g.get("t_1to2", g.get("t_1to2_m")), (3,), f"{gt_json}: t_1to2").ravel()
    if not np.all(np.isfinite(t)) or np.linalg.norm(t) < 1e-9:
        raise ImporterError(f"{gt_json}: t_1to2 is zero or not finite (no epipolar geometry)")
    for k in ("K1", "K2"):
        matrix(g[k], (3, 3), f"{gt_json}: {k}")
    folder = Path(folder or Path(gt_json).parent)
    base = Path(out).resolve().parent
    T2 = np.eye(4)
    T2[:3, :3], T2[:3, 3] = R, t
    frames, pairs = [], []
    for p in g["pairs"]:
        if not (isinstance(p, list) and len(p) == 2 and all(isinstance(x, str) for x in p)):
            raise ImporterError(f"{gt_json}: pair {p!r} is not [left file, right file]")
        pairs.append([len(frames), len(frames) + 1])
        frames.append({"image": rel(folder / p[0], base), "K": g["K1"], "dist": g.get("D1"),
                       "T_cw": np.eye(4).tolist()})
        frames.append({"image": rel(folder / p[1], base), "K": g["K2"], "dist": g.get("D2"), "T_cw": T2.tolist()})
    write_posed({"format": FORMAT, "frames": frames, "pairs": pairs, "importer": "stereo-rig"}, out)
    return {"frames": len(frames), "pairs": len(pairs)}


def disparity_pair_to_posed(left: Path, right: Path, disparity: Path, out: Path, scale: float = 1.0) -> dict:
    """A rectified pair with a dense left disparity map (0 = unknown; right x = x − d) → posed JSON."""
    if not scale > 0:
        raise ImporterError(f"--scale must be > 0, got {scale}")
    base = Path(out).resolve().parent
    frames = [{"image": rel(left, base), "disparity": rel(disparity, base), "disparity_scale": scale},
              {"image": rel(right, base)}]
    write_posed({"format": FORMAT, "frames": frames, "pairs": [[0, 1]], "importer": "disparity"}, out)
    return {"frames": 2, "pairs": 1}
