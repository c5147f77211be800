"""`dcorr ablate`: the paper's "pre-training inputs from matchers of different outlier levels" table.

For each setting MATCHER[+FILTER] (filter default `none`: CorrMAE then sees every putative match,
so the input outlier level is the matcher's own; `+ransac` pre-trains on MAGSAC's kept set):
  build pre-training shards → measure their GT / estimated outlier ratio → pre-train the same
  encoder (same steps, seed) → fine-tune on the same shards → evaluate on the same held-out shards;
plus a no-pre-training baseline (fine-tuned from scratch). Fine-tuning and evaluation data are
SIFT-NN putatives (2000, the field's standard) with GT labels; evaluation data is built with
`eval_seed` (≠ seed), so synthetic scenes give held-out trajectories.

Resumable: every finished cell is DIR/cells/<setting>.json (with the config that made it); builds and
training runs inside DIR are reused by the same calls that made them.
"""
from __future__ import annotations

import json
import os
import shutil
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

BASELINE = "none"  # the no-pre-training row


@dataclass(frozen=True)
class AblateConf:
    sources: tuple[str, ...]  # pre-training sources
    settings: tuple[str, ...]  # MATCHER[+FILTER], e.g. sift-nn, sift-ratio, xfeat-lighterglue+ransac
    finetune_sources: tuple[str, ...]
    eval_sources: tuple[str, ...]
    steps: int = 200  # pre-training steps per setting
    finetune_steps: int = 200
    encoder: str = "corrformer-small"
    channels: int = 128
    batch: int = 32
    num_kept: int = 512  # M for CorrMAE
    num_corr: int = 2000  # N for fine-tuning
    max_pairs: int | None = None  # per source, every build
    seed: int = 0
    eval_seed: int = 1
    device: str = "auto"
    workers: int | None = None  # build processes
    ess_start: int | None = None  # default: half of finetune_steps (the paper switches at 20k of 500k)


def parse_setting(s: str) -> tuple[str, str]:
    matcher, _, filt = s.partition("+")
    return matcher, filt or "none"


def _slug(s: str) -> str:
    return s.replace("+", "_")


def _build(out: Path, sources, matcher: str, filt: str, conf: AblateConf, seed: int, quiet: bool) -> Path:
    from .build import main
    from .spec import make_conf

    bconf = make_conf(sources, matcher=matcher, filter=filt, max_pairs=conf.max_pairs, seed=seed, device=conf.device)
    main(bconf, out, workers=conf.workers, quiet=quiet)  # resumes / reuses a finished build
    return out


def data_outliers(root: Path) -> dict:
    """The pre-training input's outlier level: over the kept set CorrMAE reads (all putatives under
    filter none), GT where labelled, and the estimate."""
    import pyarrow.dataset as ds

    t = ds.dataset(str(root / "manifests"), format="parquet").to_table(filter=ds.field("status") == "ok").to_pylist()
    if not t:
        raise RuntimeError(f"{root}: no ok pairs to pre-train on")
    filt = t[0]["filter"]

    def mean(vals):
        vals = [v for v in vals if v is not None]
        return float(np.mean(vals)) if vals else None

    gt_put = mean(r["outlier_ratio_gt"] for r in t)
    gt_in = gt_put if filt == "none" else mean(None if r["kept_precision_gt"] is None else 1 - r["kept_precision_gt"]
                                                for r in t)
    return {"pairs": len(t), "putative_outlier_gt": gt_put, "input_outlier_gt": gt_in,
            "putative_outlier_est": None if filt == "none" else mean(r["outlier_ratio_est"] for r in t),
            "mean_input_matches": float(np.mean([r["n_kept"] if filt != "none" else r["n_putative"] for r in t]))}


def _train(kind: str, out: Path, shards: Path, conf: AblateConf, init: str | None, quiet: bool) -> Path:
    from dcorr.model.corrmae import CorrMAEConf
    from dcorr.model.data import LoaderConf
    from dcorr.model.pruner import PrunerConf
    from dcorr.model.train import TrainConf, train

    last = out / "last.ckpt"
    if (out / "done.json").exists():
        return last
    if out.exists():  # an interrupted run: continue it exactly
        resume = last.exists()
        if not resume:
            shutil.rmtree(out)
    else:
        resume = False
    if kind == "pretrain":
        tconf = TrainConf(kind="pretrain", out=str(out), mae=CorrMAEConf(encoder=conf.encoder, channels=conf.channels),
                          steps=conf.steps, warmup=max(1, conf.steps // 10), save_every=max(1, conf.steps // 4),
                          seed=conf.seed, device=conf.device, resume=resume,
                          loader=LoaderConf(shards=(str(shards),), mode="pretrain", n=conf.num_kept, batch=conf.batch,
                                            min_kept=min(64, conf.num_kept // 4), seed=conf.seed))
    else:
        ess = conf.ess_start if conf.ess_start is not None else conf.finetune_steps // 2
        tconf = TrainConf(kind="finetune", out=str(out), pruner=PrunerConf(encoder=conf.encoder, channels=conf.channels),
                          steps=conf.finetune_steps, ess_start=ess, init=init, save_every=max(1, conf.finetune_steps // 4),
                          seed=conf.seed, device=conf.device, resume=resume,
                          loader=LoaderConf(shards=(str(shards),), mode="finetune", n=conf.num_corr, batch=conf.batch,
                                            seed=conf.seed))
    train(tconf, quiet=quiet)
    (out / "done.json").write_text("{}")
    return last


def _tail_loss(run: Path, frac: float = 0.1) -> dict:
    rows = [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]
    tail = rows[-max(1, int(len(rows) * frac)):]
    rec = [r["rec_a"] + r["rec_b"] for r in tail if "rec_a" in r]
    return {"pretrain_loss": float(np.mean([r["loss"] for r in tail])),
            "pretrain_rec": float(np.mean(rec)) if rec else None}


def main(conf: AblateConf, out: Path, quiet: bool = False) -> Path:
    """Run (or resume) the ablation; returns DIR/ablation.md."""
    from dcorr.model.evaluate import evaluate

    out = Path(out)
    (out / "cells").mkdir(parents=True, exist_ok=True)
    cfg = json.loads(json.dumps(asdict(conf)))
    cfg_file = out / "ablate.json"
    if cfg_file.exists():
        old = json.loads(cfg_file.read_text())
        common = ("sources", "finetune_sources", "eval_sources", "steps", "finetune_steps", "encoder", "channels",
                  "batch", "num_kept", "num_corr", "max_pairs", "seed", "eval_seed")
        if any(old.get(k) != cfg.get(k) for k in common):
            raise ValueError(f"{out} holds an ablation with another config (only --matchers may change); use a new --out")
    cfg_file.write_text(json.dumps(cfg, indent=2))
    ft_data = _build(out / "data" / "finetune", conf.finetune_sources, "sift-nn", "ransac", conf, conf.seed, quiet)
    ev_data = _build(out / "data" / "eval", conf.eval_sources, "sift-nn", "ransac", conf, conf.eval_seed, quiet)
    rows = []
    for setting in (BASELINE, *conf.settings):
        cell = out / "cells" / f"{_slug(setting)}.json"
        if cell.exists():
            rows.append(json.loads(cell.read_text()))
            continue
        row: dict = {"setting": setting}
        init = None
        if setting != BASELINE:
            matcher, filt = parse_setting(setting)
            data = _build(out / "data" / f"pre-{_slug(setting)}", conf.sources, matcher, filt, conf, conf.seed, quiet)
            row.update(matcher=matcher, filter=filt, **data_outliers(data))
            pre = out / "runs" / f"pre-{_slug(setting)}"
            init = str(_train("pretrain", pre, data, conf, None, quiet))
            row.update(_tail_loss(pre))
        else:
            row.update(matcher=None, filter=None, pairs=0, putative_outlier_gt=None, input_outlier_gt=None,
                       putative_outlier_est=None, mean_input_matches=None, pretrain_loss=None, pretrain_rec=None)
        ft = _train("finetune", out / "runs" / f"ft-{_slug(setting)}", ft_data, conf, init, quiet)
        rep = evaluate(str(ft), (str(ev_data),), conf.device)["overall"]
        row.update({k: rep[k] for k in ("n_pairs", "auc5", "auc10", "auc20", "auc5_ransac", "auc10_ransac",
                                        "auc20_ransac", "precision", "recall", "f1")})
        tmp = cell.with_suffix(".tmp")
        tmp.write_text(json.dumps(row, indent=2))
        os.replace(tmp, cell)  # a cell exists only once complete
        rows.append(row)
    return write_outputs(out, rows)


def write_outputs(out: Path, rows: list[dict]) -> Path:
    import pyarrow as pa
    import pyarrow.parquet as pq

    pq.write_table(pa.Table.from_pylist(rows), out / "ablation.parquet")
    (out / "ablation.json").write_text(json.dumps(rows, indent=2))
    pct = lambda v: "–" if v is None else f"{100 * v:.2f}"  # noqa: E731
    num = lambda v: "–" if v is None else f"{v:.4f}"  # noqa: E731
    lines = ["| pre-training input | input outlier % (GT) | putative outlier % (GT) | pre-training loss | AUC@5° | AUC@10° "
             "| AUC@20° | AUC@5° (RANSAC) | F1 |", "|---|---:|---:|---:|---:|---:|---:|---:|---:|"]
    for r in rows:
        name = "no pre-training" if r["setting"] == BASELINE else r["setting"]
        lines.append(f"| {name} | {pct(r['input_outlier_gt'])} | {pct(r['putative_outlier_gt'])} | {num(r['pretrain_loss'])} "
                     f"| {100 * r['auc5']:.2f} | {100 * r['auc10']:.2f} | {100 * r['auc20']:.2f} "
                     f"| {100 * r['auc5_ransac']:.2f} | {r['f1']:.3f} |")
    md = out / "ablation.md"
    md.write_text("\n".join(lines) + "\n")
    _plot(out / "ablation_auc5.png", rows)
    return md


def _plot(path: Path, rows: list[dict]) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4.5), dpi=100)
    pts = sorted((r for r in rows if r["input_outlier_gt"] is not None), key=lambda r: r["input_outlier_gt"])
    xs = [100 * r["input_outlier_gt"] for r in pts]
    base = [r for r in rows if r["setting"] == BASELINE]
    for key, style, label in (("auc5", "o-", "weighted 8-point"), ("auc5_ransac", "s--", "RANSAC on kept")):
        line, = ax.plot(xs, [100 * r[key] for r in pts], style, label=label)
        if base:
            ax.axhline(100 * base[0][key], ls=":", c=line.get_color(), label=f"no pre-training ({label})")
    for k, r in enumerate(pts):  # alternate label heights: nearby outlier levels would overlap
        ax.annotate(r["setting"], (xs[k], 100 * r["auc5_ransac"]), textcoords="offset points",
                    xytext=(3, 8 if k % 2 else -12), fontsize=7)
    ax.legend(fontsize=7)
    ax.set_xlabel("pre-training input outlier ratio (GT) %")
    ax.set_ylabel("AUC@5° %")
    ax.set_title("CorrMAE pre-training input vs downstream pose AUC")
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


__all__ = ["AblateConf", "main", "parse_setting"]
