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
    device: str = "auto"
    weights: str | None = None


class Matcher(Protocol):
    conf: MatcherConf

    def features(self, frame: Frame) -> object: ...

    def match(self, fa: object, fb: object) -> tuple[np.ndarray, np.ndarray]: ...


MATCHERS: dict[str, Callable[[MatcherConf], Matcher]] = {
    "sift-nn": lambda c: sift.SiftMatcher(c, mode="nn"),
    "sift-ratio": lambda c: sift.SiftMatcher(c, mode="ratio"),
    "sift-mutual": lambda c: sift.SiftMatcher(c, mode="mutual"),
}
ALIASES: dict[str, str] = {}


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
