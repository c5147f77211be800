"""Test helpers (tests/ is on sys.path via pytest's `pythonpath`; the repo root is not)."""
from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]


def data_root() -> Path:
    return Path(os.environ.get("DCORR_DATA", REPO.parent / "shared" / "data"))

def dcorr(*args: str, check: bool = True, **kw) -> subprocess.CompletedProcess:
    """Run the installed console script (the real CLI path)."""
    exe = Path(sys.executable).with_name("dcorr")
    p = subprocess.run([str(exe), *args], capture_output=True, text=True, **kw)
    if check and p.returncode != 0:
        raise AssertionError(f"dcorr {' '.join(args)} failed ({p.returncode}):\n{p.stdout}\n{p.stderr}")
    return p


def plane_homography(i: int, j: int, seed: int = 0) -> np.ndarray:
    """Exact homography frame i → frame j of the 'plane' scene (plane z = 5 in world coordinates)."""
    from dcorr.datagen.sources import synthetic

    sc = synthetic.SCENES["plane"]
    K = synthetic.intrinsics(sc)
    Ti, Tj = synthetic.pose(sc, i, seed), synthetic.pose(sc, j, seed)
    R = Tj[:3, :3] @ Ti[:3, :3].T
    t = Tj[:3, 3] - R @ Ti[:3, 3]
    # the plane n·X = d in camera-i coordinates
    n_w, d_w = np.array([0.0, 0.0, 1.0]), 5.0
    Ri, ti = Ti[:3, :3], Ti[:3, 3]
    n_c = Ri @ n_w
    d_c = d_w + n_c @ ti
    H = K @ (R + np.outer(t, n_c) / d_c) @ np.linalg.inv(K)
    return H / H[2, 2]
