"""Named training presets (hloc's `confs` idea): one place for the sizes `pretrain`, `finetune` and
`ablate` start from. A command-line value overrides its preset's; the preset's name is recorded in
every run's config (`train.preset`).

  default  CorrFormer-Small, C = 128, the paper's batch / M / N, short runs (1 000 steps)
  tiny     sizes that run the whole `ablate` on 2 CPU cores in a few minutes: C = 16, M = 128,
           N = 256, tens of steps, batch 4, 8 pairs per build (for trying the path, not for results)
  paper    §4: CorrFormer L = 4 (Base), C = 128, k = 9, π = 2; CorrMAE with AdamW lr 1e-3, weight decay
           0.05, cosine decay, batch 64, 10 % warm-up (Point-MAE); fine-tuning with Adam lr 1e-3 at
           batch 32, N = 2000, 500 k iterations, β = 0 for the first 4 % (20 k) then 0.5
"""
from __future__ import annotations

from dataclasses import replace

from dcorr.model.checkpoint import ARCH, CheckpointError, arch_of, load_checkpoint
from dcorr.model.corrmae import CorrMAEConf
from dcorr.model.data import LoaderConf
from dcorr.model.pruner import PrunerConf
from dcorr.model.train import TrainConf

PRESETS: dict[str, dict] = {
    "default": dict(encoder="corrformer-small", channels=128, interaction="shared", pretrain_steps=1000,
                    pretrain_batch=64, num_kept=512, min_kept=64, warmup=0.1, finetune_steps=1000, finetune_batch=32,
                    num_corr=2000, lr=1e-3, max_pairs=None),
    "tiny": dict(encoder="corrformer-small", channels=16, interaction="shared", pretrain_steps=20, pretrain_batch=4,
                 num_kept=128, min_kept=16, warmup=0.1, finetune_steps=30, finetune_batch=4, num_corr=256, lr=1e-3,
                 max_pairs=8),
    "paper": dict(encoder="corrformer-base", channels=128, interaction="shared", pretrain_steps=100_000,
                  pretrain_batch=64, num_kept=512, min_kept=64, warmup=0.1, finetune_steps=500_000, finetune_batch=32,
                  num_corr=2000, lr=1e-3, max_pairs=None),
}


class PresetError(ValueError):
    pass


def preset(name: str) -> dict:
    if name not in PRESETS:
        raise PresetError(f"--preset {name!r}: one of {', '.join(PRESETS)}")
    return PRESETS[name]


def _pick(p: dict, given: dict, key: str, preset_key: str | None = None):
    v = given.get(key)
    return p[preset_key or key] if v is None else v


def pretrain_conf(name: str, out: str, shards, **given) -> TrainConf:
    """given: command-line values (None = the preset's)."""
    p = preset(name)
    steps = _pick(p, given, "steps", "pretrain_steps")
    mae = CorrMAEConf(encoder=_pick(p, given, "encoder"), channels=_pick(p, given, "channels"),
                      interaction=_pick(p, given, "interaction"),
                      **{k: given[k] for k in ("mask_ratio", "block_mask", "use_dist", "shuffle_prompts",
                                               "prompt_noise")
                         if given.get(k) is not None})
    loader = LoaderConf(shards=tuple(shards), mode="pretrain", num_kept=_pick(p, given, "num_kept"),
                        min_kept=_pick(p, given, "min_kept"), batch=_pick(p, given, "batch", "pretrain_batch"),
                        pretrain_on=given.get("pretrain_on") or "kept", **_loader_extras(given))
    warmup = given.get("warmup")
    return TrainConf(kind="pretrain", out=str(out), mae=mae, loader=loader, steps=steps, lr=_pick(p, given, "lr"),
                     warmup=max(1, round(p["warmup"] * steps)) if warmup is None else warmup, preset=name,
                     **_train_extras(given))


def _loader_extras(given: dict) -> dict:
    keys = ("workers", "epoch_batches", "resampled", "strict", "subset")
    return {k: given[k] for k in keys if given.get(k) is not None}


def _train_extras(given: dict) -> dict:
    keys = ("save_every", "seed", "device", "resume")
    return {k: given[k] for k in keys if given.get(k) is not None}


def _arch(p: dict, given: dict, init: str | None) -> dict:
    """Encoder / channels / interaction: the --init checkpoint's by default; a conflicting flag is an error."""
    arch = {k: _pick(p, given, k) for k in ARCH}
    if not init:
        return arch
    recorded = arch_of(load_checkpoint(init))
    for k, v in recorded.items():
        if given.get(k) is not None and given[k] != v:
            raise CheckpointError(f"--init {init} was trained with {k} {v!r}; --{k} {given[k]!r} conflicts "
                                  "(leave it out to use the checkpoint's)")
    return arch | recorded


def finetune_conf(name: str, out: str, shards, **given) -> TrainConf:
    p = preset(name)
    init = given.get("init")
    arch = _arch(p, given, init)
    loader = LoaderConf(shards=tuple(shards), mode="finetune", num_corr=_pick(p, given, "num_corr"),
                        batch=_pick(p, given, "batch", "finetune_batch"), **_loader_extras(given))
    return TrainConf(kind="finetune", out=str(out), pruner=PrunerConf(**arch), loader=loader,
                     steps=_pick(p, given, "steps", "finetune_steps"), lr=_pick(p, given, "lr"),
                     init=str(init) if init else None, partial_init=bool(given.get("partial_init")),
                     ess_beta=0.5 if given.get("ess_beta") is None else given["ess_beta"], preset=name,
                     **_train_extras(given))


def with_data(conf: TrainConf, shards, subset: str | None = None) -> TrainConf:
    return replace(conf, loader=replace(conf.loader, shards=tuple(shards), subset=subset))
