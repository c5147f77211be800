"""ARKit RGB-D captures in the ARKitScenes layout → `dcorr-posed/1` (K, pose and depth per frame).

Layout read (ARKitScenes DATA.md; also SceneFun3D, which uses the same files):
    ROOT/lowres_wide/<video>_<t>.png              RGB frames (256×192)
    ROOT/lowres_wide_intrinsics/<video>_<t>.pincam  one line: width height fx fy cx cy
    ROOT/lowres_depth/<video>_<t>.png             depth, uint16 millimetres, 0 = unknown, registered
                                                   to lowres_wide (same size)
    ROOT/lowres_wide.traj (or lowres_poses.traj)  one line per pose: t, axis-angle (3, radians),
                                                   translation (3, metres)
Pose convention: a .traj line is the world-to-camera transform [R(axis-angle) | t] in the
OpenCV camera frame (x right, y down, z forward) — ARKitScenes' own loader
(threedod/benchmark_scripts/utils/tenFpsDataLoader.py, TrajStringToMatrix) inverts it to get the
camera-to-world pose it back-projects depth with, using the .pincam K as a plain pinhole. It is
written to the posed JSON as T_cw unchanged. Checked by a test that builds such a tree from known
poses, depth and K, and compares dcorr's labels with an independent reprojection.
Frames and poses are matched as ARKitScenes' loader does: timestamps rounded to 3 decimals, the
nearest pose within MAX_DT = 5 ms (poses run at 60 Hz, frames at 10–60 Hz; a frame without one gets
no pose), and a frame's .pincam, when its own name is missing, from the name 1 ms earlier or later.
Frames left out (no intrinsics) are counted by reason in the result, never dropped silently.
ARKitTrack's own release layout is not documented anywhere available here (the paper says poses
and intrinsics exist per frame), so it is not read directly: convert it to a posed JSON.
"""
from __future__ import annotations

import re
from pathlib import Path

import numpy as np

from dcorr.manifests.errors import DcorrError
from dcorr.manifests.store import read_text

from ..sources.posed import FORMAT
from .common import ImporterError, rel, write_posed

MAX_DT = 0.005  # s
TRAJ_NAMES = ("lowres_wide.traj", "lowres_poses.traj")
_STAMP = re.compile(r"^(?P<video>.+)_(?P<t>\d+(\.\d+)?)$")


def _rodrigues(aa: np.ndarray) -> np.ndarray:
    theta = float(np.linalg.norm(aa))
    if theta < 1e-12:
        return np.eye(3)
    k = aa / theta
    Kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + np.sin(theta) * Kx + (1 - np.cos(theta)) * Kx @ Kx


def read_traj(path: Path) -> tuple[np.ndarray, list[np.ndarray]]:
    """(timestamps (n,), world-to-camera 4×4 poses) of a .traj file; a malformed line is one line."""
    ts, poses = [], []
    for k, line in enumerate(read_text(path).splitlines(), start=1):
        if not line.strip():
            continue
        try:
            v = np.array([float(x) for x in line.split()], np.float64)
        except ValueError:
            raise ImporterError(f"{path} line {k}: not 7 numbers") from None
        if len(v) != 7 or not np.all(np.isfinite(v)):
            raise ImporterError(f"{path} line {k}: expected 7 finite numbers (t, axis-angle, translation)")
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = _rodrigues(v[1:4]), v[4:7]
        ts.append(v[0])
        poses.append(T)
    if not ts:
        raise ImporterError(f"{path}: no poses")
    return np.array(ts), poses


def _pincam(path: Path) -> list[list[float]] | None:
    try:
        w, h, fx, fy, cx, cy = (float(x) for x in read_text(path, 4096).split())
    except (OSError, ValueError, DcorrError):  # missing, unreadable, a FIFO: no intrinsics from this file
        return None
    return [[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]] if fx > 0 and fy > 0 else None


def _intrinsics(folder: Path, video: str, t: float) -> list[list[float]] | None:
    """The frame's .pincam, or (as ARKitScenes' loader does) one named 1 ms earlier or later."""
    for dt in (0.0, -0.001, 0.001):
        name = f"{video}_{t:.3f}" if dt == 0.0 else f"{video}_{t + dt:.3f}"
        K = _pincam(folder / f"{name}.pincam")
        if K is not None:
            return K
    return None


def _pose(ts3: np.ndarray, t: float, max_dt: float) -> int | None:
    """The pose index for a frame: timestamps compared at 3 decimals (ARKitScenes' loader), the
    nearest within max_dt."""
    k = int(np.argmin(np.abs(ts3 - round(t, 3))))
    return k if abs(ts3[k] - round(t, 3)) <= max_dt + 1e-9 else None


def arkit_to_posed(root: Path, out: Path, max_dt: float = MAX_DT) -> dict:
    root = Path(root)
    traj = next((root / n for n in TRAJ_NAMES if (root / n).is_file()), None)
    if traj is None or not (root / "lowres_wide").is_dir():
        raise ImporterError(f"{root}: needs lowres_wide/ and {' or '.join(TRAJ_NAMES)} (the ARKitScenes layout)")
    ts, poses = read_traj(traj)
    ts3 = np.round(ts, 3)
    base = Path(out).resolve().parent
    frames, n_pose, n_depth, dropped = [], 0, 0, {}
    for img in sorted((root / "lowres_wide").glob("*.png")):
        m = _STAMP.match(img.stem)
        if not m:
            dropped["name is not <video>_<timestamp>.png"] = dropped.get("name is not <video>_<timestamp>.png", 0) + 1
            continue
        t = float(m.group("t"))
        K = _intrinsics(root / "lowres_wide_intrinsics", m.group("video"), t)
        if K is None:  # a frame without intrinsics cannot be labelled: left out, and counted
            dropped["no .pincam within 1 ms"] = dropped.get("no .pincam within 1 ms", 0) + 1
            continue
        f = {"image": rel(img, base), "timestamp": t, "K": K}
        k = _pose(ts3, t, max_dt)
        if k is not None:
            f["T_cw"] = poses[k].tolist()
            n_pose += 1
        d = root / "lowres_depth" / img.name
        if d.is_file():
            f["depth"], f["depth_scale"] = rel(d, base), 1000.0
            n_depth += 1
        frames.append(f)
    if len(frames) < 2:
        raise ImporterError(f"{root}: {len(frames)} frame(s) with intrinsics in lowres_wide/: need 2")
    frames.sort(key=lambda f: f["timestamp"])
    write_posed({"format": FORMAT, "frames": frames, "importer": "arkit"}, out)
    return {"frames": len(frames), "with_pose": n_pose, "with_depth": n_depth, "traj": traj.name,
            "without_pose": len(frames) - n_pose, "dropped": dropped}
