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
import math
import os
import shutil
import time
from dataclasses import asdict
from pathlib import Path

from dcorr.manifests.errors import DcorrError
from dcorr.model.conf import mix_ratio

from .conf import BASELINE, COPY_INIT, GT_REFERENCE, POSITIVE_CONTROL, SETTING_FILTERS, AblateConf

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
    from .spec import make_conf

    opts = {**preset(conf.preset).get("build", {}), **conf.build.get(split, {})}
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


def _pretrain_cell(out: Path, setting: str, seed: int, conf: AblateConf, data: dict, say, quiet: bool
                   ) -> tuple[dict, str | None]:
    """(what the row records of pre-training, the --init of its fine-tuning)."""
    from .ablate_report import data_outliers, pretrain_report, tail_loss

    if setting == BASELINE:
        return {}, None
    if setting == COPY_INIT:
        init = _untrained_init(out, conf, seed)
        return pretrain_report(init, data["eval"], conf), str(init)
    matcher, filt = parse_setting(setting)
    pre_data = data["pre"][matcher]  # built by the parent (`_run_cells`): never two builds of one folder at once
    row = {"matcher": matcher, "filter": filt, **data_outliers(pre_data, pretrain_on(filt), conf)}
    pre = out / "runs" / f"pre-{_slug(setting)}-s{seed}"
    say("pretrain")
    init = str(_train("pretrain", pre, pre_data, conf, seed, quiet, pretrain_on=pretrain_on(filt),
                      eval_shards=[str(data["eval"])]))
    row.update(tail_loss(pre), **pretrain_report(pre / "last.ckpt", data["eval"], conf, pre / "pretrain_eval.json"))
    return row, init


def _cell(out: Path, setting: str, seed: int, conf: AblateConf, data: dict, clock: _Clock, k: int,
          quiet: bool) -> dict:
    from dcorr.model.conf import EvalConf
    from dcorr.model.evaluate import evaluate

    from .ablate_report import eval_curve

    name = f"{setting} (seed {seed})"
    row: dict = {"setting": setting, "seed": seed}
    pre_row, init = _pretrain_cell(out, setting, seed, conf, data, lambda phase: clock.say(k, name, phase), quiet)
    row.update(pre_row)
    clock.say(k, name, "finetune")
    from .presets import values

    extra = {"init": init}
    if values("finetune", conf.preset, conf.train.get("finetune", {})).get("eval_every"):  # the preset's or given
        extra["eval_shards"] = [str(data["eval"])]
    ft = out / "runs" / f"ft-{_slug(setting)}-s{seed}"
    _train("finetune", ft, data["finetune"], conf, seed, quiet, **extra)
    clock.say(k, name, "eval")
    rep = evaluate(EvalConf(checkpoint=str(ft / "last.ckpt"), shards=(str(data["eval"]),), device=conf.device,
                            pose=conf.pose))
    row.update({k_: rep["overall"].get(k_) for k_ in EVAL_KEYS})
    row["pairs"] = [{k_: p[k_] for k_ in ("key", "ap", "f", "f_logit", "err_dlt", "err_ransac")} for p in rep["pairs"]]
    row["curve"] = eval_curve(ft)
    return row


def _settings(conf: AblateConf, pre_has_gt: bool) -> list[str]:
    """none, the copy-init control, the given arms, the GT reference and the positive control."""
    out = [BASELINE] + ([COPY_INIT] if conf.controls and conf.settings else []) + list(conf.settings)
    extra = ([GT_REFERENCE] if conf.gt_reference else []) + ([POSITIVE_CONTROL] if conf.controls else [])
    return out + [s for s in extra if pre_has_gt and s not in out]


def _check_config(out: Path, conf: AblateConf) -> None:
    cfg = json.loads(json.dumps(asdict(conf)))
    cfg_file = out / "ablate.json"
    if cfg_file.exists():
        old = json.loads(cfg_file.read_text())
        fixed = [k for k in cfg if k not in ("settings", "seeds", "control_seeds", "device", "workers", "jobs",
                                             "gt_reference", "controls", "endpoint")]
        if any(old.get(k) != cfg.get(k) for k in fixed):
            raise DcorrError(f"{out} holds an ablation with another config (only --matchers, --seeds, "
                             "--control-seeds and --endpoint may change); use a new --out")
    cfg_file.write_text(json.dumps(cfg, indent=2))


def _has_gt(data: Path) -> bool:
    from dcorr.manifests.reader import Dataset

    t = Dataset(data).manifests(["outlier_ratio_gt"])
    return t.num_rows > 0 and t["outlier_ratio_gt"].null_count < t.num_rows


def _prepare(conf: AblateConf, out: Path, quiet: bool) -> dict:
    (out / "cells").mkdir(parents=True, exist_ok=True)
    _check_config(out, conf)
    for s in conf.settings:
        parse_setting(s)
    data = {"finetune": _build(out / "data" / "finetune", conf.finetune_sources, "sift-nn", conf, "finetune",
                               conf.seed, quiet),
            "eval": _build(out / "data" / "eval", conf.eval_sources, "sift-nn", conf, "eval", conf.eval_seed, quiet)}
    first_pre = pretrain_data(out, conf.settings[0], conf, quiet) if conf.settings else None
    _check_disjoint(data["eval"], [data["finetune"]] + ([first_pre] if first_pre else []))
    data["pre_has_gt"] = first_pre is not None and _has_gt(first_pre)
    return data


def _cell_file(out: Path, setting: str, seed: int) -> Path:
    return out / "cells" / f"{_slug(setting)}-s{seed}.json"


def _cell_job(out: Path, setting: str, seed: int, conf: AblateConf, data: dict, k: int, n: int, quiet: bool) -> None:
    """One cell, written atomically (a cell exists only once complete): in this process or a pool's."""
    import torch

    if conf.jobs > 1:
        torch.set_num_threads(1)
    clock = _Clock(n, quiet)
    row = _cell(out, setting, seed, conf, data, clock, k, quiet)
    cell = _cell_file(out, setting, seed)
    tmp = cell.with_suffix(".tmp")
    tmp.write_text(json.dumps(row, indent=1))
    os.replace(tmp, cell)


def _seeds(conf: AblateConf, setting: str, n: int | None = None) -> list[int]:
    """The seeds a setting is trained with: --seeds, and for the positive control's two arms at least
    --control-seeds (the contrast the whole run is checked on may need more seeds than the others)."""
    k = n if n is not None else conf.seeds
    if setting in (GT_REFERENCE, POSITIVE_CONTROL):
        k = max(k, conf.control_seeds or 0)
    return [conf.seed + i for i in range(k)]


def _run_cells(conf: AblateConf, out: Path, settings: list[str], seeds: int | None, data: dict,
               quiet: bool) -> list[dict]:
    """Every (setting, seed) cell, reusing finished ones; --jobs J runs J cells at once (one thread
    each: small models use a core better one per process than two per model). seeds: how many per
    setting (None: --seeds), --control-seeds for the positive control's arms."""
    from .distribute import pool_map

    cells = [(s, seed) for s in settings for seed in _seeds(conf, s, seeds)]
    todo = [(s, seed) for s, seed in cells if not _cell_file(out, s, seed).exists()]
    data = {**data, "pre": dict(data.get("pre", {}))}
    for s in sorted({s for s, _ in todo} - {BASELINE, COPY_INIT}):  # builds and held-out checks before the pool
        root = pretrain_data(out, s, conf, quiet)
        _check_disjoint(data["eval"], [root])
        data["pre"][parse_setting(s)[0]] = root
    n = len(todo)
    pool_map(_cell_job, [(out, s, seed, conf, data, k + 1, n, quiet) for k, (s, seed) in enumerate(todo)], conf.jobs)
    return [json.loads(_cell_file(out, s, seed).read_text()) for s, seed in cells]


def main(conf: AblateConf, out: Path, quiet: bool = False) -> Path:
    """Run (or resume) the ablation; returns DIR/ablation.md."""
    from dcorr.manifests.output import local_out

    from .ablate_report import write_outputs

    out = local_out(out)
    data = _prepare(conf, out, quiet)
    settings = _settings(conf, data["pre_has_gt"])
    rows = _run_cells(conf, out, settings, None, data, quiet)
    return write_outputs(out, rows, conf.endpoint)


PILOT_SEEDS = 4  # σ from 2 seeds is too rough to plan with


def seeds_needed(sd_diff: float, delta: float, power: float = 0.8, alpha: float = 0.05, cap: int = 10_000) -> int:
    """Seeds for a paired two-sided t-test of a difference `delta` at `power`, when the per-seed paired
    difference has SD `sd_diff`: the smallest S with (t₁₋α/₂,S−1 + t_power,S−1) · sd / √S ≤ Δ."""
    from scipy import stats

    if not sd_diff > 0:
        return 2
    for S in range(2, cap):
        if (stats.t.ppf(1 - alpha / 2, S - 1) + stats.t.ppf(power, S - 1)) * sd_diff / math.sqrt(S) <= delta:
            return S
    return cap


def _pilot_arms(data: dict) -> tuple[list[str], str]:
    if data["pre_has_gt"]:
        return [GT_REFERENCE, POSITIVE_CONTROL], "the positive control (100 % outliers − GT inliers)"
    return [BASELINE], "one arm's seed-to-seed spread (√2 σ; no GT for a paired contrast)"


def pilot(conf: AblateConf, out: Path, delta: float, quiet: bool = False) -> str:
    """Train ≥ 4 seeds of the arms of the main contrast (GT inliers and the positive control when the
    pre-training data has GT), estimate the SD of their per-seed paired difference — what the main
    contrasts' intervals are made of — and say how many seeds resolve `delta` (endpoint points). The
    pilot's cells are the main run's first ones."""
    import numpy as np

    from .ablate_report import endpoint_value

    out = Path(out)
    data = _prepare(conf, out, quiet)
    arms, what = _pilot_arms(data)
    seeds = [conf.seed + k for k in range(max(PILOT_SEEDS, conf.seeds))]
    rows = _run_cells(conf, out, arms, len(seeds), data, quiet)
    v = {a: [endpoint_value(r, conf.endpoint) for r in rows if r["setting"] == a] for a in arms}
    diff = np.subtract(v[arms[1]], v[arms[0]]) if len(arms) == 2 else np.sqrt(2) * (np.asarray(v[arms[0]]) -
                                                                                    np.mean(v[arms[0]]))
    sd = float(np.std(diff, ddof=1))
    scale = 100.0  # endpoints are fractions, shown in points
    lines = [f"pilot: {conf.endpoint} over seeds {seeds[0]}..{seeds[-1]} (n = {rows[0]['n_pairs']} evaluation pairs)"]
    lines += [f"  {a}: " + ", ".join(f"{x * scale:.2f}" for x in v[a]) + f"  (SD {np.std(v[a], ddof=1) * scale:.2f})"
              for a in arms]
    if len(arms) == 2:
        lines.append(f"paired difference ({arms[1]} − {arms[0]}): mean {np.mean(diff) * scale:+.2f}, "
                     f"SD {sd * scale:.2f} points")
    lines.append(f"SD of the contrast, from {what}: {sd * scale:.2f} points ({len(seeds)} seeds)")
    for dd in sorted({delta, delta / 2, 2 * delta}):
        lines.append(f"  Δ = {dd:.2f} points at 80 % power: ≈ {seeds_needed(sd, dd / scale)} seeds per arm")
    return "\n".join(lines)


__all__ = ["AblateConf", "PILOT_SEEDS", "main", "parse_setting", "pilot", "seeds_needed"]
