"""`dcorr pretrain / finetune / eval / ablate`: thin commands over presets.py, model.train,
model.evaluate and ablate.py. An option left out takes the --preset's value."""
from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated, Optional

import typer

from .app import app, fail

Shards = Annotated[list[str], typer.Option("--shards", help="dataset folders, shard paths, globs, or pipe:/URLs "
                                                           "(typed here only; never read from files) (repeatable)")]
Preset = Annotated[str, typer.Option(help="default | tiny (2 CPU cores, minutes) | paper (§4 of the paper)")]
Select = Annotated[Optional[str], typer.Option("--select",
                                               help="subset over the manifests of --shards dataset folders, "
                                               "e.g. 'domain=indoor;outlier_gt=:0.9;count=1000;seed=0'")]
Subset = Annotated[Optional[Path], typer.Option("--subset", help="a subset file written by `dcorr select`")]
Opt = Optional  # every override defaults to None: the preset's value


def _subset(shards, select: Optional[str], subset: Optional[Path], out: Path) -> Optional[str]:
    """--select EXPR over dataset folders → OUT/subset.json (kept with the run); or a given --subset file."""
    if select and subset:
        fail("give --select or --subset, not both")
    if subset:
        if not subset.exists():
            fail(f"--subset {subset}: no such file")
        return str(subset.resolve())
    if not select:
        return None
    from dcorr.manifests.select import parse, write_subset

    try:
        doc = write_subset(list(shards), parse(select), out / "subset.json", select)
    except (ValueError, FileNotFoundError) as e:
        fail(str(e))
    if not doc["pairs"]:
        fail(f"--select {select!r} matches no ok pairs in {list(shards)}")
    typer.echo(f"--select: {doc['pairs']} pairs in {len(doc['shards'])} shards → {out / 'subset.json'}")
    return str((out / "subset.json").resolve())


def _run(make, quiet: bool) -> None:
    from dcorr.model.train import train

    try:
        conf = make()
        if not quiet:
            typer.echo(f"preset {conf.preset}: " + json.dumps(_summary(conf)))
        last = train(conf, quiet=quiet)
    except (FileNotFoundError, FileExistsError, ValueError, RuntimeError) as e:
        fail(str(e))
    typer.echo(f"checkpoint: {last}")


def _summary(conf) -> dict:
    arch = conf.mae if conf.kind == "pretrain" else conf.pruner
    size = {"M": conf.loader.num_kept} if conf.kind == "pretrain" else {"N": conf.loader.num_corr}
    return {"encoder": arch.encoder, "interaction": arch.interaction, "channels": arch.channels, "steps": conf.steps,
            "batch": conf.loader.batch, **size, "lr": conf.lr}


@app.command()
def pretrain(
    shards: Shards,
    out: Annotated[Path, typer.Option(help="run folder")],
    preset: Preset = "default",
    pretrain_on: Annotated[str,
                           typer.Option(help="kept (the filter's set) | gt (GT-true: CorrMAE†) | all")] = "kept",
    encoder: Annotated[Opt[str], typer.Option(help="corrformer-small | corrformer-base | clnet")] = None,
    interaction: Annotated[Opt[str],
                           typer.Option(help="CorrFormer: shared (Eq. 9) | cross (the paper's row (d))")] = None,
    channels: Annotated[Opt[int], typer.Option(min=4)] = None,
    steps: Annotated[Opt[int], typer.Option(min=1)] = None,
    batch: Annotated[Opt[int], typer.Option(min=1)] = None,
    lr: Annotated[Opt[float], typer.Option(min=0.0)] = None,
    warmup: Annotated[Opt[int], typer.Option(min=1, help="warm-up steps (preset: 10 % of --steps)")] = None,
    num_kept: Annotated[Opt[int], typer.Option(min=9,
                                               help="M: most correspondences per sample (never repeated)")] = None,
    min_kept: Annotated[Opt[int], typer.Option(min=9, help="skip pairs with fewer chosen correspondences")] = None,
    mask_ratio: Annotated[Opt[float], typer.Option(min=0.05, max=0.95, help="paper: 0.6")] = None,
    block_mask: Annotated[Opt[bool], typer.Option("--block-mask/--random-mask", help="ablation: block masking")] = None,
    dist_loss: Annotated[Opt[bool], typer.Option("--dist-loss/--no-dist-loss",
                                                 help="keypoint distribution loss")] = None,
    shuffle_prompts: Annotated[Opt[bool], typer.Option("--shuffle-prompts/--true-prompts", help="ablation")] = None,
    prompt_noise: Annotated[Opt[bool], typer.Option("--prompt-noise/--no-prompt-noise",
                                                    help="random keypoints in prompts")] = None,
    workers: Annotated[Opt[int], typer.Option(min=0, help="loader processes")] = None,
    epoch_batches: Annotated[Opt[int], typer.Option(min=1, help="batches per epoch (resampled shards)")] = None,
    resample: Annotated[Opt[bool], typer.Option("--resample/--no-resample",
                                                help="draw shards with replacement")] = None,
    save_every: Annotated[Opt[int], typer.Option(min=1)] = None,
    seed: Annotated[int, typer.Option(min=0)] = 0,
    device: Annotated[str, typer.Option(help="auto | cpu | cuda")] = "auto",
    resume: Annotated[bool, typer.Option(help="continue RUN/last.ckpt")] = False,
    strict: Annotated[bool, typer.Option(help="a corrupt shard is fatal")] = False,
    quiet: Annotated[bool, typer.Option()] = False,
    select: Select = None,
    subset: Subset = None,
):
    """Pre-train an encoder with CorrMAE (masked inlier reconstruction)."""
    from .presets import pretrain_conf

    given = dict(pretrain_on=pretrain_on, encoder=encoder, interaction=interaction, channels=channels, steps=steps,
                 batch=batch, lr=lr, warmup=warmup, num_kept=num_kept, min_kept=min_kept, mask_ratio=mask_ratio,
                 block_mask=block_mask, use_dist=dist_loss, shuffle_prompts=shuffle_prompts, prompt_noise=prompt_noise,
                 workers=workers, epoch_batches=epoch_batches, resampled=resample, save_every=save_every, seed=seed,
                 device=device, resume=resume, strict=strict)
    _run(lambda: pretrain_conf(preset, str(out), shards, subset=_subset(shards, select, subset, out), **given), quiet)


@app.command()
def finetune(
    shards: Shards,
    out: Annotated[Path, typer.Option(help="run folder")],
    preset: Preset = "default",
    init: Annotated[Opt[Path],
                    typer.Option(help="CorrMAE checkpoint (its encoder, channels, interaction are used)")] = None,
    partial_init: Annotated[bool, typer.Option(help="accept an --init that fills only part of the encoder")] = False,
    encoder: Annotated[Opt[str], typer.Option()] = None,
    interaction: Annotated[Opt[str], typer.Option(help="CorrFormer: shared (Eq. 9) | cross")] = None,
    channels: Annotated[Opt[int], typer.Option(min=4)] = None,
    steps: Annotated[Opt[int], typer.Option(min=1)] = None,
    batch: Annotated[Opt[int], typer.Option(min=1)] = None,
    lr: Annotated[Opt[float], typer.Option(min=0.0, help="at batch 32; scaled linearly")] = None,
    num_corr: Annotated[Opt[int], typer.Option(min=16, help="N: putative correspondences per sample")] = None,
    ess_beta: Annotated[Opt[float], typer.Option(min=0.0, help="β after the first 4 % of steps (paper 0.5)")] = None,
    workers: Annotated[Opt[int], typer.Option(min=0)] = None,
    epoch_batches: Annotated[Opt[int], typer.Option(min=1)] = None,
    resample: Annotated[Opt[bool], typer.Option("--resample/--no-resample")] = None,
    save_every: Annotated[Opt[int], typer.Option(min=1)] = None,
    seed: Annotated[int, typer.Option(min=0)] = 0,
    device: Annotated[str, typer.Option()] = "auto",
    resume: Annotated[bool, typer.Option()] = False,
    strict: Annotated[bool, typer.Option()] = False,
    quiet: Annotated[bool, typer.Option()] = False,
    select: Select = None,
    subset: Subset = None,
):
    """Fine-tune the iterative pruner on GT-labelled shards (optionally from a CorrMAE checkpoint)."""
    from .presets import finetune_conf

    if init is not None and not init.exists():
        fail(f"--init {init}: no such checkpoint")
    given = dict(init=init, partial_init=partial_init, encoder=encoder, interaction=interaction, channels=channels,
                 steps=steps, batch=batch, lr=lr, num_corr=num_corr, ess_beta=ess_beta, workers=workers,
                 epoch_batches=epoch_batches, resampled=resample, save_every=save_every, seed=seed, device=device,
                 resume=resume, strict=strict)
    _run(lambda: finetune_conf(preset, str(out), shards, subset=_subset(shards, select, subset, out), **given), quiet)


@app.command(name="eval")
def eval_cmd(
    shards: Shards,
    checkpoint: Annotated[Path, typer.Option(help="fine-tuned pruner checkpoint")],
    as_json: Annotated[bool, typer.Option("--json", help="print JSON (with per-pair errors)")] = False,
    device: Annotated[str, typer.Option()] = "auto",
    strict: Annotated[bool, typer.Option()] = False,
    allow_overlap: Annotated[bool, typer.Option(help="evaluate even on frames the checkpoint was trained on")] = False,
    subset: Subset = None,
):
    """Pose AUC@5/10/20 (DLT and RANSAC), P/R/F1 per source and overall, on data disjoint from training."""
    from dcorr.model.evaluate import evaluate, render

    if not checkpoint.exists():
        fail(f"--checkpoint {checkpoint}: no such file")
    try:
        rep = evaluate(str(checkpoint), tuple(shards), device, strict, str(subset) if subset else None, allow_overlap)
    except (FileNotFoundError, ValueError, RuntimeError) as e:
        fail(str(e))
    if as_json:
        typer.echo(json.dumps(rep, indent=2, sort_keys=True))
        return
    render(rep, checkpoint)


@app.command()
def ablate(
    source: Annotated[list[str], typer.Option("--source", "-s", help="pre-training sources (repeatable)")],
    matchers: Annotated[str, typer.Option(help="settings MATCHER[+FILTER] (FILTER: none, ransac, gt), e.g. "
                                         "sift-nn,sift-ratio,xfeat-lighterglue,lightglue-disk+ransac,sift-nn+gt")],
    finetune_source: Annotated[list[str], typer.Option("--finetune-source", help="fine-tuning sources (repeatable)")],
    eval_source: Annotated[list[str], typer.Option("--eval-source", help="held-out evaluation sources: other scenes")],
    out: Annotated[Path, typer.Option(help="ablation folder (resumable)")],
    preset: Preset = "default",
    seeds: Annotated[int, typer.Option(min=1, help="training seeds per cell (intervals need ≥ 2)")] = 1,
    steps: Annotated[Opt[int], typer.Option(min=1, help="pre-training steps per cell")] = None,
    finetune_steps: Annotated[Opt[int], typer.Option(min=1)] = None,
    encoder: Annotated[Opt[str], typer.Option()] = None,
    channels: Annotated[Opt[int], typer.Option(min=4)] = None,
    batch: Annotated[Opt[int], typer.Option(min=1)] = None,
    num_kept: Annotated[Opt[int], typer.Option(min=9, help="M: correspondences per pre-training sample")] = None,
    min_kept: Annotated[Opt[int], typer.Option(min=9, help="skip pre-training pairs with fewer")] = None,
    num_corr: Annotated[Opt[int], typer.Option(min=16, help="N: putatives per fine-tuning sample")] = None,
    max_pairs: Annotated[Opt[int], typer.Option(min=1, help="cap pairs per source in every build")] = None,
    gt_reference: Annotated[bool, typer.Option(help="add the GT-inlier row when pre-training data has GT")] = True,
    seed: Annotated[int, typer.Option(min=0)] = 0,
    eval_seed: Annotated[int, typer.Option(min=0, help="seed of the evaluation build")] = 1,
    device: Annotated[str, typer.Option()] = "auto",
    workers: Annotated[Opt[int], typer.Option(min=1, help="build processes")] = None,
    quiet: Annotated[bool, typer.Option()] = False,
):
    """Pre-train on each setting's correspondences, fine-tune and evaluate the same way: the outlier-level
    table (ablation.md / .json / .parquet, ablation_auc5.png) with paired bootstrap intervals."""
    from .ablate import AblateConf, main as run
    from .build import BuildError

    settings = tuple(s.strip() for s in matchers.split(",") if s.strip())
    conf = AblateConf(tuple(source), settings, tuple(finetune_source), tuple(eval_source), preset=preset, steps=steps,
                      finetune_steps=finetune_steps, encoder=encoder, channels=channels, batch=batch, num_kept=num_kept,
                      min_kept=min_kept, num_corr=num_corr, max_pairs=max_pairs, seed=seed, seeds=seeds,
                      eval_seed=eval_seed, gt_reference=gt_reference, device=device, workers=workers)
    try:
        md = run(conf, out, quiet=quiet)
    except (BuildError, ValueError, RuntimeError, FileNotFoundError) as e:
        fail(str(e))
    typer.echo(md.read_text())
    typer.echo(f"{md}")
