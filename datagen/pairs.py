"""Pair selection: temporal gaps for sequences, seeded exhaustive sampling for unordered collections."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class PairConf:
    mode: str = "sequential"  # sequential | exhaustive
    stride: int | None = None  # None: 10 frames at <= 30 fps, 20 above (GIM); 1 for image folders
    gaps: tuple[int, ...] | None = None  # None: (10, 20, 40) frames at <= 30 fps, doubled above; (1, 2, 4) images
    max_pairs: int | None = None  # cap, sampled with the seed
    min_covisible: int = 50  # COLMAP sources: pairs sharing at least this many 3-D points


def default_stride_gaps(fps: float | None, conf: PairConf) -> tuple[int, tuple[int, ...]]:
    if fps is None:  # an image folder: already a sampled sequence
        return conf.stride or 1, conf.gaps or (1, 2, 4)
    fast = fps > 30.5
    stride = conf.stride or (20 if fast else 10)
    gaps = conf.gaps or ((20, 40, 80) if fast else (10, 20, 40))
    return stride, gaps


def select_pairs(n_frames: int, fps: float | None, conf: PairConf, seed: int) -> list[tuple[int, int]]:
    """Pairs (i, j), i < j, sorted by (j, i) so a streaming worker can match a pair as soon as j arrives."""
    if conf.mode == "exhaustive":
        pairs = [(i, j) for j in range(n_frames) for i in range(j)]
    elif conf.mode == "sequential":
        stride, gaps = default_stride_gaps(fps, conf)
        pairs = sorted({(i, i + g) for i in range(0, n_frames, stride) for g in gaps if i + g < n_frames},
                       key=lambda p: (p[1], p[0]))
    else:
        raise ValueError(f"unknown pair mode {conf.mode!r} (sequential | exhaustive)")
    if conf.max_pairs is not None and len(pairs) > conf.max_pairs:
        rng = np.random.default_rng(seed)
        keep = np.sort(rng.choice(len(pairs), size=conf.max_pairs, replace=False))
        pairs = [pairs[k] for k in keep]
    return pairs


def chunk_pairs(pairs: list[tuple[int, int]], unit_pairs: int) -> list[list[tuple[int, int]]]:
    """Split into work units of at most `unit_pairs` consecutive pairs."""
    return [pairs[k:k + unit_pairs] for k in range(0, len(pairs), unit_pairs)]
