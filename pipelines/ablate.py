"""`dcorr ablate`: the paper's "pre-training inputs of different outlier levels" experiment.

Settings MATCHER[+FILTER]: the pre-training correspondences are MATCHER's putatives (one build per
matcher, MAGSAC recorded as its filter), and FILTER picks what CorrMAE reads of them —
    none   every putative (the matcher's own outlier level)
    ransac MAGSAC's kept set
    gt     the putatives true under the GT (the paper's CorrMAE† input)
    gt@R   a controlled mix: GT-true plus GT-false putatives at input outlier ratio R
so `sift-nn`, `sift-nn+ransac`, `sift-nn+gt` and `sift-nn+gt@0.25` differ in the outlier level and
nothing else (same keypoints, same pairs). Each is pre-trained with the same budget, fine-tuned on
the same shards (SIFT-NN putatives + GT) and evaluated on the same held-out shards, at the training
N, on the same N of every pair; plus a no-pre-training row and, when the pre-training data has GT,
the GT-inlier reference row (`sift-nn+gt`). Every cell is trained with each of `--seeds` seeds; the
report (ablate_report.py) gives the endpoint (`--endpoint`, default per-pair AP) per arm with a 95 %
interval over seeds, Δ vs no pre-training and vs GT with paired t-intervals, and the seeds a given
Δ needs (`--pilot`).

The evaluation data must not share frames or scenes with the fine-tuning or pre-training data
(checked from the manifests; synthetic sources take scene seeds: synthetic:small@3). Resumable: a
finished (setting, seed) cell is DIR/cells/<setting>-s<seed>.json; builds and runs are reused.
"""
from __future__ import annotations

import json
import os
import shutil
import time
from dataclasses import asdict
from pathlib import Path

from dcorr.manifests.errors import DcorrError
from dcorr.model.conf import mix_ratio

from .conf import BASELINE, COPY_INIT, GT_REFERENCE, POSITIVE_CONTROL, SETTING_FILTERS, AblateConf
from .intervals import seeds_needed

PRETRAIN_ON = {"none": "all", "ransac": "kept", "gt": "gt"}  # a setting's FILTER → what CorrMAE reads
EVAL_KEYS = ("n_pairs", "n_ap", "num_corr", "ap", "f1", "f1_of_means", "f1_logit", "precision", "recall", "auc5",
             "auc10", "auc20", "auc5_ransac", "auc10_ransac", "auc20_ransac", "map5", "map10", "map20")


def parse_setting(s: str) -> tuple[str, str]:
    matcher, _, filt = s.partition("+")
    filt = filt or "none"
    if filt not in SETTING_FILTERS and mix_ratio(filt) is None:
        raise DcorrError(f"setting {s!r}: the part after '+' is one of {', '.join(SETTING_FILTERS)} or gt@R "
                         "(0 ≤ R ≤ 1, e.g. gt@0.25)")
    return matcher, filt


def pretrain_on(filt: str) -> str:
    return PRETRAIN_ON.get(filt, filt)  # gt@R reads itself


def _slug(s: str) -> str:
    return s.replace("+", "_").replace("@", "-")


def _build(out: Path, sources, matcher: str, conf: AblateConf, split: str, seed: int, quiet: bool) -> Path:
    from .build import main
    from .conf import ExecConf
    from .presets import preset
    from .spec import load_spec, make_conf

    opts = {**preset(conf.preset).get("build", {}), **conf.build.get(split, {})}
    if split == "pretrain" and conf.spec:  # a mixture: its parts' options, the setting's matcher for every part
        bconf = load_spec(Path(conf.spec), matcher=matcher, filter="ransac", seed=seed, **opts)
    else:
        bconf = make_conf(sources, matcher=matcher, filter="ransac", seed=seed, **opts)
    main(bconf, out, quiet=quiet, execution=ExecConf(workers=conf.workers, device=conf.device))  # reuses a finished one
    return out


def pretrain_data(out: Path, setting: str, conf: AblateConf, quiet: bool) -> Path:
    matcher, _ = parse_setting(setting)
    return _build(out / "data" / f"pre-{matcher}", conf.sources, matcher, conf, "pretrain", conf.seed, quiet)


def _train(kind: str, out: Path, shards: Path, conf: AblateConf, seed: int, quiet: bool, **extra) -> Path:
    from dcorr.model.train import train

    from .presets import train_conf

    last = out / "last.ckpt"
    if (out / "done.json").exists():
        return last
    resume = out.exists() and last.exists()  # an interrupted run: continue it exactly
    if out.exists() and not resume:
        shutil.rmtree(out)
    given = {**conf.train.get(kind, {}), **extra, "seed": seed, "device": conf.device, "resume": resume}
    train(train_conf(kind, conf.preset, str(out), (str(shards),), given), quiet=quiet)
    (out / "done.json").write_text("{}")
    return last


def _check_disjoint(ev: Path, train_roots: list[Path]) -> None:
    from dcorr.manifests.disjoint import check

    ov = check([str(r) for r in train_roots], [str(ev)])
    if ov.problem():
        raise DcorrError(f"--eval-source is not held out: {ov.problem()}; give evaluation sources other scenes "
                         "(e.g. synthetic:small@3, another video)")


class _Clock:
    """'cell 2 of 5: sift-ratio (seed 0) — finetune (0.4 min into the cell)'."""

    def __init__(self, n_cells: int, quiet: bool):
        self.n, self.quiet, self.t0 = n_cells, quiet, time.perf_counter()

    def say(self, k: int, name: str, phase: str) -> None:
        if not self.quiet:
            el = time.perf_counter() - self.t0
            print(f"cell {k} of {self.n}: {name} — {phase} ({el / 60:.1f} min into the cell)", flush=True)


def _untrained_init(out: Path, conf: AblateConf, seed: int) -> Path:
    """The copy-init control's --init: the CorrMAE the pre-trained arms start from (same options, the
    seed's init), saved before any step: fine-tuning maps its encoder into every stage as it does a
    pre-trained one."""
    import torch

    from dcorr.model.checkpoint import save_checkpoint
    from dcorr.model.corrmae import CorrMAE
    from dcorr.model.train import _jsonable

    from .presets import train_conf

    path = out / "runs" / f"init-s{seed}" / "last.ckpt"
    if path.exists():
        return path
    tconf = train_conf("pretrain", conf.preset, str(path.parent), (), {**conf.train.get("pretrain", {}), "seed": seed})
    torch.manual_seed(seed)  # the trainer seeds rank 0 with the run's seed before it builds the model
    model = CorrMAE(tconf.mae)
    path.parent.mkdir(parents=True, exist_ok=True)
    save_checkpoint(path, model=model.state_dict(), step=0, config=_jsonable(tconf), kind="pretrain")
    return path


def pretrain_run(out: Path, setting: str, seed: int) -> Path:
    return out / "runs" / f"pre-{_slug(setting)}-s{seed}"


def _pre_job(out: Path, setting: str, seed: int, conf: AblateConf, data: dict, quiet: bool) -> None:
    """Phase 1, once per (pre-trained arm, pre-training seed): the CorrMAE run its fine-tunings start
    from (the copy-init control: the untrained model), before any fine-tuning reads it."""
    import torch

    if conf.jobs > 1:
        torch.set_num_threads(1)
    if setting == COPY_INIT:
        _untrained_init(out, conf, seed)
        return
    _, filt = parse_setting(setting)
    _train("pretrain", pretrain_run(out, setting, seed), data["pre"][parse_setting(setting)[0]], conf, seed, quiet,
           pretrain_on=pretrain_on(filt), eval_shards=[str(data["eval"])])


def _outliers(out: Path, setting: str, conf: AblateConf, data: dict) -> dict:
    """What the arm's CorrMAE reads of its pre-training data (measured once per arm, kept in runs/)."""
    from .ablate_report import data_outliers

    path = out / "runs" / f"read-{_slug(setting)}.json"
    if not path.exists():
        path.parent.mkdir(parents=True, exist_ok=True)
        matcher, filt = parse_setting(setting)
        tmp = path.with_suffix(".tmp")
        tmp.write_text(json.dumps({"matcher": matcher, "filter": filt,
                                   **data_outliers(data["pre"][matcher], pretrain_on(filt), conf)}))
        os.replace(tmp, path)
    return json.loads(path.read_text())


def _pretrain_row(out: Path, setting: str, seed: int, conf: AblateConf, data: dict) -> tuple[dict, str | None]:
    """(what the row records of pre-training, the --init of its fine-tuning)."""
    from .ablate_report import pretrain_report, tail_loss

    if setting == BASELINE:
        return {}, None
    if setting == COPY_INIT:
        init = _untrained_init(out, conf, seed)
        return pretrain_report(init, data["eval"], conf), str(init)
    pre = pretrain_run(out, setting, seed)
    row = {**json.loads((out / "runs" / f"read-{_slug(setting)}.json").read_text()), **tail_loss(pre),
           **pretrain_report(pre / "last.ckpt", data["eval"], conf, pre / "pretrain_eval.json")}
    return row, str(pre / "last.ckpt")


def finetune_seed(seed: int, k: int) -> int:
    """Fine-tuning seed k of pre-training seed `seed` (k = 0: the same seed, as unnested runs)."""
    return seed + 1000 * k


def _pose_options(conf: AblateConf) -> dict:
    """The ablation's estimator as fine-tuning options: its --eval-every curve scores poses the same way."""
    p = conf.pose
    return {"estimator": p.estimator, "pose_th": p.threshold, "pose_px": p.threshold_px, "pose_iters": p.max_iters}


def _cell(out: Path, setting: str, seed: int, k: int, conf: AblateConf, data: dict, clock: _Clock, n: int,
          quiet: bool) -> dict:
    from dcorr.model.conf import EvalConf
    from dcorr.model.evaluate import evaluate

    from .ablate_report import eval_curve
    from .presets import values

    fseed = finetune_seed(seed, k)
    row, init = _pretrain_row(out, setting, seed, conf, data)
    row.update(setting=setting, seed=seed, finetune_seed=fseed)
    clock.say(n, f"{setting} (seed {seed}, fine-tuning seed {fseed})", "finetune")
    extra = {"init": init, **{k_: v for k_, v in _pose_options(conf).items() if v is not None}}
    if values("finetune", conf.preset, conf.train.get("finetune", {})).get("eval_every"):  # the preset's or given
        extra["eval_shards"] = [str(data["eval"])]
    ft = out / "runs" / (f"ft-{_slug(setting)}-s{seed}" + ("" if k == 0 else f"-f{k}"))
    _train("finetune", ft, data["finetune"], conf, fseed, quiet, **extra)
    clock.say(n, f"{setting} (seed {seed}, fine-tuning seed {fseed})", "eval")
    rep = evaluate(EvalConf(checkpoint=str(ft / "last.ckpt"), shards=(str(data["eval"]),), device=conf.device,
                            pose=conf.pose, num_corr=0))  # every putative, as the field prunes (AP: the curve's N)
    row.update({k_: rep["overall"].get(k_) for k_ in EVAL_KEYS})
    row["pairs"] = [{k_: p[k_] for k_ in ("key", "ap", "f", "f_logit", "err_dlt", "err_ransac")} for p in rep["pairs"]]
    row["curve"] = eval_curve(ft)
    return row


def _settings(conf: AblateConf, pre_has_gt: bool) -> list[str]:
    """none, the copy-init control, the given arms, the GT reference and the positive control."""
    out = [BASELINE] + ([COPY_INIT] if conf.controls and conf.settings else []) + list(conf.settings)
    extra = ([GT_REFERENCE] if conf.gt_reference else []) + ([POSITIVE_CONTROL] if conf.controls else [])
    return out + [s for s in extra if pre_has_gt and s not in out]


# a resumed ablation may change these (its cells are reused)
CHANGEABLE = ("settings", "seeds", "control_seeds", "finetune_seeds", "device", "workers", "jobs", "gt_reference",
              "controls", "endpoint", "endpoint_steps", "transfer_steps")


def _check_config(out: Path, conf: AblateConf) -> None:
    cfg = json.loads(json.dumps(asdict(conf)))
    cfg_file = out / "ablate.json"
    if cfg_file.exists():
        old = json.loads(cfg_file.read_text())
        fixed = [k for k in cfg if k not in CHANGEABLE]
        if any(old.get(k) != cfg.get(k) for k in fixed):
            raise DcorrError(f"{out} holds an ablation with another config (only --matchers, --seeds, "
                             "--finetune-seeds, --control-seeds, --endpoint and --endpoint-steps may change); use a "
                             "new --out")
    cfg_file.write_text(json.dumps(cfg, indent=2))


def _has_gt(data: Path) -> bool:
    from dcorr.manifests.reader import Dataset

    t = Dataset(data).manifests(["outlier_ratio_gt"])
    return t.num_rows > 0 and t["outlier_ratio_gt"].null_count < t.num_rows


def _check_options(conf: AblateConf) -> None:
    """Every training option and the pre-training spec, checked before the first build (a typo in
    --lr-schedule used to be refused after three builds)."""
    from .presets import train_conf
    from .spec import load_spec

    for kind in ("pretrain", "finetune"):
        train_conf(kind, conf.preset, "unused", (), {**conf.train.get(kind, {}), "seed": conf.seed})
    for s in conf.settings:
        parse_setting(s)
    if conf.spec:
        load_spec(Path(conf.spec))


def _prepare(conf: AblateConf, out: Path, quiet: bool) -> dict:
    from dcorr.manifests.output import check_output

    _check_options(conf)
    check_output(out, "--out", [*conf.sources, *conf.finetune_sources, *conf.eval_sources], folder=True)
    (out / "cells").mkdir(parents=True, exist_ok=True)
    _check_config(out, conf)
    data = {"finetune": _build(out / "data" / "finetune", conf.finetune_sources, "sift-nn", conf, "finetune",
                               conf.seed, quiet),
            "eval": _build(out / "data" / "eval", conf.eval_sources, "sift-nn", conf, "eval", conf.eval_seed, quiet)}
    first_pre = pretrain_data(out, conf.settings[0], conf, quiet) if conf.settings else None
    _check_disjoint(data["eval"], [data["finetune"]] + ([first_pre] if first_pre else []))
    data["pre_has_gt"] = first_pre is not None and _has_gt(first_pre)
    return data


def _cell_file(out: Path, setting: str, seed: int, k: int = 0) -> Path:
    return out / "cells" / (f"{_slug(setting)}-s{seed}" + ("" if k == 0 else f"-f{k}") + ".json")


def _cell_job(out: Path, setting: str, seed: int, k: int, conf: AblateConf, data: dict, n: int, of: int,
              quiet: bool) -> None:
    """One fine-tuning cell, written atomically (a cell exists only once complete), here or in a pool."""
    import torch

    if conf.jobs > 1:
        torch.set_num_threads(1)
    row = _cell(out, setting, seed, k, conf, data, _Clock(of, quiet), n, quiet)
    cell = _cell_file(out, setting, seed, k)
    tmp = cell.with_suffix(".tmp")
    tmp.write_text(json.dumps(row, indent=1))
    os.replace(tmp, cell)


def _seeds(conf: AblateConf, setting: str, n: int | None = None, offset: int = 0) -> list[int]:
    """The pre-training seeds a setting is trained with: --seeds, and for the positive control's two
    arms at least --control-seeds; from conf.seed + offset (the pilot's: never the main run's)."""
    k = n if n is not None else conf.seeds
    if setting in (GT_REFERENCE, POSITIVE_CONTROL) and n is None:
        k = max(k, conf.control_seeds or 0)
    return [conf.seed + offset + i for i in range(k)]


def _run_cells(conf: AblateConf, out: Path, settings: list[str], seeds: int | None, data: dict,
               quiet: bool, offset: int = 0) -> list[dict]:
    """Every (setting, pre-training seed, fine-tuning seed) cell, reusing finished ones, in two phases
    so that no run is trained twice at once: the pre-training runs (once per arm and seed), then the
    fine-tunings (--finetune-seeds per pre-training seed). --jobs J runs J at a time, one thread each.
    seeds: pre-training seeds per setting (None: --seeds; --control-seeds for the control's arms)."""
    from .distribute import pool_map

    cells = [(s, seed, k) for s in settings for seed in _seeds(conf, s, seeds, offset)
             for k in range(conf.finetune_seeds)]
    todo = [c for c in cells if not _cell_file(out, *c).exists()]
    data = {**data, "pre": dict(data.get("pre", {}))}
    for s in sorted({s for s, _, _ in todo} - {BASELINE, COPY_INIT}):  # builds and held-out checks before the pools
        root = pretrain_data(out, s, conf, quiet)
        _check_disjoint(data["eval"], [root])
        data["pre"][parse_setting(s)[0]] = root
        _outliers(out, s, conf, data)
    pre = sorted({(s, seed) for s, seed, _ in todo if s != BASELINE})
    pool_map(_pre_job, [(out, s, seed, conf, data, quiet) for s, seed in pre], conf.jobs)
    pool_map(_cell_job, [(out, s, seed, k, conf, data, i + 1, len(todo), quiet)
                         for i, (s, seed, k) in enumerate(todo)], conf.jobs)
    return [json.loads(_cell_file(out, *c).read_text()) for c in cells]


def main(conf: AblateConf, out: Path, quiet: bool = False) -> Path:
    """Run (or resume) the ablation; returns DIR/ablation.md."""
    from dcorr.manifests.output import local_out

    from .ablate_report import write_outputs

    out = local_out(out)
    data = _prepare(conf, out, quiet)
    settings = _settings(conf, data["pre_has_gt"])
    rows = _run_cells(conf, out, settings, None, data, quiet)
    return write_outputs(out, rows, conf.endpoint, conf.endpoint_steps, conf.transfer_steps)


PILOT_SEEDS = 4  # σ from 2 seeds is too rough to plan with
PILOT_SEED_OFFSET = 100  # the pilot's pre-training seeds: never the main run's (its cells are not reused)


PILOT_CONTRASTS = ((GT_REFERENCE, BASELINE, "pre-training contrast (GT inliers − none)"),
                   (POSITIVE_CONTROL, GT_REFERENCE, "positive control (100 % outliers − GT inliers)"))


def pilot(conf: AblateConf, out: Path, delta: float, quiet: bool = False) -> str:
    """Train ≥ 4 pre-training seeds (from PILOT_SEED_OFFSET: never the main run's) of the arms of the two
    headline contrasts — no pre-training, GT inliers, 100 % outliers — each with --finetune-seeds,
    estimate the SD of each contrast's per-seed paired difference at the endpoint, and say how many
    pre-training seeds each needs at 80 % power (one-sided, its known direction), and a given `delta`."""
    import numpy as np

    from .ablate_report import seed_values

    out = Path(out)
    data = _prepare(conf, out, quiet)
    if not data["pre_has_gt"]:
        raise DcorrError("--pilot needs GT on the pre-training data (its contrasts are GT-inlier pre-training vs "
                         "none and vs 100 % outliers)")
    n = max(PILOT_SEEDS, conf.seeds)
    rows = _run_cells(conf, out, [BASELINE, GT_REFERENCE, POSITIVE_CONTROL], n, data, quiet, PILOT_SEED_OFFSET)
    v = {a: seed_values([r for r in rows if r["setting"] == a], conf.endpoint, conf.endpoint_steps)
         for a in (BASELINE, GT_REFERENCE, POSITIVE_CONTROL)}
    seeds = list(v[BASELINE])
    lines = [f"pilot: {conf.endpoint} over pre-training seeds {seeds[0]}..{seeds[-1]} × {conf.finetune_seeds} "
             f"fine-tuning seeds (n = {rows[0]['n_pairs']} evaluation pairs; endpoint steps "
             f"{conf.endpoint_steps or 'the last 3'})"]
    lines += [f"  {a}: " + ", ".join(f"{100 * x:.2f}" for x in v[a].values()) for a in v]
    for arm, ref, what in PILOT_CONTRASTS:
        d = np.subtract(list(v[arm].values()), list(v[ref].values()))
        m, sd = float(np.mean(d)), float(np.std(d, ddof=1))
        lines.append(f"{what}: Δ {100 * m:+.2f}, SD {100 * sd:.2f} points → "
                     f"{seeds_needed(sd, abs(m), sided=1)} pre-training seeds (one-sided, 80 %); Δ = {delta:.2f}: "
                     f"{seeds_needed(sd, delta / 100, sided=1)}")
    return "\n".join(lines)


__all__ = ["AblateConf", "PILOT_SEEDS", "PILOT_SEED_OFFSET", "main", "parse_setting", "pilot"]
