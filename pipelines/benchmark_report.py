"""`dcorr benchmark`'s outputs: benchmark.json (one entry per row: pairs, failures with reasons,
AUC@5/10/20 and OANet's mAP@5/10/20 in percent, precision / recall where GT labels exist, matches
per pair), per_pair.parquet (every pair of every row: err_R, err_t in degrees, failure reason,
counts), benchmark.png (cumulative pose-error curves) and the table papers print. The numbers come
from the same functions as `dcorr eval` (metrics.pose_auc, metrics.oanet_map)."""
from __future__ import annotations

from dataclasses import asdict
from pathlib import Path

import numpy as np

from dcorr.model.metrics import oanet_map, pose_auc

from .benchmarks import Protocol, threshold_text


def _mean(vals) -> float | None:
    v = [x for x in vals if x is not None and np.isfinite(x)]
    return float(np.mean(v)) if v else None


def _reasons(pairs: list[dict]) -> dict[str, int]:
    out: dict[str, int] = {}
    for p in pairs:
        if p["failure"]:
            out[p["failure"]] = out.get(p["failure"], 0) + 1
    return dict(sorted(out.items(), key=lambda kv: -kv[1]))


def summarise(name: str, pairs: list[dict]) -> dict:
    errs = [p["err"] for p in pairs]
    auc, mAP = pose_auc(errs), oanet_map(errs)
    return {"row": name, "pairs": len(pairs), "failures": sum(1 for p in pairs if p["failure"]),
            "failure_reasons": _reasons(pairs),
            **{f"auc{t}": 100 * a for t, a in zip((5, 10, 20), auc, strict=True)},
            **{f"map{t}": 100 * m for t, m in zip((5, 10, 20), mAP, strict=True)},
            "precision": _mean(p["precision"] for p in pairs), "recall": _mean(p["recall"] for p in pairs),
            "matches_per_pair": _mean(p["n_kept"] for p in pairs),
            "putatives_per_pair": _mean(p["n_putative"] for p in pairs)}


def table(doc: dict) -> str:
    """The table as the papers print it (AUC first, or mAP first under the OANet protocol); N is the
    putatives per pair a row's estimator or pruner chose from, matches what it kept."""
    first = ("map", "mAP") if doc["table"] == "map" else ("auc", "AUC")
    second = ("auc", "AUC") if first[0] == "map" else ("map", "mAP")
    head = (f"| method | pairs | failures | {first[1]}@5° | {first[1]}@10° | {first[1]}@20° | {second[1]}@5° "
            f"| {second[1]}@20° | P | R | N | matches |")
    pose = doc["pose"]
    iters = "" if pose["estimator"] == "poselib" else f" · iterations {pose['max_iters'] or 'OpenCV default (1000)'}"
    lines = [f"protocol {doc['protocol']} · estimator {pose['estimator']} · threshold {doc['threshold']}{iters} · "
             f"matcher input long side {doc['resize'] or 'original'}", "", head, "|---|" + "---:|" * 11]
    for r in doc["rows"]:
        pr = [("–" if r[k] is None else f"{100 * r[k]:.1f}") for k in ("precision", "recall")]
        lines.append(f"| {r['row']} | {r['pairs']} | {r['failures']} | {r[first[0] + '5']:.2f} "
                     f"| {r[first[0] + '10']:.2f} | {r[first[0] + '20']:.2f} | {r[second[0] + '5']:.2f} "
                     f"| {r[second[0] + '20']:.2f} | {pr[0]} | {pr[1]} | {r['putatives_per_pair'] or 0:.0f} "
                     f"| {r['matches_per_pair'] or 0:.0f} |")
    if doc.get("unscored"):
        lines.append(f"\n{len(doc['unscored'])} listed pair(s) left out: no GT pose (t ≠ 0) or intrinsics to score "
                     f"against (benchmark.json \"unscored\"), e.g. {doc['unscored'][0]}")
    return "\n".join(lines)


def write_outputs(out: Path, per_row: dict[str, list[dict]], proto: Protocol, resize: int, source: str,
                  unscored: list[str] = ()) -> dict:
    import pyarrow as pa
    import pyarrow.parquet as pq

    from dcorr.manifests.layout import write_json
    from dcorr.manifests.output import check_output
    from dcorr.manifests.schema import dcorr_version

    for name in ("benchmark.json", "per_pair.parquet", "benchmark.png"):  # a user's own files of these names stay
        check_output(out / name)
    doc = {"dcorr": dcorr_version(), "protocol": proto.name, "reference": proto.reference, "table": proto.table,
           "source": source,
           "resize": resize, "pose": asdict(proto.pose), "estimator": proto.pose.estimator,
           "threshold": threshold_text(proto.pose), "rows": [summarise(name, pairs) for name, pairs in per_row.items()],
           "unscored": list(unscored)}
    write_json(out / "benchmark.json", doc)
    flat = [{"row": name, **p} for name, pairs in per_row.items() for p in pairs]
    tmp = out / ".per_pair.parquet.tmp"
    pq.write_table(pa.Table.from_pylist(flat).replace_schema_metadata({"dcorr": dcorr_version()}), tmp)
    tmp.replace(out / "per_pair.parquet")
    plot(out / "benchmark.png", per_row, doc)
    return doc


def plot(path: Path, per_row: dict[str, list[dict]], doc: dict) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from .render import save_figure

    fig, ax = plt.subplots(figsize=(6.4, 4.4), dpi=100)
    grid = np.linspace(0, 20, 201)
    for name, pairs in per_row.items():
        e = np.sort([p["err"] for p in pairs])
        ax.plot(grid, 100 * np.searchsorted(e, grid, side="right") / max(1, len(e)), label=name)
    ax.set_xlabel("pose error max(R, t) (°)")
    ax.set_ylabel("pairs with a smaller error (%)")
    ax.set_title(f"{doc['protocol']} protocol, {len(next(iter(per_row.values())))} pairs")
    ax.legend(fontsize=7)
    fig.tight_layout()
    save_figure(fig, path)


__all__ = ["summarise", "table", "write_outputs"]
