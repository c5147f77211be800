"""Filters decide which putative matches to keep. A filter returns a FilterResult (kept mask + model
+ statistics); it never deletes the putative set. Registry: a plain dict name → function."""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from . import pruner, ransac


@dataclass(frozen=True)
class FilterConf:
    name: str = field(default="ransac", metadata={"flag": "filter", "choices": ("none", "ransac", "pruner"), "help":
                      "none | ransac (USAC MAGSAC: F, or E with intrinsics) | pruner (--checkpoint)"})
    # at 3 px MAGSAC keeps near misses
    threshold_px: float = field(default=1.0, metadata={"flag": "ransac-px", "min": 1e-6,
                                                       "help": "MAGSAC inlier threshold (px)"})
    confidence: float = 0.999
    max_iters: int = 10000
    checkpoint: str | None = field(default=None, metadata={"flag": "checkpoint",
                                                           "help": "--filter pruner: a fine-tuned pruner checkpoint"})
    pruner_th: float = field(default=1e-4, metadata={"flag": "pruner-th", "min": 1e-12,
                                                     "help": "--filter pruner: keep if epipolar distance under Ê <"})


@dataclass
class FilterResult:
    kept: np.ndarray  # (N,) bool
    model: np.ndarray | None = None  # (3, 3) F (pixels) or E (normalised), None if none found
    model_kind: str | None = None  # 'F' | 'E'
    error: str | None = None
    info: dict = field(default_factory=dict)


def no_filter(corr: np.ndarray, K1, K2, conf: FilterConf, seed: int, sizes=None) -> FilterResult:
    return FilterResult(kept=np.ones(len(corr), bool))


FILTERS: dict[str, Callable[..., FilterResult]] = {
    "none": no_filter,
    "ransac": ransac.ransac_filter,
    "pruner": pruner.pruner_filter,
}


def run_filter(corr, K1, K2, conf: FilterConf, seed: int, sizes=None) -> FilterResult:
    """sizes: ((w1, h1), (w2, h2)) original image sizes (the pruner normalises by them without K)."""
    if conf.name not in FILTERS:
        raise ValueError(f"unknown filter {conf.name!r}; known: {', '.join(sorted(FILTERS))}")
    return FILTERS[conf.name](corr, K1, K2, conf, seed, sizes=sizes)
