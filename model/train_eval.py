"""What a training run scores while it trains (`--eval-shards`, `--eval-every`): held-out reconstruction
beside the trivial predictors for pre-training, the evaluation endpoints for fine-tuning. `run` is
train.py's run state (model, device, step, rank)."""
from __future__ import annotations

import json
import os
from pathlib import Path

from . import run_dir
from .conf import ENDPOINTS, LoaderConf, TrainConf


def evaluator(conf: TrainConf, run):
    """--eval-shards: pretrain scores reconstruction at every --eval-every K and at the end; finetune
    its endpoints at every K (and at the end) when K is given."""
    if not conf.eval_shards or run.rank:
        return None
    if conf.kind == "pretrain":
        return PretrainEvaluator(conf, run)
    return Evaluator(conf, run) if conf.eval_every else None


class PretrainEvaluator:
    """Held-out reconstruction of the model and of the trivial predictors on the same masked sets
    (`pretrain_eval.py`); the last one is RUN/pretrain_eval.json."""

    def __init__(self, conf: TrainConf, run):
        from .pretrain_eval import HeldOut

        self.run, self.last = run, None
        self.held = HeldOut(conf.eval_shards, conf.loader, conf.mae, seed=0)

    def __call__(self, step: int) -> dict:
        self.last = {"step": step, **self.held.report(self.run.model, self.run.device)}
        return {"step": step, "pretrain_eval": {k: v for k, v in self.last.items() if k != "eval_shards"}}

    def final(self, out: Path) -> None:
        if self.last is None or self.last["step"] != self.run.step:
            self(self.run.step)
        curve = []
        with open(out / run_dir.METRICS) as f:
            for line in f:
                rec = json.loads(line)
                if "pretrain_eval" in rec:
                    curve.append({"step": rec["step"], "model": rec["pretrain_eval"]["model"]})
        tmp = out / "pretrain_eval.json.tmp"
        tmp.write_text(json.dumps({**self.last, "curve": curve}, indent=2))
        os.replace(tmp, out / "pretrain_eval.json")


class Evaluator:
    """--eval-every K: the evaluation endpoints on --eval-shards (at the training N, the eval seed,
    the poses by the run's estimator options)."""

    def __init__(self, conf: TrainConf, run):
        self.run, self.pose = run, conf.pose  # the run's estimator (ablate: the ablation's), as the final eval
        self.lconf = LoaderConf(shards=tuple(conf.eval_shards), mode="eval", num_corr=conf.loader.num_corr, seed=0)

    def __call__(self, step: int) -> dict:
        from .evaluate import evaluate_model

        rep = evaluate_model(self.run.model, self.lconf, self.run.device, self.pose)["overall"]
        return {"step": step, "eval": {k: rep[k] for k in (*ENDPOINTS, "n_pairs", "failures_ransac")}}
