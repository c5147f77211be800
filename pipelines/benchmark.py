"""`dcorr benchmark`: score matchers + filters, or trained pruners, on a posed pair list (ScanNet-1500,
YFCC, MegaDepth-1500 imported by `dcorr import pairs / megadepth-npz`, or any posed JSON) under a
paper's protocol (`benchmarks/`), every row on the same pairs.

A row is MATCHER[+FILTER] (the filter's kept set goes to the robust estimator; `none`: every
putative) or a pruner checkpoint (its predicted inliers on the putatives of --putatives, as
`eval` scores them). Each row's matches come from a dcorr build of the source into DIR/data/<row>
(reused when finished), with the static and GT-count gates off so that every pair of the list is
attempted; a pair the build could not produce (no media, no matches) is a failure with the build's
reason, counted like an estimator failure. Outputs: DIR/benchmark.json, DIR/per_pair.parquet,
DIR/benchmark.png (benchmark_report.py).
"""
from __future__ import annotations

from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from dcorr.manifests.errors import DcorrError
from dcorr.model.conf import PoseConf

from .benchmarks import Protocol

BUILD_GATES = {"min_motion": 0.0, "min_gt_inliers": 1}  # attempt every listed pair: no static / GT-count skips


@dataclass(frozen=True)
class Row:
    name: str
    matcher: str
    filter: str = "none"
    checkpoint: str | None = None

    @property
    def data(self) -> str:
        return f"{self.matcher}-{self.filter}".replace("+", "_").replace("/", "_")


def rows_from(matchers: list[str], default_filter: str, checkpoints: list[str], putatives: str) -> list[Row]:
    """--matcher M[+F] rows (F defaults to --filter), then one row per --checkpoint."""
    from dcorr.datagen.filters import FILTERS

    rows = []
    for m in matchers:
        name, _, filt = m.partition("+")
        filt = filt or default_filter
        if filt not in FILTERS or filt == "pruner":
            raise DcorrError(f"--matcher {m!r}: the filter after '+' is one of none, ransac (a pruner: --checkpoint)")
        rows.append(Row(f"{name}+{filt}", name, filt))
    for ck in checkpoints:
        if not Path(ck).is_file():
            raise DcorrError(f"--checkpoint {ck}: no such checkpoint")
        rows.append(Row(f"pruner:{Path(ck).parent.name or Path(ck).stem}", putatives, "none", str(Path(ck).resolve())))
    if not rows:
        raise DcorrError("nothing to benchmark: give --matcher M[+F] and/or --checkpoint CK")
    if len({r.name for r in rows}) != len(rows):
        raise DcorrError("two rows with the same name: give each --matcher / --checkpoint once")
    return rows


def _build(row: Row, source: str, out: Path, resize: int, seed: int, workers: int | None, device: str,
           quiet: bool) -> Path:
    from .build import main
    from .conf import ExecConf
    from .spec import make_conf

    data = out / "data" / row.data
    conf = make_conf([source], matcher=row.matcher, filter=row.filter, resize=resize, seed=seed, **BUILD_GATES)
    main(conf, data, quiet=quiet, execution=ExecConf(workers=workers, device=device))
    return data


def _record(key: str, err: tuple[float, float], failure: str | None, **counts) -> dict:
    return {"key": key, "err_R": err[0], "err_t": err[1], "err": max(err), "failure": failure, **counts}


def _precision_recall(s: dict, kept: np.ndarray) -> tuple[float | None, float | None]:
    from dcorr.manifests.geometry import primary_inliers, primary_labelled

    true, lab = primary_inliers(s), primary_labelled(s)
    if true is None or not lab.any():
        return None, None
    k = kept & lab
    p = float(true[k].mean()) if k.any() else 0.0
    r = float((k & true).sum() / max(1, (true & lab).sum()))
    return p, r


def score_sample(s: dict, pconf: PoseConf) -> dict:
    """One matcher + filter sample: the robust pose of its kept set against the pair's GT."""
    from dcorr.manifests.geometry import network_coords
    from dcorr.model import pose
    from dcorr.model.transforms import focals

    meta = s["meta"]
    gt = meta.get("gt") or {}
    if gt.get("R") is None or meta["normalisation"]["kind"] != "intrinsics":
        return _record(s["__key__"], (np.inf, np.inf), "no GT pose or intrinsics", n_putative=len(s["corr"]),
                       n_kept=0, n_inliers=0, precision=None, recall=None)
    x = network_coords(s["corr"], meta).astype(np.float64)
    kept = np.asarray(s["kept"], bool)
    est = pose.estimate(x[kept, :2], x[kept, 2:], pconf, focals(meta))
    p, r = _precision_recall(s, kept)
    return _record(s["__key__"], pose.errors(np.asarray(gt["R"]), np.asarray(gt["t"]), est), est.failure,
                   n_putative=len(kept), n_kept=int(kept.sum()), n_inliers=est.inliers, precision=p, recall=r)


def _samples(data: Path):
    from dcorr.manifests.codec import decode_sample
    from dcorr.manifests.reader import Dataset, read_tar

    for shard in Dataset(data).shards():
        for raw in read_tar(shard):
            yield decode_sample(raw)


def _missing(data: Path, scored: dict) -> list[dict]:
    """Pairs the build attempted but wrote no sample for: failures with the build's reason."""
    from dcorr.manifests.reader import Dataset

    out = []
    for r in Dataset(data).manifests(["pair_key", "status", "error"]).to_pylist():
        if r["pair_key"].endswith("-source"):  # the source itself could not be read: no pair was attempted
            raise DcorrError(f"{data}: the source was not built ({r['status']}: {r['error']})")
        if r["pair_key"] not in scored:
            why = f"build: {r['status']}" + (f" ({r['error']})" if r["error"] else "")
            out.append(_record(r["pair_key"], (np.inf, np.inf), why, n_putative=0, n_kept=0, n_inliers=0,
                               precision=None, recall=None))
    return out


def score_matcher(data: Path, pconf: PoseConf) -> list[dict]:
    scored = {}
    for s in _samples(data):
        scored[s["__key__"]] = score_sample(s, pconf)
    return sorted([*scored.values(), *_missing(data, scored)], key=lambda r: r["key"])


def score_checkpoint(data: Path, checkpoint: str, pconf: PoseConf, num_corr: int | None, device: str) -> list[dict]:
    """A pruner's predicted inliers → the robust estimator, as `dcorr eval` scores them."""
    from dcorr.model.conf import LoaderConf
    from dcorr.model.evaluate import evaluate_model, trained_n
    from dcorr.model.checkpoint import load_pruner
    from dcorr.model.runtime import pick_device

    dev = pick_device(device)
    n = trained_n(checkpoint) if num_corr is None else num_corr
    rep = evaluate_model(load_pruner(checkpoint, dev), LoaderConf(shards=(str(data),), mode="eval", num_corr=n),
                         dev, pconf)
    scored = {p["key"]: _record(p["key"], (p["err_R"], p["err_t"]), p["fail_ransac"], n_putative=n or None,
                                n_kept=p["n_pred"], n_inliers=p["n_pose_inliers"], precision=p["p"], recall=p["r"])
              for p in rep["pairs"]}
    return sorted([*scored.values(), *_missing(data, scored)], key=lambda r: r["key"])


def run(source: str, rows: list[Row], proto: Protocol, out: Path, pose_given: dict, resize: int | None = None,
        seed: int = 0, workers: int | None = None, device: str = "auto", num_corr: int | None = None,
        quiet: bool = False) -> dict:
    """Build each row's matches, score every pair, write the outputs; returns benchmark.json's doc."""
    from dcorr.manifests.output import local_out

    from .benchmark_report import write_outputs

    out = local_out(out)
    pconf = proto.pose_with(pose_given)
    side = proto.resize if resize is None else resize
    per_row: dict[str, list[dict]] = {}
    for row in rows:
        data = _build(row, source, out, side, seed, workers, device, quiet)
        per_row[row.name] = (score_checkpoint(data, row.checkpoint, pconf, num_corr, device) if row.checkpoint
                             else score_matcher(data, pconf))
    keys = {r.name: {p["key"] for p in per_row[r.name]} for r in rows}
    if len({frozenset(k) for k in keys.values()}) > 1:
        raise DcorrError(f"rows were scored on different pairs ({ {k: len(v) for k, v in keys.items()} }); "
                         "remove DIR/data and re-run")
    return write_outputs(out, per_row, replace(proto, pose=pconf), side, source)


__all__ = ["Row", "rows_from", "run", "score_matcher", "score_sample"]
