"""Named training presets (hloc's `confs` idea): plain dicts of option values, per command, merged
by the same code that merges the command line (`options.checked` + `options.make`): a preset is
just a set of flags. A value given on the command line overrides its preset's; the preset's name is
recorded in every run's config (`train.preset`).

  default  CorrFormer-Small, C = 128, the paper's batch / M / N, short runs (1 000 steps)
  tiny     sizes that run the whole `ablate` on 2 CPU cores in a few minutes: C = 16, M = 128,
           N = 256, tens of steps, batch 4, 8 pairs per build (for trying the path, not for results)
  cpu      the paper's CorrMAE at the budget of 2 CPU cores (experiment v4, docs/ablation.md): C = 32,
           M = 256, batch 8, 2 000 steps (~4 min), lr 1e-3, no option that is not the paper's (the
           kNN decoder and --augment stay options); pre-trained on many scenes it beats copy-nearest
           held out (on one scene it memorises it); fine-tuning C = 32, N = 256, batch 8, 200 steps,
           evaluated every 25
  paper    §4: CorrFormer L = 4 (Base), C = 128, k = 9 in both stages, π = 2; CorrMAE with AdamW lr
           1e-3, weight decay 0.05, cosine decay, batch 64, 100 epochs over the pre-training pairs,
           10 % warm-up (Point-MAE); fine-tuning with Adam lr 1e-3 at batch 32, N = 2000, 500 k
           iterations, β = 0 for the first 4 % (20 k) then 0.5
"""
from __future__ import annotations

from dcorr.manifests.errors import DcorrError
from dcorr.model.conf import ARCH, EvalConf, TrainConf

from .options import checked, collect, make

_ARCH_SMALL = dict(encoder="corrformer-small", channels=128, interaction="shared")
PRESETS: dict[str, dict[str, dict]] = {
    "default": {"pretrain": dict(_ARCH_SMALL, steps=1000, batch=64, num_kept=512, min_kept=64, lr=1e-3),
                "finetune": dict(_ARCH_SMALL, steps=1000, batch=32, num_corr=2000, lr=1e-3),
                "build": {}},
    "tiny": {"pretrain": dict(_ARCH_SMALL, channels=16, steps=20, batch=4, num_kept=128, min_kept=16, lr=1e-3),
             "finetune": dict(_ARCH_SMALL, channels=16, steps=30, batch=4, num_corr=256, lr=1e-3),
             "build": {"max_pairs": 8}},
    "cpu": {"pretrain": dict(_ARCH_SMALL, channels=32, steps=2000, batch=8, num_kept=256, min_kept=32, lr=1e-3),
            "finetune": dict(_ARCH_SMALL, channels=32, steps=200, batch=8, num_corr=256, lr=1e-3, eval_every=25),
            "build": {}},
    "paper": {"pretrain": dict(_ARCH_SMALL, encoder="corrformer-base", epochs=100, batch=64, num_kept=512,
                               min_kept=64, lr=1e-3, weight_decay=0.05),
              "finetune": dict(_ARCH_SMALL, encoder="corrformer-base", steps=500_000, batch=32, num_corr=2000,
                               lr=1e-3, ess_beta=0.5),
              "build": {}},
}


class PresetError(DcorrError):
    pass


def preset(name: str) -> dict[str, dict]:
    if name not in PRESETS:
        raise PresetError(f"--preset {name!r}: one of {', '.join(PRESETS)}")
    return PRESETS[name]


def options(cmd: str) -> list:
    """The options command `cmd` (pretrain | finetune | eval) takes."""
    return collect(EvalConf if cmd == "eval" else TrainConf, cmd=cmd)


def values(cmd: str, name: str, given: dict) -> dict:
    """The preset's values for `cmd` overlaid with the given ones (None = not given), all checked."""
    given = {k: v for k, v in given.items() if v is not None}
    return checked(options(cmd), {**preset(name).get(cmd, {}), **given})


def train_conf(cmd: str, name: str, out: str, shards, given: dict, subset: str | None = None) -> TrainConf:
    """A pretrain / finetune TrainConf from a preset and command-line values. Fine-tuning from a
    pre-trained --init takes the checkpoint's architecture (a conflicting flag is one line)."""
    vals = values(cmd, name, given)
    if cmd == "finetune" and vals.get("init"):
        vals |= _init_arch(vals["init"], {k: given.get(k) for k in ARCH})
    return make(TrainConf, vals, cmd=cmd, kind=cmd, out=str(out), preset=name,
                **{"loader.shards": tuple(shards), "loader.mode": cmd, "loader.subset": subset})


def _init_arch(init: str, given: dict) -> dict:
    from dcorr.model.checkpoint import CheckpointError, arch_of, load_checkpoint

    recorded = arch_of(load_checkpoint(init))
    for k, v in recorded.items():
        if given.get(k) is not None and given[k] != v:
            raise CheckpointError(f"--init {init} was trained with {k} {v!r}; --{k} {given[k]!r} conflicts "
                                  "(leave it out to use the checkpoint's)")
    return recorded


def eval_conf(checkpoint: str, shards, given: dict, subset: str | None = None) -> EvalConf:
    return make(EvalConf, values("eval", "default", given), cmd="eval", checkpoint=str(checkpoint),
                shards=tuple(shards), subset=subset)
