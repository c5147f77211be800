"""Matchers: a plain registry name → factory. Each matcher computes per-frame features once
(`features(frame)`) and matches two feature sets (`match(fa, fb)`), so a frame's features are
reused by every pair it is in.

A match result is (corr (N, 4) float32 in original-image pixels [x1, y1, x2, y2], score (N,) float32,
higher = more confident). N ≤ num_corr.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable, Protocol

import numpy as np

from ..frames import Frame
from . import sift


NAMES = ("sift-nn | sift-ratio | sift-mutual | lightglue-disk (lightglue) | lightglue-aliked | xfeat-lighterglue | "
         "loftr-outdoor (loftr) | loftr-indoor")


@dataclass(frozen=True)
class MatcherConf:
    name: str = field(default="sift-nn", metadata={"flag": "matcher", "help": NAMES})
    num_corr: int = field(default=2000, metadata={"flag": "num-corr", "min": 8,
                                                  "help": "N: most putative matches kept per pair (highest scores)"})
    ratio: float = field(default=0.8, metadata={"flag": "ratio", "min": 0.0, "max": 1.0,
                                                "help": "Lowe ratio of sift-ratio"})
    n_features: int = field(default=2000, metadata={"flag": "n-features", "min": 16,
                                                    "help": "keypoints per image (SIFT; learned extractors' top-k)"})
    weights: str | None = field(default=None, metadata={"flag": "weights",
                                                        "help": "learned matchers: your own matcher checkpoint"})
    max_side: int | None = field(default=None, metadata={"flag": "max-side", "min": 32,
                                                         "help": "learned: long side (LightGlue 1024, LoFTR 640)"})


@dataclass(frozen=True)
class Runtime:
    """How matchers run, not what they produce: never part of a dataset's config or samples."""

    device: str = "auto"  # learned matchers: auto | cpu | cuda[:N]
    batch: int = 8  # learned matchers on CUDA: pairs of equal shape per forward pass


class Matcher(Protocol):
    conf: MatcherConf

    def features(self, frame: Frame) -> object: ...

    def match(self, fa: object, fb: object) -> tuple[np.ndarray, np.ndarray]: ...


MATCHERS: dict[str, Callable[[MatcherConf, Runtime], Matcher]] = {
    "sift-nn": lambda c, r: sift.SiftMatcher(c, mode="nn"),
    "sift-ratio": lambda c, r: sift.SiftMatcher(c, mode="ratio"),
    "sift-mutual": lambda c, r: sift.SiftMatcher(c, mode="mutual"),
    # kornia's learned matchers, imported on first use (kornia's import costs ~1 s)
    "lightglue-disk": lambda c, r: _learned().LightGlueMatcher(c, r, "disk", "lightglue-disk"),
    "lightglue-aliked": lambda c, r: _learned().LightGlueMatcher(c, r, "aliked", "lightglue-aliked"),
    "xfeat-lighterglue": lambda c, r: _learned().LightGlueMatcher(c, r, "xfeat", "xfeat-lighterglue"),
    "loftr-outdoor": lambda c, r: _learned().LoFTRMatcher(c, r, "loftr-outdoor"),
    "loftr-indoor": lambda c, r: _learned().LoFTRMatcher(c, r, "loftr-indoor"),
}
ALIASES: dict[str, str] = {"loftr": "loftr-outdoor", "lightglue": "lightglue-disk"}
LEARNED = frozenset(name for name in MATCHERS if not name.startswith("sift-"))  # kornia's, with weight files


def _learned():
    from . import learned

    return learned


def resolve(name: str) -> str:
    name = ALIASES.get(name, name)
    if name not in MATCHERS:
        raise ValueError(f"unknown matcher {name!r}; known: {', '.join(sorted(set(MATCHERS) | set(ALIASES)))}")
    return name


def make_matcher(conf: MatcherConf, runtime: Runtime = Runtime()) -> Matcher:
    return MATCHERS[resolve(conf.name)](conf, runtime)


def cap(corr: np.ndarray, score: np.ndarray, num_corr: int) -> tuple[np.ndarray, np.ndarray]:
    """Keep the num_corr highest-scoring matches, in their original order (deterministic: stable sort)."""
    if len(score) <= num_corr:
        return corr, score
    keep = np.sort(np.argsort(-score, kind="stable")[:num_corr])
    return corr[keep], score[keep]
