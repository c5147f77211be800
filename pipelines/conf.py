"""Orchestration configs: a build (its parts and how it runs) and the ablation, stated once.

Light (dataclasses only): the CLI builds its flags from these fields at start-up (`options.py`)
without importing the stages. The error type every orchestration step raises lives here too, so
build, out_dir and the executors share it without importing each other.
"""
from __future__ import annotations

from dataclasses import asdict, dataclass, field

from dcorr.datagen.conf import PairConf, Runtime, UnitConf
from dcorr.manifests.errors import DcorrError
from dcorr.model.conf import ENDPOINTS, PoseConf

EXECUTORS = ("local", "ray")  # pipelines/distribute.py EXECUTORS holds the functions


class BuildError(DcorrError):
    """A build that cannot start (bad option, config clash with an existing DIR)."""


@dataclass(frozen=True)
class BuildConf:
    sources: tuple[str, ...]
    unit: UnitConf = field(default_factory=UnitConf)
    pairs: PairConf = field(default_factory=PairConf)
    unit_pairs: int = field(default=128, metadata={"flag": "unit-pairs", "min": 1,
                                                   "help": "pairs per work unit (unit → one manifest + shard(s))"})
    domain: str = field(default="", metadata={"flag": "domain",
                                              "help": "tag recorded in the manifest (stats --by domain)"})
    sfm: bool = field(default=False, metadata={"flag": "sfm", "help":
                      "run pycolmap SfM on image folders / sampled video frames and use it as GT"})
    sfm_stride: int = field(default=10, metadata={"flag": "sfm-stride", "min": 1,
                                                  "help": "--sfm on videos: every Nth frame"})
    weight: float = field(default=1.0, metadata={"flag": "weight", "min": 0.0, "cli": False, "help":
                          "mixtures: relative sampling weight of this part's pairs in the loader (spec files)"})

    def to_json(self) -> dict:
        return asdict(self)


@dataclass(frozen=True)
class ExecConf:
    """How a build runs — recorded in dataset.json, never compared: resuming with other execution
    options is the same build, and the bytes do not depend on them."""

    workers: int | None = field(default=None, metadata={"flag": "workers", "min": 1, "spec": False,
                                                        "help": "local processes (default: CPU count; 1 on CUDA)"})
    device: str = field(default="auto", metadata={"flag": "device", "spec": False,
                                                  "help": "learned matchers / pruner filter: auto | cpu | cuda[:N]"})
    batch: int = field(default=8, metadata={"flag": "batch", "min": 1, "spec": False,
                                            "help": "learned matchers on CUDA: pairs per forward pass"})
    executor: str = field(default="local", metadata={"flag": "executor", "choices": EXECUTORS, "spec": False,
                          "help": "local (process pool) | ray (a task per unit; --out on storage every node sees)"})
    ray_address: str | None = field(default=None, metadata={"flag": "ray-address", "spec": False, "help":
                                    "--executor ray: auto | HOST:PORT of a running cluster (default: a local one)"})
    gpus_per_task: float | None = field(default=None, metadata={"flag": "gpus-per-task", "min": 0.0, "spec": False,
                                                                "help":
                                        "--executor ray: GPU share per unit (default 1: learned matchers, CUDA)"})

    compact_every: int = field(default=128, metadata={"flag": "compact-every", "min": 0, "spec": False, "help":
                               "merge unit manifests after every N committed units (0: only at the end)"})

    @property
    def runtime(self) -> Runtime:
        return Runtime(self.device, self.batch)


@dataclass(frozen=True)
class Mixture:
    """Several build parts (each: sources, domain, matcher, filter, pair options, weight) into one
    dataset, as a DiverseCorr-style spec file describes (`dcorr build --spec FILE.toml`)."""

    parts: tuple[BuildConf, ...]

    def to_json(self) -> dict:
        return {"mixture": [p.to_json() for p in self.parts]}


BASELINE = "none"  # the no-pre-training row (each pruner stage initialised independently)
COPY_INIT = "none+copy"  # no pre-training, every stage initialised as a copy of an untrained CorrMAE's encoder:
#   the pre-trained arms' init path without the pre-training, so "vs none" is not confounded by it
GT_REFERENCE = "sift-nn+gt"  # pre-training on GT inliers of the SIFT-NN putatives
POSITIVE_CONTROL = "sift-nn+gt@1.0"  # the same putatives at 100 % outliers: must differ from GT_REFERENCE
SETTING_FILTERS = ("none", "ransac", "gt")  # MATCHER[+FILTER]; +gt@R: the controlled mix at outlier ratio R
SPLITS = ("pretrain", "finetune", "eval")


@dataclass(frozen=True)
class AblateConf:
    sources: tuple[str, ...]  # pre-training sources
    settings: tuple[str, ...]  # MATCHER[+FILTER], e.g. sift-nn, sift-nn+ransac, sift-nn+gt, sift-nn+gt@0.25
    finetune_sources: tuple[str, ...]
    eval_sources: tuple[str, ...]
    preset: str = "default"
    train: dict = field(default_factory=dict)  # {"pretrain": {option: value}, "finetune": {…}} over the preset
    build: dict = field(default_factory=dict)  # {"pretrain" | "finetune" | "eval": {build option: value}}
    spec: str | None = None  # pre-training sources as a TOML mixture (`--spec`, as `dcorr build --spec`)
    seeds: int = field(default=1, metadata={"flag": "seeds", "min": 1, "max": 1000,
                                            "help": "pre-training seeds per arm, the unit of replication (intervals "
                                            "need ≥ 2)"})
    finetune_seeds: int = field(default=1, metadata={"flag": "finetune-seeds", "min": 1, "max": 100, "help":
                                "fine-tuning seeds per pre-training seed, averaged within it (the cheaper variance "
                                "component averaged down)"})
    control_seeds: int | None = field(default=None, metadata={"flag": "control-seeds", "min": 2, "help":
                                      "seeds of the positive control's two arms (GT inliers, 100 % outliers), "
                                      "when more than --seeds"})
    seed: int = field(default=0, metadata={"flag": "seed", "min": 0, "help": "data seed and first training seed"})
    eval_seed: int = field(default=1, metadata={"flag": "eval-seed", "min": 0, "help": "seed of the evaluation build"})
    gt_reference: bool = field(default=True, metadata={"flag": "gt-reference",
                                                       "help": "add the GT-inlier row when pre-training data has GT"})
    controls: bool = field(default=True, metadata={"flag": "controls", "help": "add the positive control (GT inliers "
                           "vs 100 % outliers) and the copy-init no-pre-training row"})
    endpoint: str = field(default="ap", metadata={"flag": "endpoint", "choices": ENDPOINTS, "help":
                          "the metric the intervals are computed on (ap: per-pair average precision)"})
    endpoint_steps: tuple[float, float] | None = field(default=None, metadata={"flag": "endpoint-steps", "min": 0,
                                                       "help": "the endpoint is the mean of the evaluations at "
                                                       "fine-tuning steps in LO:HI (--eval-every; default: the last "
                                                       "3)"})
    transfer_steps: tuple[float, float] | None = field(default=None, metadata={"flag": "transfer-steps", "min": 0,
                                                       "help": "the pre-training contrast (GT inliers − none) over "
                                                       "the evaluations at these steps, where initialisation matters "
                                                       "(default: --endpoint-steps)"})
    device: str = field(default="auto", metadata={"flag": "device", "help": "auto | cpu | cuda[:N]"})
    workers: int | None = field(default=None, metadata={"flag": "workers", "min": 1, "help": "build processes"})
    jobs: int = field(default=1, metadata={"flag": "jobs", "min": 1, "help": "cells trained at once, one thread each "
                                           "(CPU: the number of cores)"})
    pose: PoseConf = field(default_factory=PoseConf)  # the evaluation's robust estimator (--estimator, --pose-th)


__all__ = ["AblateConf", "BASELINE", "BuildConf", "BuildError", "EXECUTORS", "ExecConf", "GT_REFERENCE", "Mixture",
           "COPY_INIT", "POSITIVE_CONTROL",
           "SETTING_FILTERS", "SPLITS"]
