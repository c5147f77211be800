"""The trainer's config dataclasses: pre-training, fine-tuning, evaluation, stated once.

As with the build's (`datagen/conf.py`), a field with `metadata={"flag": …, "help": …}` is an option:
`pipelines/options.py` generates the `pretrain / finetune / eval / ablate` flags, their checks and
the README's tables from these fields, and presets (`pipelines/presets.py`) are plain dicts of the
same keys. `cmds` names the commands that take an option (a nested config's `cmds` covers all of
its fields). Light on purpose: no torch, numpy or webdataset at import.
"""
from __future__ import annotations

import re
from dataclasses import dataclass, field

ENCODER_NAMES = ("corrformer-small", "corrformer-base", "clnet")  # model/encoders.py ENCODERS holds the classes
INTERACTIONS = ("shared", "cross")
PRETRAIN_ON = ("kept", "gt", "all")  # and gt@R: GT-true plus GT-false putatives at input outlier ratio R
ESS_LOSSES = ("reference", "printed")
DECODER_ATTN = ("flow", "softmax")
LR_SCHEDULES = ("constant", "step", "cosine")
ENDPOINTS = ("ap", "f1", "f1_logit", "auc5", "auc10", "auc20", "auc5_ransac", "auc10_ransac", "auc20_ransac",
             "map5", "map10", "map20", "map5_ransac", "map10_ransac", "map20_ransac")
PRE, FT, EV = ("pretrain",), ("finetune",), ("eval",)
ARCH = ("encoder", "channels", "interaction")  # what a pre-trained encoder fixes for the pruner built on it
MIX_RE = re.compile(r"^gt@(?P<r>0(\.\d+)?|1(\.0+)?)\Z")

ENCODER = {"flag": "encoder", "choices": ENCODER_NAMES, "help": " | ".join(ENCODER_NAMES)}
CHANNELS = {"flag": "channels", "min": 4, "multiple": 4, "help": "C: feature channels, a multiple of 4 (paper 128)"}
INTERACTION = {"flag": "interaction", "choices": INTERACTIONS,
               "help": "CorrFormer: shared (Eq. 9) | cross (the paper's row (d))"}


def mix_ratio(pretrain_on: str) -> float | None:
    """gt@R → R (the requested input outlier ratio); None for kept / gt / all."""
    m = MIX_RE.match(pretrain_on)
    return float(m.group("r")) if m else None


@dataclass(frozen=True)
class CorrMAEConf:
    encoder: str = field(default="corrformer-small", metadata=ENCODER)
    channels: int = field(default=128, metadata=CHANNELS)
    interaction: str = field(default="shared", metadata=INTERACTION)
    knn: int = 9
    mask_ratio: float = field(default=0.6, metadata={"flag": "mask-ratio", "min": 0.05, "max": 0.95,
                                                     "help": "share of the set masked (paper 0.6)"})
    block_mask: bool = field(default=False, metadata={"flag": "block-mask", "off": "random-mask",
                                                      "help": "ablation: mask a block of nearest neighbours"})
    decoder_depth: int = field(default=1, metadata={"flag": "decoder-depth", "min": 1, "help":
                               "decoder blocks (paper: fewer than the encoder's L)"})
    decoder_knn: int = field(default=0, metadata={"flag": "decoder-knn", "min": 0, "help": "mask tokens first "
                             "attend to their K nearest visible tokens (0 = off: the paper's decoder)"})
    decoder_attention: str = field(default="flow", metadata={"flag": "decoder-attention", "choices": DECODER_ATTN,
                                                             "help": "flow (the paper's linear transformer) | "
                                                             "softmax (exact attention; not the paper's)"})
    lam_dist: float = 0.1  # λ of the keypoint distribution loss
    use_dist: bool = field(default=True, metadata={"flag": "dist-loss", "help": "keypoint distribution loss"})
    shuffle_prompts: bool = field(default=False, metadata={"flag": "shuffle-prompts", "off": "true-prompts",
                                                           "help": "ablation: prompts permuted among the masked set"})
    prompt_noise: bool = field(default=True, metadata={"flag": "prompt-noise",
                                                       "help": "random keypoints in the prompts (paper)"})


@dataclass(frozen=True)
class PrunerConf:
    encoder: str = field(default="corrformer-small", metadata=ENCODER)
    channels: int = field(default=128, metadata=CHANNELS)
    interaction: str = field(default="shared", metadata=INTERACTION)
    knn: tuple[int, ...] | None = None  # k per stage (len = stages π); None: the encoder's (CorrFormer 9, 9 as §4
    #   sets for both stages; CLNet its own 9, 6)
    keep: float = 0.5  # fraction kept between stages and before the weight head
    verify_th: float = 1e-4  # full-size verification: inlier if symmetric epipolar distance < th


@dataclass(frozen=True)
class LoaderConf:
    shards: tuple[str, ...] = ()  # dataset folders, paths, globs, brace patterns or (typed) URLs
    mode: str = "pretrain"  # pretrain: M chosen correspondences; finetune / eval: N putatives + GT
    num_corr: int = field(default=2000, metadata={"flag": "num-corr", "min": 16, "cmds": FT,
                                                  "help": "N: putative correspondences per sample"})
    num_kept: int = field(default=512, metadata={"flag": "num-kept", "min": 9, "cmds": PRE,
                                                 "help": "M: most correspondences per sample (never repeated)"})
    min_kept: int = field(default=64, metadata={"flag": "min-kept", "min": 9, "cmds": PRE,
                                                "help": "skip pairs with fewer chosen correspondences"})
    pretrain_on: str = field(default="kept", metadata={"flag": "pretrain-on", "cmds": PRE, "pattern": MIX_RE,
                                                       "choices": PRETRAIN_ON, "help":
                             "kept (the filter's set) | gt (GT-true: CorrMAE†) | all | gt@R (GT-true + GT-false "
                             "putatives at outlier ratio R)"})
    augment: float = field(default=0.0, metadata={"flag": "augment", "min": 0.0, "max": 1.0, "cmds": PRE, "help":
                           "pre-training: strength S of a random similarity per image (rotation ±180·S°, scale "
                           "2^±S/2, shift ±0.2·S) and a random swap of the images; 0 = off (not the paper's)"})
    batch: int = field(default=32, metadata={"flag": "batch", "min": 1, "help": "samples per step"})
    shuffle: int = 1000  # buffer size (0: no shuffling)
    seed: int = 0  # set from the run's seed
    resampled: bool = field(default=True, metadata={"flag": "resample", "help": "draw shards with replacement"})
    epoch_batches: int = field(default=1000, metadata={"flag": "epoch-batches", "min": 1,
                                                       "help": "batches per epoch (resampled shards)"})
    workers: int | None = field(default=None, metadata={"flag": "workers", "min": 0,
                                                        "help": "loader processes (default 0 on CPU, 4 on CUDA)"})
    strict: bool = field(default=False, metadata={"flag": "strict", "help": "a corrupt shard is fatal"})
    virtual: int = 20  # virtual correspondences per side of the grid (20 × 20 = 400)
    subset: str | None = None  # a subset file (dcorr select / --select): read only its (shard, key) pairs


@dataclass(frozen=True)
class TrainConf:
    kind: str  # pretrain | finetune
    out: str
    loader: LoaderConf = field(default_factory=LoaderConf)
    mae: CorrMAEConf = field(default_factory=CorrMAEConf, metadata={"cmds": PRE})
    pruner: PrunerConf = field(default_factory=PrunerConf, metadata={"cmds": FT})
    steps: int = field(default=1000, metadata={"flag": "steps", "min": 1, "help": "optimiser steps"})
    epochs: float | None = field(default=None, metadata={"flag": "epochs", "min": 1e-6, "cmds": PRE, "help":
                                 "length in epochs over the usable pairs (paper: 100); overrides --steps"})
    lr: float = field(default=1e-3, metadata={"flag": "lr", "min": 1e-12, "help":
                      "learning rate (fine-tuning: at batch 32, scaled linearly)"})
    weight_decay: float = field(default=0.05, metadata={"flag": "weight-decay", "min": 0.0, "cmds": PRE,
                                                        "help": "AdamW weight decay (fine-tuning: Adam, none)"})
    warmup: int | None = field(default=None, metadata={"flag": "warmup", "min": 1, "cmds": PRE,
                                                       "help": "warm-up steps (default 10 % of the steps)"})
    lr_schedule: str = field(default="constant", metadata={
        "flag": "lr-schedule", "choices": LR_SCHEDULES, "cmds": FT, "help": "fine-tuning LR: constant (paper, OANet "
        "and CLNet code) | step (×0.1 at 80 %: CLNet's declared lr_step, unused by its train.py) | cosine"})
    ess_warmup: float = 0.04  # finetune: β = 0 for this fraction of the steps (paper: 20 k of 500 k), then ess_beta
    ess_beta: float = field(default=0.5, metadata={"flag": "ess-beta", "min": 0.0, "cmds": FT,
                                                   "help": "β after the first 4 % of steps (paper 0.5)"})
    ess_loss: str = field(default="reference", metadata={"flag": "ess-loss", "choices": ESS_LOSSES, "cmds": FT,
                                                         "help": "reference (OANet/CLNet code: symmetric epipolar "
                                                         "distance under Ê) | printed (Eq. 15, GT denominator)"})
    init: str | None = field(default=None, metadata={"flag": "init", "cmds": FT, "help":
                             "CorrMAE checkpoint (its encoder, channels, interaction are used)"})
    partial_init: bool = field(default=False, metadata={"flag": "partial-init", "cmds": FT, "help":
                               "accept an --init that fills only part of the stage-1 encoder"})
    eval_shards: tuple[str, ...] = field(default=(), metadata={"flag": "eval-shards", "cmds": PRE + FT, "kind": "strs",
                                                               "help": "held-out shards (repeatable): pretrain scores "
                                                               "its reconstruction against trivial predictors "
                                                               "(RUN/pretrain_eval.json); finetune its endpoints"})
    eval_every: int | None = field(default=None, metadata={"flag": "eval-every", "min": 1, "cmds": PRE + FT, "help":
                                   "every K steps: the --eval-shards scores into metrics.jsonl (a curve)"})
    save_every: int = field(default=500, metadata={"flag": "save-every", "min": 1, "help": "checkpoint every K steps"})
    log_every: int | None = field(default=None, metadata={"flag": "log-every", "min": 1, "help":
                                  "metrics every K steps (host syncs only then; default 1 on CPU, 20 on CUDA)"})
    seed: int = field(default=0, metadata={"flag": "seed", "min": 0, "help": "model init, data order, masks"})
    device: str = field(default="auto", metadata={"flag": "device", "help": "auto | cpu | cuda[:N]"})
    deterministic: bool = field(default=False, metadata={"flag": "deterministic", "help":
                                "CUDA: deterministic kernels, no TF32 (slower; CPU runs are always repeatable)"})
    resume: bool = field(default=False, metadata={"flag": "resume", "help": "continue RUN/last.ckpt"})
    max_steps_this_run: int | None = None  # stop early (tests simulate an interruption)
    preset: str = ""  # the named preset these values started from (pipelines/presets.py)
    pose: PoseConf = field(default_factory=lambda: PoseConf(), metadata={"cmds": FT})  # --eval-every's estimator


ESTIMATORS = ("opencv-usac", "opencv-ransac", "poselib")  # model/pose.py implements them
PRECISIONS = ("float64", "float32")  # the dtype pixels are normalised in (K⁻¹x) before the estimator
PX_UNITS = ("input", "original")  # whose pixels a pixel threshold counts


@dataclass(frozen=True)
class PoseConf:
    """The robust relative-pose estimator (model/pose.py) and its threshold rule. A --protocol
    (pipelines/benchmarks) sets all of these as the reference code of a benchmark does; without one,
    `eval` and `ablate` run dcorr's own default (MAGSAC++ at 1e-3, 10 000 iterations)."""

    estimator: str = field(default="opencv-usac", metadata={"flag": "estimator", "choices": ESTIMATORS, "help":
                           "opencv-usac (MAGSAC++) | opencv-ransac (the reference protocols') | poselib "
                           "(LO-RANSAC; pip install 'dcorr[poselib]')"})
    threshold: float = field(default=1e-3, metadata={"flag": "pose-th", "min": 1e-12, "max": 1.0, "help":
                             "inlier threshold in normalised units (CLNet / OANet 1e-3)"})
    threshold_px: float | None = field(default=None, metadata={"flag": "pose-px", "min": 1e-9, "max": 1e4, "help":
                                       "inlier threshold in pixels of the protocol's image ÷ its focal (SuperGlue "
                                       "1, LoFTR 0.5); overrides --pose-th"})
    max_iters: int = field(default=10000, metadata={"flag": "pose-iters", "min": 0, "max": 10_000_000, "help":
                           "OpenCV estimators: RANSAC iterations (0 = not passed: OpenCV's default 1 000, as "
                           "every reference protocol runs it)"})
    prob: float = 0.99999  # OpenCV estimators (PoseLib runs with its own defaults, as glue-factory does)
    distance: float = 50.0  # recoverPose's triangulation cut-off in baselines (OpenCV's default; see pose.py)
    focal_rule: str = "mean"  # px → normalised: "mean" of fx, fy of both images | "fx0fy1" (SuperGlue, LoFTR)
    precision: str = "float64"  # normalisation dtype: float64 (SuperGlue, OANet) | float32 (LoFTR's K, keypoints)
    px_units: str = "input"  # "input": the protocol's resized image (SuperGlue, glue-factory) | "original" (LoFTR)
    error_rule: str = "angle"  # "angle": SuperGlue's / LoFTR's arccos formulas | "quaternion": OANet's evaluate_R_t

    def threshold_for(self, focals=None) -> float:
        """The normalised threshold of a pair with focal lengths (fx0, fy0, fx1, fy1) in the
        threshold's pixels (OpenCV estimators; PoseLib scales a pixel threshold itself)."""
        if self.threshold_px is None or focals is None:
            return self.threshold
        fx0, fy0, fx1, fy1 = (float(f) for f in focals)
        focal = (fx0 + fy1) / 2 if self.focal_rule == "fx0fy1" else (fx0 + fy0 + fx1 + fy1) / 4
        return self.threshold_px / focal


@dataclass(frozen=True)
class EvalConf:
    checkpoint: str
    shards: tuple[str, ...]
    num_corr: int | None = field(default=None, metadata={"flag": "num-corr", "min": 0, "min_nonzero": 8, "cmds": EV,
                                                         "help":
                                 "N per pair (default: the checkpoint's training N; 0: every stored putative)"})
    seed: int = field(default=0, metadata={"flag": "seed", "min": 0, "cmds": EV, "help":
                      "which N of a pair's putatives (a seeded draw per pair key, the training rule)"})
    device: str = field(default="auto", metadata={"flag": "device", "cmds": EV, "help": "auto | cpu | cuda[:N]"})
    strict: bool = field(default=False, metadata={"flag": "strict", "cmds": EV, "help": "a corrupt shard is fatal"})
    allow_overlap: bool = field(default=False, metadata={"flag": "allow-overlap", "cmds": EV, "help":
                                "evaluate even on frames the checkpoint was trained on"})
    pose: PoseConf = field(default_factory=PoseConf, metadata={"cmds": EV})
    subset: str | None = None


__all__ = ["CorrMAEConf", "DECODER_ATTN", "ENDPOINTS", "ESS_LOSSES", "ESTIMATORS", "EvalConf", "INTERACTIONS",
           "LoaderConf", "PRECISIONS", "PRETRAIN_ON", "PX_UNITS", "PoseConf", "PrunerConf", "TrainConf", "mix_ratio"]
