"""The data engine's config dataclasses: what a build computes, stated once.

Each field with `metadata={"flag": …, "help": …}` is a build option: `pipelines/options.py` turns
these fields into the `dcorr build` flags, the spec file's keys, their type and range checks and
the README's option table. Light on purpose (no numpy, OpenCV or torch): `dcorr --help`, `stats`
or `verify` import it without paying for the heavy stages.
"""
from __future__ import annotations

from dataclasses import dataclass, field

from .filters import FILTERS, filters_help
from .matchers import matchers_help

MAX_PIXELS = 1 << 28  # 268 MP: larger headers are refused before decoding (decompression-bomb guard)
DEFAULT_LONG_SIDE = 1600  # matching resolution cap (px) unless --resize says otherwise (0: none)
MAX_LONG_SIDE = 8192  # --resize / --upscale: the largest matching image (an 8192² RGB frame is 192 MiB)
PAIR_MODES = ("sequential", "exhaustive", "overlap")
PRECISIONS = ("auto", "fp32")


@dataclass(frozen=True)
class MatcherConf:
    name: str = field(default="sift-nn", metadata={"flag": "matcher", "help": matchers_help()})
    num_corr: int = field(default=2000, metadata={"flag": "num-corr", "min": 8,
                                                  "help": "N: most putative matches kept per pair (highest scores)"})
    ratio: float = field(default=0.8, metadata={"flag": "ratio", "min": 0.0, "max": 1.0,
                                                "help": "Lowe ratio of sift-ratio"})
    n_features: int = field(default=2000, metadata={"flag": "n-features", "min": 16,
                                                    "help": "keypoints per image (SIFT; learned extractors' top-k)"})
    weights: str | None = field(default=None, metadata={"flag": "weights",
                                                        "help": "learned matchers: your own matcher checkpoint"})
    max_side: int | None = field(default=None, metadata={"flag": "max-side", "min": 32, "max": MAX_LONG_SIDE,
                                                         "help": "learned: long side (LightGlue 1024, LoFTR 640)"})
    matcher_upscale: bool = field(default=False, metadata={"flag": "matcher-upscale", "help": "learned: enlarge "
                                  "images smaller than --max-side to it (cvg/LightGlue's extractor resize does)"})
    detection_threshold: float = field(default=0.0, metadata={"flag": "detection-threshold", "min": 0.0, "max": 1.0,
                                       "help": "ALIKED: every keypoint scoring above it (the authors' threshold "
                                       "mode, 0.2); 0 = the --n-features best"})
    matcher_precision: str = field(default="auto", metadata={"flag": "matcher-precision", "choices": PRECISIONS,
                                   "help": "learned: auto (half precision on CUDA) | fp32 (full precision, as "
                                   "the authors' code runs)"})


@dataclass(frozen=True)
class Runtime:
    """How matchers and the pruner filter run, not what they produce: never part of a dataset's
    config or samples."""

    device: str = "auto"  # learned matchers / pruner filter: auto | cpu | cuda[:N]
    batch: int = 8  # learned matchers on CUDA: pairs of equal shape per forward pass
    threads: int = 1  # threads inside one unit (SIFT features and pairs): one source on every core


@dataclass(frozen=True)
class FilterConf:
    name: str = field(default="ransac", metadata={"flag": "filter", "choices": tuple(FILTERS),
                                                  "help": filters_help()})
    # at 3 px MAGSAC keeps near misses
    threshold_px: float = field(default=1.0, metadata={"flag": "ransac-px", "min": 1e-6,
                                                       "help": "MAGSAC inlier threshold (px)"})
    confidence: float = 0.999
    max_iters: int = 10000
    checkpoint: str | None = field(default=None, metadata={"flag": "checkpoint",
                                                           "help": "--filter pruner: a fine-tuned pruner checkpoint"})
    pruner_th: float = field(default=1e-4, metadata={"flag": "pruner-th", "min": 1e-12,
                                                     "help": "--filter pruner: keep if epipolar distance under Ê <"})


@dataclass(frozen=True)
class PairConf:
    mode: str = field(default="sequential", metadata={"flag": "pairs", "choices": PAIR_MODES, "help":
                      "sequential (frame gaps) | exhaustive (all pairs, --max-pairs) | overlap (posed: --overlap)"})
    stride: int | None = field(default=None, metadata={"flag": "stride", "min": 1, "help":
                               "sample every STRIDE frames (default 10 at ≤ 30 fps, 20 above; 1 for image folders)"})
    gaps: tuple[int, ...] | None = field(default=None, metadata={"flag": "gaps", "min": 1, "help":
                                         "frame gaps, e.g. 10,20,40 (by fps: 10,20,40 / 20,40,80; 1,2,4 images)"})
    max_pairs: int | None = field(default=None, metadata={"flag": "max-pairs", "min": 1,
                                                          "help": "cap pairs per source (seeded sample)"})
    min_covisible: int = field(default=50, metadata={"flag": "min-covisible", "min": 1,
                                                     "help": "COLMAP sources: min shared 3-D points per pair"})
    overlap: tuple[float, float] = field(default=(0.1, 0.7), metadata={"flag": "overlap", "min": 0.0, "max": 1.0,
                                                                       "help":
                                         "--pairs overlap: keep pairs whose overlap lies in LO:HI"})


@dataclass(frozen=True)
class UnitConf:
    """What a worker needs to process any unit of a build (the build config minus planning)."""

    matcher: MatcherConf = field(default_factory=MatcherConf)
    filter: FilterConf = field(default_factory=FilterConf)
    resize: int = field(default=DEFAULT_LONG_SIDE, metadata={"flag": "resize", "min": 0, "min_nonzero": 32,
                                                             "max": MAX_LONG_SIDE, "help":
                        "long side for matching (px; 0 = the original size); coordinates stay in original pixels"})
    upscale: bool = field(default=False, metadata={"flag": "upscale", "help": "enlarge images smaller than --resize "
                          "to it, as SuperGlue's --resize, LoFTR's and glue-factory's test loaders do (default: "
                          "only shrink)"})
    resize_interp: str = field(default="area", metadata={"flag": "resize-interp", "choices": ("area", "linear"),
                               "help": "shrinking: area (cv2.INTER_AREA) | linear (cv2.resize's default, as SuperGlue "
                               "and LoFTR resize); enlarging is always linear"})
    min_motion_px: float = field(default=2.0, metadata={"flag": "min-motion", "min": 0.0, "help":
                                 "median motion (true under GT, else the filter's inliers') below this (px) → static"})
    min_matches: int = field(default=30, metadata={"flag": "min-matches", "min": 8, "help":
                             "no GT: fewer filter inliers → too_few_matches (shot cuts, no overlap)"})
    seed: int = field(default=0, metadata={"flag": "seed", "min": 0,
                                           "help": "same seed + same input → byte-identical shards"})
    shard_maxcount: int = field(default=1000, metadata={"flag": "shard-maxcount", "min": 1,
                                                        "help": "samples per tar at most"})
    shard_maxsize: float = field(default=512e6, metadata={"flag": "shard-maxsize", "min": 1e4,
                                                          "help": "bytes per tar at most"})
    min_gt_inliers: int = field(default=5, metadata={"flag": "min-gt-inliers", "min": 0, "help":
                                "GT: fewer GT-true putatives → too_few_matches (the filter never drops a GT pair; "
                                "0: no GT gate, as `dcorr benchmark` builds)"})
    max_pixels: int = field(default=MAX_PIXELS, metadata={"flag": "max-pixels", "min": 1, "help":
                            "image headers above this many pixels are refused (decompression-bomb guard)"})


__all__ = ["DEFAULT_LONG_SIDE", "MAX_LONG_SIDE", "MAX_PIXELS", "PAIR_MODES", "FilterConf", "MatcherConf", "PairConf",
           "Runtime", "UnitConf"]
