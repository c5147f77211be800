"""Real-data suite (../shared/data): enabled by `pytest --realdata` (run by .ci/run)."""
from __future__ import annotations

from collections import Counter

import pyarrow.dataset as ds
import pytest

from helpers import dcorr

pytestmark = pytest.mark.realdata


def build(tmp_path, *sources, extra=()):
    out = tmp_path / "ds"
    args = ["build", "--out", str(out), "--quiet", "--workers", "2", *extra]
    for s in sources:
        args += ["--source", str(s)]
    dcorr(*args)
    rows = ds.dataset(str(out / "manifests"), format="parquet").to_table().to_pylist()
    return out, rows


def test_visp_cube_moving_camera_gives_many_pairs(shared_data, tmp_path):
    out, rows = build(tmp_path, shared_data / "videos" / "visp_cube.mp4")
    st = Counter(r["status"] for r in rows)
    # 80 frames, stride 10, gaps 10/20/40 → 17 pairs; the first pair barely moves
    assert sum(st.values()) == 17 and st["ok"] >= 14, st
    ok = [r for r in rows if r["status"] == "ok"]
    assert all(r["n_putative"] > 1000 and r["median_motion_px"] >= 2.0 for r in ok)
    assert dcorr("verify", str(out)).returncode == 0


def test_static_camera_yields_no_pairs(shared_data, tmp_path):
    _, rows = build(tmp_path, shared_data / "videos" / "vtest_static.mp4")
    assert len(rows) > 20 and {r["status"] for r in rows} == {"static"}
    assert max(r["median_motion_px"] for r in rows) < 2.0


def test_megamind_cuts_are_rejected(shared_data, tmp_path):
    _, rows = build(tmp_path, shared_data / "videos" / "Megamind.avi")
    st = Counter(r["status"] for r in rows)
    assert st["ok"] >= 30, st
    assert st["too_few_matches"] + st["filter_error"] >= 2, st  # pairs across cuts / black frames
    ok = [r for r in rows if r["status"] == "ok"]
    assert min(r["n_kept"] for r in ok) >= 30


def test_chessboard_folder_builds_as_sequence_and_exhaustive(shared_data, tmp_path):
    folder = shared_data / "stereo_chessboard"
    _, rows = build(tmp_path / "seq", folder)
    assert len(rows) == 26 * 3 - 7  # 26 images, gaps 1/2/4
    _, rows = build(tmp_path / "exh", folder, extra=["--pairs", "exhaustive", "--max-pairs", "40"])
    assert len(rows) == 40 and len({r["pair_key"] for r in rows}) == 40
