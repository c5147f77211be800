"""Drawing and terminal tables: the lower layers (manifests, model) return data, this module shows
it (rich tables for `stats` and `eval`, matplotlib figures for `stats --plot`)."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc

HEADERS = ["group", "attempted", "ok", "skipped", "gate GT/est.", "corr.", "putative μ", "kept μ", "outl. est μ/med",
           "outl. GT μ/med", "kept P/R (GT)", "pairs >90 % outl."]


def _fmt(d, k="mean", fmt="{:.3f}") -> str:
    return "-" if not d or d.get(k) is None else fmt.format(d[k])


def _row(g: dict) -> list[str]:
    key = ", ".join(str(v) for v in g["key"].values()) or "overall"
    sk = ", ".join(f"{k} {v}" for k, v in sorted(g["skipped"].items())) or "-"
    pr = ("-" if g["kept_precision_gt"] is None else
          f"{g['kept_precision_gt']:.3f}/" + ("-" if g["kept_recall_gt"] is None else f"{g['kept_recall_gt']:.3f}"))
    gate = f"{g['gate'].get('gt', 0)}/{g['gate'].get('estimated', 0)}"
    return [key, str(g["pairs_attempted"]), str(g["pairs_ok"]), sk, gate, str(g["correspondences"]),
            _fmt(g["n_putative"], fmt="{:.0f}"), _fmt(g["n_kept"], fmt="{:.0f}"),
            f"{_fmt(g['outlier_ratio_est'])}/{_fmt(g['outlier_ratio_est'], 'median')}",
            f"{_fmt(g['outlier_ratio_gt'])}/{_fmt(g['outlier_ratio_gt'], 'median')}", pr,
            "-" if g["share_over_90"] is None else f"{g['share_over_90']:.1%}"]


def stats_table(rep: dict, roots) -> None:
    """The stats table on the terminal (rich)."""
    from rich.console import Console
    from rich.table import Table

    title = f"dcorr stats — {', '.join(map(str, roots))}"
    if rep.get("source_prefix"):
        title += f" (sources relative to {rep['source_prefix']})"
    t = Table(title=title, caption="pairs >90 % outl.: share of ok pairs whose outlier ratio (GT where known, "
                                   "else estimated) exceeds 0.9; gate: pairs decided by true geometry / by the filter")
    for c in HEADERS:
        t.add_column(c, justify="left" if c in ("group", "skipped") else "right")
    for g in [*rep["groups"], {**rep["overall"], "key": {"": "overall"}}]:
        t.add_row(*_row(g))
    Console(width=220).print(t)


def save_figure(fig, path, **kw) -> None:
    """fig → path (PNG with dcorr's mark) inside a folder dcorr writes (a run, an ablation, a
    benchmark): atomically, never through a link nor over a device; one line if it cannot."""
    from pathlib import Path

    from dcorr.manifests.output import figure_bytes
    from dcorr.manifests.store import Store

    path = Path(path)
    Store(str(path.parent)).write_bytes(path.name, figure_bytes(fig, **kw))


def stats_plot(tab: pa.Table, path: str, roots=()) -> str:
    """`dcorr stats --plot`: stats_figure(tab) → a local path or an object-store URL (never into a
    dataset it reads: `check_output`)."""
    from dcorr.manifests.output import figure_bytes, write_file

    return write_file(path, figure_bytes(stats_figure(tab), dpi=110), "--plot", inputs=_local(roots))


def _local(roots) -> list[str]:
    from dcorr.manifests.store import is_url

    return [str(r) for r in roots if not is_url(str(r))]


def _hist(ax, groups: list[str], ratio: np.ndarray, what: str) -> None:
    drawn = False
    for g in sorted(set(groups)):
        sel = np.array([x == g for x in groups], bool) & np.isfinite(ratio)
        if sel.any():
            ax.hist(ratio[sel], bins=np.linspace(0, 1, 21), alpha=0.55,
                    label=f"{g} (n={sel.sum()}, mean {ratio[sel].mean():.2f})")
            drawn = True
    ax.set_xlabel(f"outlier ratio ({what})")
    ax.set_ylabel("pairs")
    ax.set_title(f"{what} outlier ratio per matcher")
    if drawn:
        ax.legend(fontsize=8)
    else:
        ax.text(0.5, 0.5, f"no {what} ratios (no pairs with them)", ha="center", va="center", transform=ax.transAxes)


def stats_figure(tab: pa.Table):
    """Outlier-ratio histograms per dataset × matcher, the GT ratio and the filter's estimate on their
    own axes (pooled they cannot be told apart), and pair counts by status per dataset × matcher."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    ok = tab.filter(pc.equal(tab["status"], "ok"))
    multi = len(set(tab["dataset"].to_pylist())) > 1
    label = lambda d, m: f"{Path(d).name}: {m}" if multi else m  # noqa: E731
    fig, (a1, a2, a3) = plt.subplots(1, 3, figsize=(18, 4.8))
    groups = [label(d, m) for d, m in zip(ok["dataset"].to_pylist(), ok["matcher"].to_pylist(), strict=False)]
    for ax, col, what in ((a1, "outlier_ratio_gt", "GT"), (a2, "outlier_ratio_est", "estimated (filter)")):
        _hist(ax, groups, ok[col].to_numpy(zero_copy_only=False).astype(float), what)
    rows = tab.group_by(["dataset", "matcher", "status"]).aggregate([("pair_key", "count")]).to_pylist()
    names = sorted({label(r["dataset"], r["matcher"]) for r in rows})
    bottom = np.zeros(len(names))
    for st in sorted({r["status"] for r in rows}):
        v = np.array([sum(r["pair_key_count"] for r in rows
                          if label(r["dataset"], r["matcher"]) == n and r["status"] == st)
                      for n in names])
        a3.barh(names, v, left=bottom, label=st)
        bottom += v
    a3.set_xlabel("pairs attempted")
    a3.legend(fontsize=8)
    a3.set_title("pairs by status, per dataset × matcher")
    fig.tight_layout()
    return fig


EVAL_COLUMNS = ["n_pairs", "num_corr", "ap", "auc5", "auc10", "auc20", "failures_dlt", "auc5_ransac", "auc10_ransac",
                "auc20_ransac", "failures_ransac", "precision", "recall", "f1", "f1_logit"]


def _cell(v) -> str:
    return "-" if v is None else f"{v:.3f}" if isinstance(v, float) else str(v)


def eval_table(rep: dict, checkpoint) -> None:
    """The eval table on the terminal (rich)."""
    from rich.console import Console
    from rich.table import Table

    pose = rep.get("pose") or {}
    est = f"; robust columns: {pose.get('estimator')} (threshold {pose.get('threshold_px') or pose.get('threshold')}" \
          f"{' px' if pose.get('threshold_px') else ''})" if pose else ""
    tab = Table(title=f"eval {checkpoint}",
                caption=f"overlap with training data: {rep.get('overlap') or 'none'}{est}; failures counted as misses")
    cols = [*rep["per_source"].items(), ("overall", rep["overall"])]
    tab.add_column("metric")
    for src, _ in cols:  # one column per source: the table stays readable in an 80-column terminal
        tab.add_column(src, justify="right")
    for c in EVAL_COLUMNS:
        tab.add_row(c, *[_cell(r.get(c)) for _, r in cols])
    Console().print(tab)


def eval_curve_plot(run: Path) -> Path:
    """RUN/eval.png: the --eval-every endpoints over fine-tuning steps (from RUN/metrics.jsonl)."""
    import json

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = [r for r in map(json.loads, (Path(run) / "metrics.jsonl").read_text().splitlines()) if "eval" in r]
    fig, ax = plt.subplots(figsize=(6.5, 4), dpi=100)
    steps = [r["step"] for r in rows]
    for k, label in (("ap", "AP"), ("f1", "F1 (verification)"), ("auc20", "AUC@20° (DLT)"),
                     ("auc5_ransac", "AUC@5° (RANSAC)")):
        ax.plot(steps, [100 * (r["eval"].get(k) or 0) for r in rows], "o-", ms=3, label=label)
    ax.set_xlabel("fine-tuning step")
    ax.set_ylabel("points on the evaluation shards")
    ax.legend(fontsize=8)
    fig.tight_layout()
    path = Path(run) / "eval.png"
    save_figure(fig, path)
    return path
