"""Matchers: a plain registry name → factory. Each matcher computes per-frame features once
(`features(frame)`) and matches two feature sets (`match(fa, fb)`), so a frame's features are
reused by every pair it is in.

A match result is (corr (N, 4) float32 in original-image pixels [x1, y1, x2, y2], score (N,) float32,
higher = more confident). N ≤ num_corr.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Callable, Protocol

import numpy as np

from ..frames import Frame
from . import sift


@dataclass(frozen=True)
class MatcherConf:
    name: str = "sift-nn"
    num_corr: int = 2000
    ratio: float = 0.8  # Lowe ratio for sift-ratio
    n_features: int = 2000
    device: str = "auto"  # learned matchers: auto | cpu | cuda
    weights: str | None = None  # learned matchers: the user's own matcher checkpoint instead of the cache file
    max_side: int | None = None  # learned matchers: long side they see (None: LightGlue family 1024, LoFTR 640)
    batch: int = 8  # learned matchers on CUDA: pairs of equal shape per forward pass


class Matcher(Protocol):
    conf: MatcherConf

    def features(self, frame: Frame) -> object: ...

    def match(self, fa: object, fb: object) -> tuple[np.ndarray, np.ndarray]: ...


MATCHERS: dict[str, Callable[[MatcherConf], Matcher]] = {
    "sift-nn": lambda c: sift.SiftMatcher(c, mode="nn"),
    "sift-ratio": lambda c: sift.SiftMatcher(c, mode="ratio"),
    "sift-mutual": lambda c: sift.SiftMatcher(c, mode="mutual"),
    # kornia's learned matchers, imported on first use (kornia's import costs ~1 s)
    "lightglue-disk": lambda c: _learned().LightGlueMatcher(c, "disk", "lightglue-disk"),
    "lightglue-aliked": lambda c: _learned().LightGlueMatcher(c, "aliked", "lightglue-aliked"),
    "xfeat-lighterglue": lambda c: _learned().LightGlueMatcher(c, "xfeat", "xfeat-lighterglue"),
    "loftr-outdoor": lambda c: _learned().LoFTRMatcher(c, "loftr-outdoor"),
    "loftr-indoor": lambda c: _learned().LoFTRMatcher(c, "loftr-indoor"),
}
ALIASES: dict[str, str] = {"loftr": "loftr-outdoor", "lightglue": "lightglue-disk"}
LEARNED = frozenset({"lightglue-disk", "lightglue-aliked", "xfeat-lighterglue", "loftr-outdoor", "loftr-indoor"})


def _learned():
    from . import learned

    return learned


def resolve(name: str) -> str:
    name = ALIASES.get(name, name)
    if name not in MATCHERS:
        raise ValueError(f"unknown matcher {name!r}; known: {', '.join(sorted(set(MATCHERS) | set(ALIASES)))}")
    return name


def make_matcher(conf: MatcherConf) -> Matcher:
    return MATCHERS[resolve(conf.name)](conf)


def cap(corr: np.ndarray, score: np.ndarray, num_corr: int) -> tuple[np.ndarray, np.ndarray]:
    """Keep the num_corr highest-scoring matches, in their original order (deterministic: stable sort)."""
    if len(score) <= num_corr:
        return corr, score
    keep = np.sort(np.argsort(-score, kind="stable")[:num_corr])
    return corr[keep], score[keep]
