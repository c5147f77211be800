"""The ablation's numbers and outputs: the input outlier level CorrMAE actually read, per-seed
endpoint values, per-arm means with 95 % intervals over seeds, paired Δ vs no pre-training and vs
the GT-inlier row (intervals.py), Spearman's ρ between input outlier ratio and the endpoint, and
ablation.md / .json / .parquet, ablation_<endpoint>.png (and ablation_curves.png with --eval-every).
"""
from __future__ import annotations

import json
from collections import defaultdict
from pathlib import Path

import numpy as np

from dcorr.model.metrics import oanet_map, pose_auc

from .conf import BASELINE, COPY_INIT, GT_REFERENCE, POSITIVE_CONTROL
from .intervals import seeds_needed, spearman, t95, t_interval

PER_PAIR = {"ap": "ap", "f1": "f", "f1_logit": "f_logit"}  # endpoint → the per-pair record it averages
THRESH = {"5": 0, "10": 1, "20": 2}
NAMES = {BASELINE: "no pre-training", COPY_INIT: "no pre-training, copy-init", GT_REFERENCE: "GT inliers "
         "(sift-nn putatives)", POSITIVE_CONTROL: "100 % outliers (sift-nn putatives; positive control)"}


def _mean(vals):
    vals = [v for v in vals if v is not None and np.isfinite(v)]
    return float(np.mean(vals)) if vals else None


LAST_K = 3  # the default endpoint: the mean of the last K evaluation points of a fine-tuning run (--eval-every)


def _final_value(row: dict, endpoint: str) -> float:
    pairs = row["pairs"]
    if endpoint in PER_PAIR:
        return _mean(p[PER_PAIR[endpoint]] for p in pairs) or 0.0
    kind, ransac = endpoint.split("_")[0], endpoint.endswith("_ransac")  # auc5 | map20 | auc5_ransac …
    errs = [p["err_ransac" if ransac else "err_dlt"] for p in pairs]
    t = THRESH["".join(ch for ch in kind if ch.isdigit())]
    return (pose_auc(errs) if kind.startswith("auc") else oanet_map(errs))[t]


def endpoint_steps(row: dict, endpoint: str, window=None) -> list[int]:
    """The fine-tuning steps the endpoint averages: those of the evaluations in `window` (LO, HI) —
    fixed before the main run from the pilot —, or the last LAST_K ([] without --eval-every: then
    the final checkpoint's evaluation decides)."""
    pts = [p for p in row.get("curve") or [] if p.get(endpoint) is not None]
    if window is not None:
        return [p["step"] for p in pts if window[0] <= p["step"] <= window[1]]
    return [p["step"] for p in pts[-LAST_K:]] if len(pts) >= LAST_K else []


def endpoint_value(row: dict, endpoint: str, window=None) -> float:
    """One cell's value of `endpoint`: the mean over its evaluations at `endpoint_steps` (same pairs,
    same N), so one noisy step does not decide; the final evaluation when there are none."""
    steps = endpoint_steps(row, endpoint, window)
    if not steps:
        return _final_value(row, endpoint)
    return float(np.mean([p[endpoint] for p in row["curve"] if p["step"] in steps and p.get(endpoint) is not None]))


def seed_values(cells: list[dict], endpoint: str, window=None) -> dict[int, float]:
    """Per pre-training seed, the endpoint averaged over its fine-tuning seeds (nested design: the
    pre-training seed is the unit of replication, the fine-tuning seeds within it are averaged)."""
    by: dict[int, list[float]] = defaultdict(list)
    for c in cells:
        by[c["seed"]].append(endpoint_value(c, endpoint, window))
    return {s: float(np.mean(v)) for s, v in sorted(by.items())}


def pretrain_report(ckpt: Path, eval_root: Path, conf, saved: Path | None = None) -> dict:
    """The arm's held-out reconstruction beside the trivial predictors (pretrain_eval.json, or scored
    here for the untrained copy-init model): model, copy_nearest, local_affine and the ratio."""
    if saved is not None and saved.exists():
        rep = json.loads(saved.read_text())
    else:
        from dcorr.model.checkpoint import load_checkpoint
        from dcorr.model.conf import CorrMAEConf, LoaderConf
        from dcorr.model.corrmae import CorrMAE
        from dcorr.model.pretrain_eval import HeldOut

        from .presets import values

        ck = load_checkpoint(ckpt)
        mae = CorrMAEConf(**{k: v for k, v in ck["config"]["mae"].items() if k in CorrMAEConf.__dataclass_fields__})
        model = CorrMAE(mae)
        model.load_state_dict(ck["model"])
        v = values("pretrain", conf.preset, conf.train.get("pretrain", {}))
        rep = HeldOut([str(eval_root)], LoaderConf(num_kept=v["num_kept"], min_kept=v["min_kept"]), mae).report(
            model, "cpu")
    return {"rec": rep["model"], "rec_copy_nearest": rep["copy_nearest"], "rec_local_affine": rep["local_affine"],
            "rec_over_copy": rep.get("model_over_copy_nearest")}


def data_outliers(root: Path, pretrain_on: str, conf) -> dict:
    """What CorrMAE reads of a pre-training dataset under `pretrain_on`, measured by running the
    loader's transform over every sample: mean share of GT-false among the chosen labelled
    correspondences (primary label) and of epipolar outliers (the paper's label), the chosen count,
    and the putatives' own outlier ratio (manifests)."""
    from dcorr.manifests.codec import decode_sample
    from dcorr.manifests.geometry import EPI_TH, primary_inliers, primary_labelled
    from dcorr.manifests.reader import Dataset, read_tar
    from dcorr.model.conf import LoaderConf
    from dcorr.model.transforms import Transform

    from .presets import values

    v = values("pretrain", conf.preset, conf.train.get("pretrain", {}))
    tf = Transform(LoaderConf(mode="pretrain", pretrain_on=pretrain_on, num_kept=v["num_kept"],
                              min_kept=v["min_kept"], seed=conf.seed))
    gt, epi, n = [], [], []
    ds = Dataset(root)
    for shard in ds.shards():
        for raw in read_tar(shard):
            s = decode_sample(raw)
            got = tf(s)
            if got is None:
                continue
            idx = got["index"].numpy()
            true, lab = primary_inliers(s), primary_labelled(s)
            if true is not None and lab[idx].any():
                gt.append(float(1 - true[idx][lab[idx]].mean()))
            if "gt_err" in s:
                epi.append(float((s["gt_err"][idx] >= EPI_TH).mean()))
            n.append(len(idx))
    t = ds.manifests(["status", "outlier_ratio_gt", "outlier_ratio_epi"]).to_pylist()
    ok = [r for r in t if r["status"] == "ok"]
    return {"pairs": len(n), "input_outlier_gt": _mean(gt), "input_outlier_epi": _mean(epi),
            "mean_input_matches": _mean(n), "putative_outlier_gt": _mean(r["outlier_ratio_gt"] for r in ok),
            "putative_outlier_epi": _mean(r["outlier_ratio_epi"] for r in ok), "skipped": dict(tf.skips)}


def tail_loss(run: Path, frac: float = 0.1) -> dict:
    rows = [r for r in (json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()) if "loss" in r]
    tail = rows[-max(1, int(len(rows) * frac)):]
    rec = [r["rec_a"] + r["rec_b"] for r in tail if "rec_a" in r]
    return {"pretrain_loss": float(np.mean([r["loss"] for r in tail])),
            "pretrain_rec": float(np.mean(rec)) if rec else None}


def eval_curve(run: Path) -> list[dict]:
    """--eval-every rows of a fine-tuning run: [{'step', 'ap', …}]."""
    p = run / "metrics.jsonl"
    if not p.exists():
        return []
    return [{"step": r["step"], **r["eval"]} for r in map(json.loads, p.read_text().splitlines()) if "eval" in r]


CONTRASTS = (("vs_gt", GT_REFERENCE), ("vs_none", BASELINE), ("vs_copy", COPY_INIT))


def _arm(cells: list[dict], endpoint: str, window=None) -> dict:
    cells = sorted(cells, key=lambda c: (c["seed"], c.get("finetune_seed", c["seed"])))
    per = seed_values(cells, endpoint, window)
    m, lo, hi = t_interval(list(per.values()))
    row = {k: v for k, v in cells[0].items() if k not in ("pairs", "seed", "curve", "finetune_seed")
           and not isinstance(v, float)}
    for k in ("input_outlier_gt", "input_outlier_epi", "putative_outlier_gt", "putative_outlier_epi",
              "mean_input_matches"):
        row[k] = cells[0].get(k)
    for k in ("ap", "f1", "f1_logit", "auc5", "auc20", "auc5_ransac", "auc20_ransac", "map5", "pretrain_loss", "rec",
              "rec_copy_nearest", "rec_local_affine", "rec_over_copy"):
        row[k] = _mean(c.get(k) for c in cells)
    row.update(seeds=len(per), finetune_seeds=len(cells) // max(1, len(per)), eval_pairs=len(cells[0]["pairs"]),
               endpoint=endpoint, value=m, value_lo=lo, value_hi=hi, per_seed=list(per.values()),
               seed_list=list(per), endpoint_steps=endpoint_steps(cells[0], endpoint, window))
    return row


def _paired(r: dict, ref: dict) -> list[float]:
    a = dict(zip(r["seed_list"], r["per_seed"], strict=True))
    b = dict(zip(ref["seed_list"], ref["per_seed"], strict=True))
    return [a[k] - b[k] for k in sorted(set(a) & set(b))]


def _contrast(r: dict, ref: dict, name: str) -> None:
    """Δ of arm r against arm ref over the pre-training seeds both have (paired: same data order and pairs)."""
    d = _paired(r, ref)
    m, lo, hi = t_interval(d)
    r.update({name: m, f"{name}_lo": lo, f"{name}_hi": hi, f"{name}_half": (hi - lo) / 2, f"{name}_seeds": len(d),
              f"{name}_sd": float(np.std(d, ddof=1)) if len(d) > 1 else None})


def summarise_rows(cells: list[dict], endpoint: str, window=None) -> tuple[list[dict], dict]:
    """One row per setting (endpoint mean and interval over pre-training seeds; Δ vs the GT-inlier
    arm and vs both no-pre-training rows, each paired by seed), and the outlier curve's test."""
    by = defaultdict(list)
    for c in cells:
        by[c["setting"]].append(c)
    rows = {s: _arm(cs, endpoint, window) for s, cs in by.items()}
    for s, r in rows.items():
        for name, ref in CONTRASTS:
            if ref in rows and ref != s:
                _contrast(r, rows[ref], name)
    return list(rows.values()), outlier_curve(rows)


def outlier_curve(rows: dict) -> dict:
    """The paper's direction, tested at the run's seed count: per pre-training seed, the least-squares
    slope of the endpoint on the input outlier ratio over the pre-trained arms, then the 95 %
    t-interval of the mean slope over seeds (not a bootstrap, which undercovers at 4 seeds); Spearman's
    ρ of the arm means is descriptive only. And adjacent arms (by outlier ratio) paired by seed, each
    with the seeds its measured Δ would need at 80 % power."""
    pre = sorted((r for s, r in rows.items() if s not in (BASELINE, COPY_INIT) and r.get("input_outlier_gt")
                  is not None), key=lambda r: r["input_outlier_gt"])
    out = {"arms": len(pre), "slope": None, "lo": None, "hi": None, "seeds": 0, "rho": None, "adjacent": []}
    if len(pre) < 3:
        return out
    common = sorted(set.intersection(*(set(r["seed_list"]) for r in pre)))
    x = np.array([r["input_outlier_gt"] for r in pre])
    slopes = [float(np.polyfit(x, [dict(zip(r["seed_list"], r["per_seed"], strict=True))[s] for r in pre], 1)[0])
              for s in common]
    m, lo, hi = t_interval(slopes)
    out.update(slope=m, lo=lo, hi=hi, seeds=len(common), rho=spearman(x, [r["value"] for r in pre]))
    for a, b in zip(pre, pre[1:], strict=False):
        d = _paired(b, a)
        dm, dlo, dhi = t_interval(d)
        sd = float(np.std(d, ddof=1)) if len(d) > 1 else float("nan")
        out["adjacent"].append({"from": a["setting"], "to": b["setting"], "delta": dm, "lo": dlo, "hi": dhi,
                                "seeds": len(d), "sd": sd, "resolved": bool(np.isfinite(dlo) and (dlo > 0 or dhi < 0)),
                                "seeds_needed": seeds_needed(sd, abs(dm)) if np.isfinite(sd) and dm else None})
    return out


def _one_sided(r: dict | None, key: str, direction: int) -> dict | None:
    """A contrast tested one-sided in its known direction (+1: above 0, −1: below): the 95 % bound on
    that side over the pre-training seeds; it separates when the bound excludes 0."""
    if r is None or len(r["_paired_" + key]) < 2:
        return None
    d = r["_paired_" + key]
    m, sd, n = float(np.mean(d)), float(np.std(d, ddof=1)), len(d)
    bound = m - direction * t95(n - 1) * sd / np.sqrt(n)
    lo, hi = (bound, None) if direction > 0 else (None, bound)
    return {"delta": m, "lo": lo, "hi": hi, "seeds": n, "sd": sd, "direction": "> 0" if direction > 0 else "< 0",
            "separates": bool(direction * bound > 0)}


def positive_control(rows: list[dict]) -> dict | None:
    """The positive control: Δ (100 % outliers − GT inliers), one-sided (the planted effect lowers the
    endpoint), and whether its bound excludes 0."""
    return _one_sided(_with_pairs(rows, POSITIVE_CONTROL, GT_REFERENCE, "vs_gt"), "vs_gt", -1)


def pretraining_contrast(rows: list[dict], cells: list[dict] | None = None, endpoint: str = "ap",
                         window=None) -> dict | None:
    """The paper's own contrast: Δ (GT-inlier pre-training − no pre-training), one-sided (> 0); on
    `window` (--transfer-steps: where initialisation matters) when given, else the rows' endpoint."""
    if window is not None and cells is not None:
        rows = [_arm([c for c in cells if c["setting"] == s], endpoint, window) for s in (GT_REFERENCE, BASELINE)
                if any(c["setting"] == s for c in cells)]
    out = _one_sided(_with_pairs(rows, GT_REFERENCE, BASELINE, "vs_none"), "vs_none", +1)
    if out is not None:
        out["steps"] = next((r["endpoint_steps"] for r in rows if r["setting"] == GT_REFERENCE), [])
    return out


def _with_pairs(rows: list[dict], arm: str, ref: str, key: str) -> dict | None:
    by = {r["setting"]: r for r in rows}
    if arm not in by or ref not in by:
        return None
    return {**by[arm], "_paired_" + key: _paired(by[arm], by[ref])}


def _pts(v, lo=None, hi=None) -> str:
    if v is None or not np.isfinite(v):
        return "–"
    if lo is None or not np.isfinite(lo):
        return f"{100 * v:.2f}"
    return f"{100 * v:.2f} [{100 * lo:.2f}, {100 * hi:.2f}]"


def _delta(r: dict, name: str | None) -> str:
    """Δ [lo, hi] in points of r's contrast `name` (None: r holds delta, lo, hi itself)."""
    keys = ("delta", "lo", "hi") if name is None else (name, f"{name}_lo", f"{name}_hi")
    if r.get(keys[0]) is None:
        return "–"
    v, lo, hi = (r[k] for k in keys)
    if not np.isfinite(lo):
        return f"{100 * v:+.2f} [–]"
    return f"{100 * v:+.2f} [{100 * lo:+.2f}, {100 * hi:+.2f}]"


def _ratio(v) -> str:
    return "–" if v is None or not np.isfinite(v) else f"{v:.2f}"


def _one_sided_text(c: dict) -> str:
    bound = f"≥ {100 * c['lo']:+.2f}" if c["lo"] is not None else f"≤ {100 * c['hi']:+.2f}"
    return (f"{100 * c['delta']:+.2f} points (one-sided 95 %: {bound}; {c['seeds']} pre-training seeds, "
            f"SD {100 * c['sd']:.2f})")


def contrast_line(pc: dict | None, endpoint: str) -> str:
    if pc is None:
        return "Pre-training contrast: not run (it needs GT on the pre-training data and --gt-reference)."
    at = f" at steps {pc['steps'][0]}–{pc['steps'][-1]}" if pc.get("steps") else ""
    head = (f"Pre-training contrast (GT-inlier pre-training − none, the paper's): Δ {endpoint}{at} "
            f"{_one_sided_text(pc)}")
    return head + (" — above 0: pre-training transfers." if pc["separates"] else
                   " — its bound does not exclude 0: this run does not show that pre-training helps.")


def control_line(pc: dict | None, endpoint: str) -> str:
    if pc is None:
        return "Positive control: not run (it needs GT on the pre-training data and --controls)."
    head = f"Positive control (100 % outliers − GT inliers, same putatives): Δ {endpoint} {_one_sided_text(pc)}"
    if pc["separates"]:
        return head + " — below 0: the instrument detects the planted effect."
    return head + (" — its bound does not exclude 0: this run cannot tell GT inliers from pure outliers, so it "
                   "cannot rank the other arms; the table below is not a ranking.")


def _curve_lines(curve: dict, e: str) -> list[str]:
    if curve["slope"] is None:
        return []
    lines = [f"\nOutlier curve ({curve['arms']} pre-trained arms, {curve['seeds']} pre-training seeds): slope of {e} "
             f"on the input outlier ratio {100 * curve['slope']:+.2f} points per unit [{100 * curve['lo']:+.2f}, "
             f"{100 * curve['hi']:+.2f}] (95 % t-interval of the per-seed slopes; negative: {e} falls as outliers "
             f"rise); Spearman's ρ of the arm means {curve['rho']:+.2f} (descriptive)."]
    for a in curve["adjacent"]:
        need = f"≈ {a['seeds_needed']} seeds would resolve it at 80 % power" if a["seeds_needed"] else "no Δ"
        lines.append(f"- {a['to']} − {a['from']}: {_delta(a, None)} ({'resolved' if a['resolved'] else need})")
    return lines


def markdown(rows: list[dict], curve: dict, endpoint: str, contrast: dict | None = None) -> str:
    e = endpoint
    lines = [contrast_line(contrast, e), "", control_line(positive_control(rows), e), ""]
    head = (f"| pre-training input | input outlier % (GT / epipolar) | held-out rec ÷ copy-nearest | seeds "
            f"| eval pairs | {e} [95 %] | AP | F1 | AUC@5° (DLT) | AUC@20° (DLT) | AUC@5° (robust) "
            f"| Δ {e} vs GT inliers [95 %] | Δ {e} vs none [95 %] | Δ {e} vs none, copy-init [95 %] |")
    lines += [head, "|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|"]
    for r in rows:
        name = NAMES.get(r["setting"], r["setting"])
        seeds = f"{r['seeds']}" + (f" × {r['finetune_seeds']}" if r.get("finetune_seeds", 1) > 1 else "")
        lines.append(f"| {name} | {_pts(r.get('input_outlier_gt'))} / {_pts(r.get('input_outlier_epi'))} "
                     f"| {_ratio(r.get('rec_over_copy'))} | {seeds} | {r['eval_pairs']} "
                     f"| {_pts(r['value'], r['value_lo'], r['value_hi'])} "
                     f"| {_pts(r['ap'])} | {_pts(r['f1'])} | {_pts(r['auc5'])} | {_pts(r['auc20'])} "
                     f"| {_pts(r['auc5_ransac'])} | {_delta(r, 'vs_gt')} | {_delta(r, 'vs_none')} "
                     f"| {_delta(r, 'vs_copy')} |")
    lines += _curve_lines(curve, e)
    steps = next((r["endpoint_steps"] for r in rows if r.get("endpoint_steps")), [])
    when = (f"the mean of the evaluations at fine-tuning steps {', '.join(map(str, steps))}, at the training N"
            if steps else "the final checkpoint's evaluation on every putative (no --eval-every)")
    lines.append(f"\nEndpoint: {e}, {when}, on the same evaluation pairs for every arm; AP, F1 and the AUCs "
                 "(the pruner's own weighted-eight-point Ê, DLT, and the robust estimator on its predicted inliers) "
                 "of the final checkpoint on every putative. Seeds: pre-training seeds (× fine-tuning seeds each, "
                 "averaged within a pre-training seed), the unit of replication; Δ: paired by pre-training seed, "
                 "95 % t-intervals; the two headline contrasts one-sided in their known direction. Held-out rec ÷ "
                 "copy-nearest: the arm's CorrMAE reconstruction loss on the evaluation split over that of copying "
                 "the nearest visible correspondence (< 1: better than the trivial predictor).")
    return "\n".join(lines) + "\n"


def write_outputs(out: Path, cells: list[dict], endpoint: str, window=None, transfer=None) -> Path:
    import pyarrow as pa
    import pyarrow.parquet as pq

    rows, curve = summarise_rows(cells, endpoint, window)
    contrast = pretraining_contrast(rows, cells, endpoint, transfer)
    flat = [{k: v for k, v in r.items() if not isinstance(v, list)} for r in rows]
    pq.write_table(pa.Table.from_pylist(flat), out / "ablation.parquet")
    doc = {"endpoint": endpoint, "endpoint_steps": list(window) if window else None,
           "transfer_steps": list(transfer) if transfer else None,
           "pretraining_contrast": contrast, "positive_control": positive_control(rows),
           "outlier_curve": curve, "rows": rows}
    (out / "ablation.json").write_text(json.dumps(doc, indent=2))
    md = out / "ablation.md"
    md.write_text(markdown(rows, curve, endpoint, contrast))
    plot(out / f"ablation_{endpoint}.png", rows, endpoint)
    if any(c.get("curve") for c in cells):
        plot_curves(out / "ablation_curves.png", cells)
    return md


def plot(path: Path, rows: list[dict], endpoint: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from .render import save_figure

    fig, ax = plt.subplots(figsize=(7.5, 4.8), dpi=100)
    pts = sorted((r for r in rows if r.get("input_outlier_gt") is not None), key=lambda r: r["input_outlier_gt"])
    xs = np.array([100 * r["input_outlier_gt"] for r in pts])
    ys = np.array([100 * r["value"] for r in pts])
    err = np.array([[100 * (r["value"] - r["value_lo"]) for r in pts],
                    [100 * (r["value_hi"] - r["value"]) for r in pts]])
    ax.errorbar(xs, ys, yerr=np.nan_to_num(err), fmt="o-", capsize=3, label=f"{endpoint} (95 % over seeds)")
    base = next((r for r in rows if r["setting"] == BASELINE), None)
    if base is not None:
        ax.axhline(100 * base["value"], ls=":", c="grey", label="no pre-training")
        if np.isfinite(base["value_lo"]):
            ax.axhspan(100 * base["value_lo"], 100 * base["value_hi"], color="grey", alpha=0.12)
    for r, x, y in zip(pts, xs, ys, strict=True):
        ax.annotate(r["setting"], (x, y), textcoords="offset points", xytext=(3, 8), fontsize=7)
    ax.set_xlabel("pre-training input outlier ratio (GT, as read) %")
    ax.set_ylabel(f"{endpoint} (points)")
    ax.set_title("CorrMAE pre-training input vs downstream endpoint")
    ax.legend(fontsize=7)
    fig.tight_layout()
    save_figure(fig, path)


def plot_curves(path: Path, cells: list[dict]) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from .render import save_figure

    fig, ax = plt.subplots(figsize=(7.5, 4.8), dpi=100)
    by = defaultdict(list)
    for c in cells:
        by[c["setting"]].append(c.get("curve") or [])
    for setting, curves in by.items():
        steps = sorted({p["step"] for cv in curves for p in cv})
        means = [_mean(p["ap"] for cv in curves for p in cv if p["step"] == s) for s in steps]
        ax.plot(steps, [100 * (m or 0) for m in means], "o-", ms=3, label=NAMES.get(setting, setting))
    ax.set_xlabel("fine-tuning step")
    ax.set_ylabel("AP on the evaluation split (points, mean over seeds)")
    ax.legend(fontsize=7)
    fig.tight_layout()
    save_figure(fig, path)
