"""`dcorr ablate`: the paper's "pre-training inputs from matchers of different outlier levels" table.

For each setting MATCHER[+FILTER] — filter `none` (CorrMAE sees the matcher's own putatives),
`ransac` (MAGSAC's kept set) or `gt` (the putatives true under the GT: the paper's CorrMAE† input) —
build pre-training shards → measure their input outlier ratio (primary GT label and the paper's
epipolar label) → pre-train the same encoder for the same budget → fine-tune on the same shards →
evaluate on the same held-out shards; plus a no-pre-training row and, whenever the pre-training data
has GT, a GT-inlier reference row (`sift-nn+gt`). Every cell is trained with each of `--seeds`
seeds; the report gives means and paired bootstrap 95 % intervals (ablate_report.py).

Fine-tuning and evaluation data are SIFT-NN putatives (2000, the field's standard) + RANSAC with GT
labels. The evaluation data must not share frames or scenes with the fine-tuning or pre-training
data (checked from the manifests; synthetic sources take scene seeds: synthetic:small@3).

Resumable: every finished (setting, seed) cell is DIR/cells/<setting>-s<seed>.json; builds and
training runs inside DIR are reused by the same calls that made them.
"""
from __future__ import annotations

import json
import os
import shutil
import time
from dataclasses import asdict, dataclass
from pathlib import Path

BASELINE = "none"  # the no-pre-training row
GT_REFERENCE = "sift-nn+gt"  # pre-training on GT inliers of the SIFT-NN putatives
FILTERS = ("none", "ransac", "gt")


@dataclass(frozen=True)
class AblateConf:
    sources: tuple[str, ...]  # pre-training sources
    settings: tuple[str, ...]  # MATCHER[+FILTER], e.g. sift-nn, sift-ratio, xfeat-lighterglue+ransac, sift-nn+gt
    finetune_sources: tuple[str, ...]
    eval_sources: tuple[str, ...]
    preset: str = "default"
    steps: int | None = None  # pre-training steps per cell (None: the preset's)
    finetune_steps: int | None = None
    encoder: str | None = None
    channels: int | None = None
    batch: int | None = None  # pre-training batch; fine-tuning uses the preset's (or this, when given)
    num_kept: int | None = None  # M for CorrMAE
    min_kept: int | None = None
    num_corr: int | None = None  # N for fine-tuning
    max_pairs: int | None = None  # per source, every build (None: the preset's)
    seed: int = 0  # data seed (builds) and first training seed
    seeds: int = 1  # training seeds per cell: seed, seed + 1, …
    eval_seed: int = 1
    gt_reference: bool = True  # add the GT-inlier row when the pre-training data has GT
    device: str = "auto"
    workers: int | None = None  # build processes


def parse_setting(s: str) -> tuple[str, str]:
    matcher, _, filt = s.partition("+")
    filt = filt or "none"
    if filt not in FILTERS:
        raise ValueError(f"setting {s!r}: the part after '+' is one of {', '.join(FILTERS)}")
    return matcher, filt


def _slug(s: str) -> str:
    return s.replace("+", "_")


def _given(conf: AblateConf) -> dict:
    return {k: v for k, v in asdict(conf).items() if v is not None}


def _max_pairs(conf: AblateConf) -> int | None:
    from .presets import preset

    return conf.max_pairs if conf.max_pairs is not None else preset(conf.preset)["max_pairs"]


def _build(out: Path, sources, matcher: str, filt: str, conf: AblateConf, seed: int, quiet: bool) -> Path:
    from .build import ExecConf, main
    from .spec import make_conf

    bconf = make_conf(sources, matcher=matcher, filter=filt, max_pairs=_max_pairs(conf), seed=seed)
    main(bconf, out, quiet=quiet, execution=ExecConf(workers=conf.workers,
                                                     device=conf.device))  # reuses a finished build
    return out


def _pretrain_data(out: Path, setting: str, conf: AblateConf, quiet: bool) -> Path:
    matcher, filt = parse_setting(setting)
    build_filter = "none" if filt == "gt" else filt  # +gt reads the GT-true putatives of the unfiltered build
    return _build(out / "data" / f"pre-{matcher}_{build_filter}", conf.sources, matcher, build_filter, conf, conf.seed,
                  quiet)


def _train(kind: str, out: Path, shards: Path, conf: AblateConf, seed: int, init: str | None, quiet: bool,
           pretrain_on: str = "kept") -> Path:
    from dcorr.model.train import train

    from .presets import finetune_conf, pretrain_conf

    last = out / "last.ckpt"
    if (out / "done.json").exists():
        return last
    resume = out.exists() and last.exists()  # an interrupted run: continue it exactly
    if out.exists() and not resume:
        shutil.rmtree(out)
    common = dict(seed=seed, device=conf.device, resume=resume)
    g = {k: v for k, v in _given(conf).items() if k not in common}
    if kind == "pretrain":
        tconf = pretrain_conf(conf.preset, str(out), (str(shards),), pretrain_on=pretrain_on, **g, **common)
    else:
        g = {**g, "steps": conf.finetune_steps}
        tconf = finetune_conf(conf.preset, str(out), (str(shards),), init=init, **g, **common)
    train(tconf, quiet=quiet)
    (out / "done.json").write_text("{}")
    return last


def _check_disjoint(ev: Path, train_roots: list[Path]) -> None:
    from dcorr.manifests.disjoint import check

    ov = check([str(r) for r in train_roots], [str(ev)])
    if ov.problem():
        raise ValueError(f"--eval-source is not held out: {ov.problem()}; give evaluation sources other scenes "
                         "(e.g. synthetic:small@3, another video)")


class _Clock:
    """'cell 2 of 5: sift-ratio (seed 0) — finetune', with an overall ETA from finished phases."""

    def __init__(self, n_cells: int, quiet: bool):
        self.n, self.quiet, self.t0, self.done = n_cells, quiet, time.perf_counter(), 0

    def say(self, k: int, name: str, phase: str) -> None:
        if self.quiet:
            return
        el = time.perf_counter() - self.t0
        eta = f", ETA ~{(el / self.done) * (self.n - self.done) / 60:.1f} min" if self.done else ""
        print(f"cell {k} of {self.n}: {name} — {phase} (elapsed {el / 60:.1f} min{eta})", flush=True)

    def cell_done(self) -> None:
        self.done += 1


def _cell(out: Path, setting: str, seed: int, conf: AblateConf, ft_data: Path, ev_data: Path, clock, k: int,
          quiet: bool) -> dict:
    from dcorr.model.evaluate import evaluate

    from .ablate_report import data_outliers, tail_loss

    name = f"{setting} (seed {seed})"
    row: dict = {"setting": setting, "seed": seed}
    init = None
    if setting != BASELINE:
        matcher, filt = parse_setting(setting)
        clock.say(k, name, "build")
        data = _pretrain_data(out, setting, conf, quiet)
        row.update(matcher=matcher, filter=filt, **data_outliers(data, filt))
        pre = out / "runs" / f"pre-{_slug(setting)}-s{seed}"
        clock.say(k, name, "pretrain")
        init = str(_train("pretrain", pre, data, conf, seed, None, quiet, "gt" if filt == "gt" else "kept"))
        row.update(tail_loss(pre))
    clock.say(k, name, "finetune")
    ft = _train("finetune", out / "runs" / f"ft-{_slug(setting)}-s{seed}", ft_data, conf, seed, init, quiet)
    clock.say(k, name, "eval")
    rep = evaluate(str(ft), (str(ev_data),), conf.device)
    row.update({k_: rep["overall"][k_] for k_ in ("n_pairs", "auc5", "auc10", "auc20", "auc5_ransac", "auc10_ransac",
                                                  "auc20_ransac", "precision", "recall", "f1")})
    row["pairs"] = [{k_: p[k_] for k_ in ("key", "err_dlt", "err_ransac", "f")} for p in rep["pairs"]]
    return row


def _settings(conf: AblateConf, pre_has_gt: bool) -> list[str]:
    out = [BASELINE, *conf.settings]
    if conf.gt_reference and pre_has_gt and GT_REFERENCE not in out:
        out.append(GT_REFERENCE)
    return out


def _check_config(out: Path, conf: AblateConf) -> None:
    cfg = json.loads(json.dumps(asdict(conf)))
    cfg_file = out / "ablate.json"
    if cfg_file.exists():
        old = json.loads(cfg_file.read_text())
        fixed = [k for k in cfg if k not in ("settings", "seeds", "device", "workers", "gt_reference")]
        if any(old.get(k) != cfg.get(k) for k in fixed):
            raise ValueError(f"{out} holds an ablation with another config (only --matchers and --seeds may change); "
                             "use a new --out")
    cfg_file.write_text(json.dumps(cfg, indent=2))


def _has_gt(data: Path) -> bool:
    from dcorr.manifests.reader import Dataset

    t = Dataset(data).manifests(["outlier_ratio_gt"])
    return t.num_rows > 0 and t["outlier_ratio_gt"].null_count < t.num_rows


def main(conf: AblateConf, out: Path, quiet: bool = False) -> Path:
    """Run (or resume) the ablation; returns DIR/ablation.md."""
    from .ablate_report import write_outputs

    out = Path(out)
    (out / "cells").mkdir(parents=True, exist_ok=True)
    _check_config(out, conf)
    for s in conf.settings:
        parse_setting(s)
    ft_data = _build(out / "data" / "finetune", conf.finetune_sources, "sift-nn", "ransac", conf, conf.seed, quiet)
    ev_data = _build(out / "data" / "eval", conf.eval_sources, "sift-nn", "ransac", conf, conf.eval_seed, quiet)
    first_pre = _pretrain_data(out, conf.settings[0], conf, quiet) if conf.settings else None
    _check_disjoint(ev_data, [ft_data] + ([first_pre] if first_pre else []))
    settings = _settings(conf, first_pre is not None and _has_gt(first_pre))
    seeds = [conf.seed + k for k in range(conf.seeds)]
    clock = _Clock(len(settings) * len(seeds), quiet)
    rows, k = [], 0
    for setting in settings:
        for seed in seeds:
            k += 1
            cell = out / "cells" / f"{_slug(setting)}-s{seed}.json"
            if not cell.exists():
                if setting != BASELINE:
                    _check_disjoint(ev_data, [_pretrain_data(out, setting, conf, quiet)])
                row = _cell(out, setting, seed, conf, ft_data, ev_data, clock, k, quiet)
                tmp = cell.with_suffix(".tmp")
                tmp.write_text(json.dumps(row, indent=1))
                os.replace(tmp, cell)  # a cell exists only once complete
            rows.append(json.loads(cell.read_text()))
            clock.cell_done()
    return write_outputs(out, rows, seed=conf.seed)


__all__ = ["AblateConf", "main", "parse_setting", "BASELINE", "GT_REFERENCE"]
