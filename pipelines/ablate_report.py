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
from .intervals import paired_interval, spearman_interval, t_interval

PER_PAIR = {"ap": "ap", "f1": "f", "f1_logit": "f_logit"}  # endpoint → the per-pair record it averages
THRESH = {"5": 0, "10": 1, "20": 2}
NAMES = {BASELINE: "no pre-training", COPY_INIT: "no pre-training, copy-init", GT_REFERENCE: "GT inliers "
         "(sift-nn putatives)", POSITIVE_CONTROL: "100 % outliers (sift-nn putatives; positive control)"}


def _mean(vals):
    vals = [v for v in vals if v is not None and np.isfinite(v)]
    return float(np.mean(vals)) if vals else None


LAST_K = 3  # the endpoint: the mean of the last K evaluation points of a fine-tuning run (--eval-every)


def _final_value(row: dict, endpoint: str) -> float:
    pairs = row["pairs"]
    if endpoint in PER_PAIR:
        return _mean(p[PER_PAIR[endpoint]] for p in pairs) or 0.0
    kind, ransac = endpoint.split("_")[0], endpoint.endswith("_ransac")  # auc5 | map20 | auc5_ransac …
    errs = [p["err_ransac" if ransac else "err_dlt"] for p in pairs]
    t = THRESH["".join(ch for ch in kind if ch.isdigit())]
    return (pose_auc(errs) if kind.startswith("auc") else oanet_map(errs))[t]


def endpoint_steps(row: dict, endpoint: str) -> list[int]:
    """The fine-tuning steps the endpoint averages: the last LAST_K evaluation points that carry it
    ([] without --eval-every: then the final checkpoint's evaluation decides)."""
    pts = [p for p in row.get("curve") or [] if p.get(endpoint) is not None]
    return [p["step"] for p in pts[-LAST_K:]] if len(pts) >= LAST_K else []


def endpoint_value(row: dict, endpoint: str) -> float:
    """One seed's value of `endpoint`: the mean over its last LAST_K evaluation points (same pairs, same
    N), so one noisy step does not decide; the final evaluation when the run has fewer points."""
    steps = endpoint_steps(row, endpoint)
    if not steps:
        return _final_value(row, endpoint)
    return float(np.mean([p[endpoint] for p in row["curve"] if p["step"] in steps and p.get(endpoint) is not None]))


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


def _arm(cells: list[dict], endpoint: str) -> dict:
    cells = sorted(cells, key=lambda c: c["seed"])
    vals = [endpoint_value(c, endpoint) for c in cells]
    m, lo, hi = t_interval(vals)
    row = {k: v for k, v in cells[0].items() if k not in ("pairs", "seed", "curve") and not isinstance(v, float)}
    for k in ("input_outlier_gt", "input_outlier_epi", "putative_outlier_gt", "putative_outlier_epi",
              "mean_input_matches"):
        row[k] = cells[0].get(k)
    for k in ("ap", "f1", "f1_logit", "auc5", "auc20", "auc5_ransac", "auc20_ransac", "map5", "pretrain_loss", "rec",
              "rec_copy_nearest", "rec_local_affine", "rec_over_copy"):
        row[k] = _mean(c.get(k) for c in cells)
    row.update(seeds=len(cells), eval_pairs=len(cells[0]["pairs"]), endpoint=endpoint, value=m, value_lo=lo,
               value_hi=hi, per_seed=vals, seed_list=[c["seed"] for c in cells],
               endpoint_steps=endpoint_steps(cells[0], endpoint))
    return row


def _contrast(r: dict, ref: dict, name: str) -> None:
    """Δ of arm r against arm ref over the seeds both have (paired: same data order and pairs)."""
    a = dict(zip(r["seed_list"], r["per_seed"], strict=True))
    b = dict(zip(ref["seed_list"], ref["per_seed"], strict=True))
    common = sorted(set(a) & set(b))
    d, lo, hi = paired_interval([a[k] for k in common], [b[k] for k in common])
    r.update({name: d, f"{name}_lo": lo, f"{name}_hi": hi, f"{name}_half": (hi - lo) / 2, f"{name}_seeds": len(common),
              f"{name}_sd": float(np.std([a[k] - b[k] for k in common], ddof=1)) if len(common) > 1 else None})


def summarise_rows(cells: list[dict], endpoint: str) -> tuple[list[dict], dict]:
    """One row per setting (endpoint mean and interval; Δ vs the GT-inlier arm, the primary contrast
    between pre-trained arms, and vs both no-pre-training rows, each paired by seed), and Spearman's ρ
    over the pre-trained rows."""
    by = defaultdict(list)
    for c in cells:
        by[c["setting"]].append(c)
    rows = {s: _arm(cs, endpoint) for s, cs in by.items()}
    for s, r in rows.items():
        for name, ref in CONTRASTS:
            if ref in rows and ref != s:
                _contrast(r, rows[ref], name)
    pre = [r for s, r in rows.items() if s not in (BASELINE, COPY_INIT) and r.get("input_outlier_gt") is not None]
    rho = {"rho": None, "lo": None, "hi": None, "arms": len(pre)}
    if len(pre) >= 3:
        S = min(r["seeds"] for r in pre)
        rho_v, lo, hi = spearman_interval([r["input_outlier_gt"] for r in pre], [r["per_seed"][:S] for r in pre])
        rho = {"rho": rho_v, "lo": lo, "hi": hi, "arms": len(pre)}
    return list(rows.values()), rho


def positive_control(rows: list[dict]) -> dict | None:
    """The positive control: Δ (100 % outliers − GT inliers) with its interval, and whether it separates."""
    pc = next((r for r in rows if r["setting"] == POSITIVE_CONTROL and r.get("vs_gt") is not None), None)
    if pc is None:
        return None
    lo, hi = pc["vs_gt_lo"], pc["vs_gt_hi"]
    separates = bool(np.isfinite(lo) and (lo > 0 or hi < 0))
    return {"delta": pc["vs_gt"], "lo": lo, "hi": hi, "seeds": pc["vs_gt_seeds"], "sd": pc.get("vs_gt_sd"),
            "separates": separates}


def _pts(v, lo=None, hi=None) -> str:
    if v is None or not np.isfinite(v):
        return "–"
    if lo is None or not np.isfinite(lo):
        return f"{100 * v:.2f}"
    return f"{100 * v:.2f} [{100 * lo:.2f}, {100 * hi:.2f}]"


def _delta(r: dict, name: str) -> str:
    if r.get(name) is None:
        return "–"
    v, lo, hi = r[name], r[f"{name}_lo"], r[f"{name}_hi"]
    if not np.isfinite(lo):
        return f"{100 * v:+.2f} [–]"
    return f"{100 * v:+.2f} [{100 * lo:+.2f}, {100 * hi:+.2f}]"


def _ratio(v) -> str:
    return "–" if v is None or not np.isfinite(v) else f"{v:.2f}"


def control_line(pc: dict | None, endpoint: str) -> str:
    if pc is None:
        return "Positive control: not run (it needs GT on the pre-training data and --controls)."
    head = (f"Positive control (100 % outliers − GT inliers, same putatives, {pc['seeds']} seeds): Δ {endpoint} "
            f"{100 * pc['delta']:+.2f} [{100 * pc['lo']:+.2f}, {100 * pc['hi']:+.2f}] points")
    if pc["separates"]:
        return head + " — its interval excludes 0: the instrument detects the planted effect."
    return head + (" — its interval contains 0: this run cannot tell GT inliers from pure outliers, so it "
                   "cannot rank the other arms; the table below is not a ranking.")


def markdown(rows: list[dict], rho: dict, endpoint: str) -> str:
    e = endpoint
    lines = [control_line(positive_control(rows), e), ""]
    head = (f"| pre-training input | input outlier % (GT / epipolar) | held-out rec ÷ copy-nearest | seeds "
            f"| eval pairs | {e} [95 %] | AP | F1 | AUC@5° | AUC@20° | AUC@5° (robust) "
            f"| Δ {e} vs GT inliers [95 %] | Δ {e} vs none [95 %] | Δ {e} vs none, copy-init [95 %] |")
    lines += [head, "|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|"]
    for r in rows:
        name = NAMES.get(r["setting"], r["setting"])
        lines.append(f"| {name} | {_pts(r.get('input_outlier_gt'))} / {_pts(r.get('input_outlier_epi'))} "
                     f"| {_ratio(r.get('rec_over_copy'))} | {r['seeds']} | {r['eval_pairs']} "
                     f"| {_pts(r['value'], r['value_lo'], r['value_hi'])} "
                     f"| {_pts(r['ap'])} | {_pts(r['f1'])} | {_pts(r['auc5'])} | {_pts(r['auc20'])} "
                     f"| {_pts(r['auc5_ransac'])} | {_delta(r, 'vs_gt')} | {_delta(r, 'vs_none')} "
                     f"| {_delta(r, 'vs_copy')} |")
    if rho["rho"] is not None:
        lines.append(f"\nSpearman's ρ (input outlier ratio vs {e}, {rho['arms']} pre-trained arms): {rho['rho']:+.2f} "
                     f"[{rho['lo']:+.2f}, {rho['hi']:+.2f}] (negative: {e} rises as outliers fall; interval: seeds "
                     "resampled)")
    steps = next((r["endpoint_steps"] for r in rows if r.get("endpoint_steps")), [])
    when = (f"the mean of the evaluations at fine-tuning steps {', '.join(map(str, steps))}" if steps else
            "the final checkpoint's evaluation (no --eval-every)")
    lines.append(f"\nEndpoint: {e}, {when}, at the training N on the same evaluation pairs. Primary contrasts: "
                 "pre-trained arms vs the GT-inlier arm; intervals: 95 % t-intervals over seeds, Δ over per-seed "
                 "paired differences. Held-out rec ÷ copy-nearest: the arm's CorrMAE reconstruction loss on the "
                 "evaluation split over that of copying the nearest visible correspondence (< 1: better than "
                 "the trivial predictor).")
    return "\n".join(lines) + "\n"


def write_outputs(out: Path, cells: list[dict], endpoint: str) -> Path:
    import pyarrow as pa
    import pyarrow.parquet as pq

    rows, rho = summarise_rows(cells, endpoint)
    flat = [{k: v for k, v in r.items() if not isinstance(v, list)} for r in rows]
    pq.write_table(pa.Table.from_pylist(flat), out / "ablation.parquet")
    (out / "ablation.json").write_text(json.dumps({"endpoint": endpoint, "rows": rows, "spearman": rho,
                                                   "positive_control": positive_control(rows)}, indent=2))
    md = out / "ablation.md"
    md.write_text(markdown(rows, rho, endpoint))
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
