"""`dcorr pretrain / finetune / eval / ablate`: thin commands whose options are generated from the
config dataclasses (`model/conf.py`, `pipelines/conf.py`) as `dcorr build`'s are. An option left
out takes the --preset's value (`presets.py`)."""
from __future__ import annotations

import inspect
import json
from dataclasses import replace
from pathlib import Path
from typing import Annotated, Optional

import typer

from .app import app, fail, local_out_path
from .conf import SPLITS, AblateConf, BuildConf
from .options import checked, collect, make, shown_default, typer_parameter
from .presets import options

P = inspect.Parameter
SHARDS = P("shard_args", P.KEYWORD_ONLY, annotation=Annotated[list[str], typer.Option(
    "--shards", help="dataset folders or URLs (s3://…), shard paths, globs, or pipe: (typed here only; never read "
    "from files) (repeatable)")])
PRESET = P("preset", P.KEYWORD_ONLY, default="default", annotation=Annotated[str, typer.Option(
    help="default | tiny (2 CPU cores, minutes) | cpu (CorrMAE learns on 2 cores) | paper (§4 of the paper)")])
QUIET = P("quiet", P.KEYWORD_ONLY, default=False, annotation=Annotated[bool, typer.Option(help="no progress bar")])
SELECT = P("select", P.KEYWORD_ONLY, default=None, annotation=Annotated[Optional[str], typer.Option(
    "--select", help="subset over the manifests of --shards dataset folders, e.g. "
    "'domain=indoor;outlier_gt=:0.9;count=1000;seed=0'")])
SUBSET = P("subset", P.KEYWORD_ONLY, default=None, annotation=Annotated[Optional[Path], typer.Option(
    "--subset", help="a subset file written by `dcorr select`")])


def _out(help_: str) -> P:
    return P("out", P.KEYWORD_ONLY, annotation=Annotated[Path, typer.Option("--out", help=help_,
                                                                            parser=local_out_path)])


def preset_default(cmd: str, o) -> str:
    """What an option of `cmd` is when not given: the default preset's value (which may differ from
    the config dataclass's), as --help and the docs' tables state it."""
    from .presets import values

    v = values(cmd, "default", {}).get(o.key, o.default) if cmd in ("pretrain", "finetune", "eval") else o.default
    return shown_default(replace(o, default=v))


def _shown(o, cmd: str | None = None) -> str:
    d = preset_default(cmd, o) if cmd else shown_default(o)
    if d in ("none", '""'):
        return ""
    return f" (default {d}" + (": the default preset's; --preset changes it)" if cmd in ("pretrain", "finetune")
                               else ")")


def _generated(opts, prefix: str = "", what: str = "", cmd: str | None = None) -> list[P]:
    """Typer parameters for options (default None: the preset's value); prefix renames (finetune_)."""
    out = []
    for o in opts:
        if not o.cli:
            continue
        key = prefix + o.key
        off = f"no-{key.replace('_', '-')}" if o.kind == "bool" and prefix else o.off
        out.append(typer_parameter(replace(o, key=key, off=off), default=None, help_suffix=what or _shown(o, cmd)))
    return out


def _subset(shards, select: Optional[str], subset: Optional[Path], out: Path) -> Optional[str]:
    """--select EXPR over dataset folders → OUT/subset.json (kept with the run); or a given --subset file."""
    if select and subset:
        fail("give --select or --subset, not both")
    if subset:
        if not subset.is_file():
            fail(f"--subset {subset}: {'not a regular file' if subset.exists() else 'no such file'}")
        return str(subset.resolve())
    if not select:
        return None
    from dcorr.manifests.select import parse, write_subset

    doc = write_subset(list(shards), parse(select), out / "subset.json", select)
    if not doc["pairs"]:
        fail(f"--select {select!r} matches no ok pairs in {list(shards)}")
    typer.echo(f"--select: {doc['pairs']} pairs in {len(doc['shards'])} shards → {out / 'subset.json'}")
    return str((out / "subset.json").resolve())


def _summary(conf) -> dict:
    arch = conf.mae if conf.kind == "pretrain" else conf.pruner
    size = {"M": conf.loader.num_kept} if conf.kind == "pretrain" else {"N": conf.loader.num_corr}
    steps = {"epochs": conf.epochs} if conf.epochs else {"steps": conf.steps}
    return {"encoder": arch.encoder, "interaction": arch.interaction, "channels": arch.channels, **steps,
            "batch": conf.loader.batch, **size, "lr": conf.lr}


def _train(cmd: str, kw: dict) -> None:
    from dcorr.model.train import train

    from .presets import train_conf

    shards, out, name, quiet = kw.pop("shard_args"), kw.pop("out"), kw.pop("preset"), kw.pop("quiet")
    subset = _subset(shards, kw.pop("select"), kw.pop("subset"), out)
    conf = train_conf(cmd, name, str(out), shards, kw, subset)
    if not quiet:
        typer.echo(f"preset {conf.preset}: " + json.dumps(_summary(conf)))
    last = train(conf, quiet=quiet)
    if conf.kind == "pretrain" and (out / "pretrain_eval.json").is_file():
        from dcorr.model.pretrain_eval import one_line

        typer.echo(one_line(json.loads((out / "pretrain_eval.json").read_text())))
    if conf.kind == "finetune" and conf.eval_every and conf.eval_shards:
        from .render import eval_curve_plot

        typer.echo(f"evaluation curve: {eval_curve_plot(out)}")
    typer.echo(f"checkpoint: {last}")


def pretrain(**kw):
    """Pre-train an encoder with CorrMAE (masked inlier reconstruction)."""
    _train("pretrain", kw)


def finetune(**kw):
    """Fine-tune the iterative pruner on GT-labelled shards (optionally from a CorrMAE checkpoint)."""
    _train("finetune", kw)


def eval_cmd(**kw):
    """Pose AUC@5/10/20 (DLT and RANSAC), AP, P/R/F1 per source and overall, on data disjoint from training,
    at the checkpoint's training N."""
    from dcorr.model.evaluate import evaluate

    from .presets import eval_conf
    from .render import eval_table

    shards, checkpoint = kw.pop("shard_args"), kw.pop("checkpoint")
    as_json, subset, proto = kw.pop("as_json"), kw.pop("subset"), kw.pop("protocol")
    conf = eval_conf(str(checkpoint), shards, kw, str(subset) if subset else None)
    if proto:
        from .benchmarks import protocol
        from .cli_bench import pose_given

        conf = replace(conf, pose=protocol(proto).pose_with(pose_given(kw)))
    rep = evaluate(conf)
    if as_json:
        typer.echo(json.dumps(rep, indent=2, sort_keys=True))
        return
    eval_table(rep, checkpoint)


ABLATE_TRAIN_SKIP = {"seed", "device", "resume", "init", "partial_init", "eval_shards", "workers", "estimator",
                     "pose_th", "pose_px", "pose_iters"}  # the estimator: the ablation's own options
ABLATE_BUILD = ("max_pairs", "gaps", "stride")  # build options an ablation sets per split


def ablation_train_options() -> tuple[list, list]:
    """(options for both stages, options both stages share: also offered as --finetune-KEY)."""
    pre = [o for o in options("pretrain") if o.key not in ABLATE_TRAIN_SKIP]
    ft = [o for o in options("finetune") if o.key not in ABLATE_TRAIN_SKIP]
    keys = {o.key for o in pre}
    union = pre + [o for o in ft if o.key not in keys]
    return union, [o for o in ft if o.key in keys]


def ablate(**kw):
    """Pre-train on each setting's correspondences, fine-tune and evaluate the same way: the outlier-level
    table (ablation.md / .json / .parquet, ablation_<endpoint>.png) with intervals over seeds."""
    from .ablate import main as run, pilot

    own = {o.key: kw.pop(o.key) for o in collect(AblateConf)}
    sources, spec = tuple(kw.pop("source") or ()), kw.pop("spec")
    if bool(sources) == bool(spec):
        fail("give the pre-training data as --source (repeatable) or --spec FILE.toml (a mixture), one of them")
    own = checked(collect(AblateConf), {k: v for k, v in own.items() if v is not None})  # LO:HI → a range …
    conf = make(AblateConf, own, sources=sources,
                spec=str(Path(spec).resolve()) if spec else None,
                settings=tuple(s.strip() for s in kw.pop("matchers").split(",") if s.strip()),
                finetune_sources=tuple(kw.pop("finetune_source")), eval_sources=tuple(kw.pop("eval_source")),
                preset=kw.pop("preset"), train=_stage_values(kw), build=_split_values(kw))
    out, quiet, do_pilot, delta = kw.pop("out"), kw.pop("quiet"), kw.pop("pilot"), kw.pop("delta")
    if do_pilot:
        typer.echo(pilot(conf, out, delta, quiet=quiet))
        return
    md = run(conf, out, quiet=quiet)
    typer.echo(md.read_text())
    typer.echo(f"{md}")


def _stage_values(kw: dict) -> dict:
    both, shared = ablation_train_options()
    pre_keys, ft_keys = {o.key for o in options("pretrain")}, {o.key for o in options("finetune")}
    vals = {o.key: kw.pop(o.key) for o in both}
    ft_only = {o.key: kw.pop("finetune_" + o.key) for o in shared}
    stages = {"pretrain": {k: v for k, v in vals.items() if v is not None and k in pre_keys},
              "finetune": {k: v for k, v in vals.items() if v is not None and k in ft_keys}}
    stages["finetune"].update({k: v for k, v in ft_only.items() if v is not None})
    return stages


def _split_values(kw: dict) -> dict:
    out: dict = {s: {} for s in SPLITS}
    for key in ABLATE_BUILD:
        v = kw.pop(key)
        for s in SPLITS:
            if v is not None:
                out[s][key] = v
        for s in ("finetune", "eval"):
            w = kw.pop(f"{s}_{key}")
            if w is not None:
                out[s][key] = w
    return out


def _build_option(key: str):
    return next(o for o in collect(BuildConf) if o.key == key)


def _ablate_signature() -> inspect.Signature:
    def opt(name, ann, default=P.empty):
        return P(name, P.KEYWORD_ONLY, default=default, annotation=ann)

    head = [
        opt("source", Annotated[Optional[list[str]], typer.Option("--source", "-s", help="pre-training sources "
                                                                  "(repeatable)")], None),
        opt("spec", Annotated[Optional[Path], typer.Option(help="pre-training sources as a TOML mixture (as dcorr "
                                                           "build --spec; every part matched with the setting's "
                                                           "matcher)")], None),
        opt("matchers", Annotated[str, typer.Option(help="settings MATCHER[+FILTER] (FILTER: none = every putative, "
                                                    "ransac = the kept set, gt = GT-true, gt@R = GT-true + GT-false at "
                                                    "outlier ratio R), e.g. sift-nn,sift-nn+ransac,sift-nn+gt@0.25")]),
        opt("finetune_source", Annotated[list[str], typer.Option("--finetune-source",
                                                                 help="fine-tuning sources (repeatable)")]),
        opt("eval_source", Annotated[list[str], typer.Option("--eval-source",
                                                             help="held-out evaluation sources: other scenes")]),
        _out("ablation folder (resumable)"), PRESET,
        opt("pilot", Annotated[bool, typer.Option(help="train 4 pre-training seeds (from --seed + 100: never the "
                                                  "main run's) of no pre-training, GT inliers and 100 % outliers, and "
                                                  "print each headline contrast's SD and the seeds it needs")], False),
        opt("delta", Annotated[float, typer.Option(min=1e-9, help="--pilot: the difference to resolve (endpoint "
                                                   "points)")], 1.0),
    ]
    own = _generated(collect(AblateConf))
    both, shared = ablation_train_options()
    train = _generated(both, what=" (training: both stages; default the preset's)") + \
        _generated(shared, "finetune_", " (fine-tuning only)")
    build = []
    for key in ABLATE_BUILD:
        o = _build_option(key)
        build += _generated([o], what=" (every build)") + _generated([o], "finetune_", " (fine-tuning build)") + \
            _generated([o], "eval_", " (evaluation build)")
    return inspect.Signature(head + own + train + build + [QUIET])


def _signature(cmd: str) -> inspect.Signature:
    head = [SHARDS, _out("run folder"), PRESET]
    return inspect.Signature(head + _generated(options(cmd), cmd=cmd) + [SELECT, SUBSET, QUIET])


def _eval_signature() -> inspect.Signature:
    head = [SHARDS, P("checkpoint", P.KEYWORD_ONLY, annotation=Annotated[Path, typer.Option(
        help="fine-tuned pruner checkpoint")]),
            P("as_json", P.KEYWORD_ONLY, default=False, annotation=Annotated[bool, typer.Option(
                "--json", help="print JSON (with per-pair errors)")]),
            P("protocol", P.KEYWORD_ONLY, default=None, annotation=Annotated[Optional[str], typer.Option(
                help="superglue | loftr | oanet | gluefactory: the robust estimator and threshold rule of a "
                "paper's code (--estimator / --pose-th / --pose-px override it)")])]
    return inspect.Signature(head + _generated(options("eval"), cmd="eval") + [SUBSET])


pretrain.__signature__ = _signature("pretrain")
finetune.__signature__ = _signature("finetune")
eval_cmd.__signature__ = _eval_signature()
ablate.__signature__ = _ablate_signature()
app.command()(pretrain)
app.command()(finetune)
app.command(name="eval")(eval_cmd)
app.command()(ablate)
