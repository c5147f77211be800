"""Matchers: a plain registry name → factory. Each matcher computes per-frame features once
(`features(frame)`) and matches two feature sets (`match(fa, fb)`), so a frame's features are
reused by every pair it is in.

A match result is (corr (N, 4) float32 in original-image pixels [x1, y1, x2, y2], score (N,) float32,
higher = more confident). N ≤ num_corr.

A new matcher is one module (a class with `features` and `match`) plus one line in MATCHERS; the
`--matcher` help, the choices and the README's option table come from this registry. The modules
are imported on first use, so this registry is light (no OpenCV, torch or kornia at import).
"""
from __future__ import annotations

from typing import TYPE_CHECKING, Callable

if TYPE_CHECKING:
    from ..conf import MatcherConf, Runtime
    from .base import Matcher


def _sift(mode: str):
    def make(c, r):
        from .sift import SiftMatcher

        return SiftMatcher(c, mode=mode)
    return make


def _glue(features: str, name: str):
    def make(c, r):
        from .learned import LightGlueMatcher

        return LightGlueMatcher(c, r, features, name)
    return make


def _loftr(name: str):
    def make(c, r):
        from .learned import LoFTRMatcher

        return LoFTRMatcher(c, r, name)
    return make


MATCHERS: dict[str, Callable[[MatcherConf, Runtime], Matcher]] = {
    "sift-nn": _sift("nn"),
    "sift-ratio": _sift("ratio"),
    "sift-mutual": _sift("mutual"),
    # kornia's learned matchers (weight files, see dcorr.datagen.weights)
    "lightglue-disk": _glue("disk", "lightglue-disk"),
    "lightglue-aliked": _glue("aliked", "lightglue-aliked"),
    "xfeat-lighterglue": _glue("xfeat", "xfeat-lighterglue"),
    "loftr-outdoor": _loftr("loftr-outdoor"),
    "loftr-indoor": _loftr("loftr-indoor"),
}
ALIASES: dict[str, str] = {"loftr": "loftr-outdoor", "lightglue": "lightglue-disk"}
LEARNED = frozenset(name for name in MATCHERS if not name.startswith("sift-"))  # kornia's, with weight files

# How each learned matcher's own code runs it: `dcorr benchmark` rows use these, builds keep
# MatcherConf's defaults (N = 2000 as the paper; half precision on CUDA). XFeat's detectAndCompute:
# top_k 4096 on the image as given; cvg/LightGlue's extractors: resize to a long side of 1024,
# enlarging smaller images, DISK with 2048 keypoints (its README), ALIKED in its threshold mode
# (0.2, every keypoint above it); every model in full precision.
FP32 = {"matcher_precision": "fp32"}
AUTHORS: dict[str, dict] = {
    "xfeat-lighterglue": {"n_features": 4096, "max_side": 8192, **FP32},  # 8192: no resize of its own
    "lightglue-disk": {"n_features": 2048, "max_side": 1024, "matcher_upscale": True, **FP32},
    "lightglue-aliked": {"detection_threshold": 0.2, "max_side": 1024, "matcher_upscale": True, **FP32},
    "loftr-outdoor": dict(FP32), "loftr-indoor": dict(FP32),
}


def matchers_help() -> str:
    """'sift-nn | … | lightglue-disk (lightglue) | …': the registry's names with their aliases."""
    alias = {v: k for k, v in ALIASES.items()}
    return " | ".join(f"{n} ({alias[n]})" if n in alias else n for n in MATCHERS)


def resolve(name: str) -> str:
    from dcorr.manifests.errors import DcorrError

    name = ALIASES.get(name, name)
    if name not in MATCHERS:
        raise DcorrError(f"unknown matcher {name!r}; known: {', '.join(sorted(set(MATCHERS) | set(ALIASES)))}")
    return name


def make_matcher(conf: MatcherConf, runtime: Runtime) -> Matcher:
    return MATCHERS[resolve(conf.name)](conf, runtime)
