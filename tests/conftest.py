"""Shared fixtures. The default suite makes its own data; the `realdata` suite needs ../shared/data
(or $DCORR_DATA) and is enabled by .ci/run with --realdata."""
from __future__ import annotations

from pathlib import Path

import pytest

from helpers import data_root


def pytest_addoption(parser):
    parser.addoption("--realdata", action="store_true", help="run tests that need ../shared/data")

def pytest_collection_modifyitems(config, items):
    if config.getoption("--realdata"):
        if not data_root().exists():
            raise pytest.UsageError(f"--realdata given but {data_root()} does not exist (set DCORR_DATA)")
        return
    skip = pytest.mark.skip(reason="real-data suite: run with --realdata (needs ../shared/data)")
    for item in items:
        if "realdata" in item.keywords:
            item.add_marker(skip)


@pytest.fixture(scope="session")
def shared_data() -> Path:
    return data_root()


@pytest.fixture(scope="session")
def plane_video(tmp_path_factory) -> Path:
    """41 frames of the synthetic planar scene encoded to H.264 with PyAV: every pair is related by
    a known homography (computed in the tests from the scene's exact poses, independently of dcorr)."""
    from dcorr.datagen.sources import synthetic

    path = tmp_path_factory.mktemp("video") / "plane.mp4"
    synthetic.write_video("plane", str(path), seed=0, n_frames=41)
    return path


