"""`dcorr benchmark`: score matchers + filters, or trained pruners, on a posed pair list (ScanNet-1500,
YFCC, MegaDepth-1500 imported by `dcorr import pairs / megadepth-npz`, or any posed JSON) or on a
dcorr dataset's stored matches (an imported OANet dump), under a paper's protocol (`benchmarks/`),
every row on the same pairs.

A row is MATCHER[+FILTER] (the filter's kept set goes to the robust estimator; `none`: every
putative), `stored[+none|kept]` on a dataset source (its own putatives, or its kept set), or a
pruner checkpoint (its predicted inliers among every putative by default — N as OANet, CLNet and the
paper prune — then the protocol's estimator; and a second row, `…+dlt`, the pruner's own weighted
eight-point Ê decomposed). A posed source is built for each row into DIR/data/<row> (reused when
finished) with every gate off — no GT count, no static check — so every listed pair is estimated and
the ground truth only scores it; a pair the build could not produce (no media, no matches) is a
failure with the build's reason. Outputs: DIR/benchmark.json, DIR/per_pair.parquet, DIR/benchmark.png
(benchmark_report.py).
"""
from __future__ import annotations

from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from dcorr.manifests.errors import DcorrError
from dcorr.model.conf import PoseConf

from .benchmarks import Protocol

BUILD_GATES = {"min_motion": 0.0, "min_gt_inliers": 0}  # every listed pair estimated: GT only scores
NO_GT = "no GT pose (R, t ≠ 0) or intrinsics"  # a pair that cannot be scored: left out of every row, counted
STORED = "stored"  # the matcher of a dataset source: its own putatives
STORED_FILTERS = ("none", "kept")


@dataclass(frozen=True)
class Row:
    name: str
    matcher: str
    filter: str = "none"
    checkpoint: str | None = None

    @property
    def data(self) -> str:
        return f"{self.matcher}-{self.filter}".replace("+", "_").replace("/", "_")


def _matcher_row(m: str, default_filter: str, dataset: bool) -> Row:
    from dcorr.datagen.filters import FILTERS

    name, _, filt = m.partition("+")
    if dataset != (name == STORED):
        raise DcorrError(f"--matcher {m!r}: " + ("a dataset source has its own matches: stored[+none|kept]"
                                                 if dataset else "'stored' rows need a dcorr dataset as --source"))
    filt = filt or ("none" if dataset else default_filter)
    allowed = STORED_FILTERS if dataset else tuple(f for f in FILTERS if f != "pruner")
    if filt not in allowed:
        raise DcorrError(f"--matcher {m!r}: the filter after '+' is one of {', '.join(allowed)} "
                         "(a pruner: --checkpoint)")
    return Row(f"{name}+{filt}", name, filt)


def rows_from(matchers: list[str], default_filter: str, checkpoints: list[str], putatives: str,
              dataset: bool = False) -> list[Row]:
    """--matcher M[+F] rows (F defaults to --filter), then one row per --checkpoint."""
    rows = [_matcher_row(m, default_filter, dataset) for m in matchers]
    for ck in checkpoints:
        if not Path(ck).is_file():
            raise DcorrError(f"--checkpoint {ck}: no such checkpoint")
        rows.append(Row(f"pruner:{Path(ck).parent.name or Path(ck).stem}", STORED if dataset else putatives, "none",
                        str(Path(ck).resolve())))
    if not rows:
        raise DcorrError("nothing to benchmark: give --matcher M[+F] and/or --checkpoint CK")
    if len({r.name for r in rows}) != len(rows):
        raise DcorrError("two rows with the same name: give each --matcher / --checkpoint once")
    return rows


def check_checkpoints(rows: list[Row]) -> None:
    """Before anything is built: every pruner row's checkpoint loads as a finite fine-tuned pruner."""
    from dcorr.model.checkpoint import load_pruner

    for r in rows:
        if r.checkpoint:
            load_pruner(r.checkpoint, "cpu")


def _build(row: Row, source: str, out: Path, proto: Protocol, resize: int, seed: int, workers: int | None,
           device: str, quiet: bool) -> Path:
    from .build import main
    from .conf import ExecConf
    from .spec import make_conf

    data = out / "data" / row.data
    conf = make_conf([source], matcher=row.matcher, filter=row.filter, resize=resize, upscale=proto.upscale,
                     resize_interp=proto.resize_interp, seed=seed, **proto.matcher_options(row.matcher), **BUILD_GATES)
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


def gt_pose(meta: dict) -> tuple[np.ndarray, np.ndarray] | None:
    """The pair's GT (R, t) when it can score a pose: intrinsics known, t a direction (‖t‖ > 1e-5)."""
    from dcorr.manifests.values import MIN_BASELINE

    gt = meta.get("gt") or {}
    if gt.get("R") is None or gt.get("t") is None or meta["normalisation"]["kind"] != "intrinsics":
        return None
    t = np.asarray(gt["t"], np.float64)
    if not np.all(np.isfinite(t)) or np.linalg.norm(t) <= MIN_BASELINE:
        return None
    return np.asarray(gt["R"], np.float64), t


def score_sample(s: dict, pconf: PoseConf, use_kept: bool = True) -> dict:
    """One matcher + filter sample: the protocol's estimator on its kept set (or every putative),
    from pixels, against the pair's GT."""
    from dcorr.model import pose
    from dcorr.model.transforms import pose_inputs

    meta = s["meta"]
    gt = gt_pose(meta)
    kept = np.asarray(s["kept"], bool) if use_kept else np.ones(len(s["corr"]), bool)
    if gt is None:
        return _record(s["__key__"], (np.inf, np.inf), NO_GT,
                       n_putative=len(s["corr"]), n_kept=0, n_inliers=0, precision=None, recall=None)
    inp = pose_inputs(meta)
    est = pose.estimate_pixels(s["corr"][kept], inp["K"], pconf, inp["scales"], inp["sizes"])
    p, r = _precision_recall(s, kept)
    return _record(s["__key__"], pose.errors(*gt, est, pconf.error_rule), est.failure,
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
        if r["pair_key"] not in scored:  # stored but skipped by the scorer (no GT), or never built (the reason)
            why = NO_GT if r["status"] == "ok" else f"build: {r['status']}" + (f" ({r['error']})" if r["error"] else "")
            out.append(_record(r["pair_key"], (np.inf, np.inf), why, n_putative=0, n_kept=0, n_inliers=0,
                               precision=None, recall=None))
            scored[r["pair_key"]] = out[-1]
    return out


def score_matcher(data: Path, pconf: PoseConf, use_kept: bool = True) -> list[dict]:
    scored = {}
    for s in _samples(data):
        scored[s["__key__"]] = score_sample(s, pconf, use_kept)
    return sorted([*scored.values(), *_missing(data, dict(scored))], key=lambda r: r["key"])


def score_checkpoint(data: Path, checkpoint: str, pconf: PoseConf, num_corr: int, device: str) -> dict[str, list]:
    """A pruner's predicted inliers → the protocol's estimator (the row), and its own Ê → recoverPose
    (the `+dlt` row), as `dcorr eval` scores them, on N putatives per pair (0: every one)."""
    from dcorr.model.checkpoint import load_pruner
    from dcorr.model.conf import LoaderConf
    from dcorr.model.evaluate import evaluate_model
    from dcorr.model.runtime import pick_device

    dev = pick_device(device)
    rep = evaluate_model(load_pruner(checkpoint, dev), LoaderConf(shards=(str(data),), mode="eval",
                                                                  num_corr=num_corr), dev, pconf)
    out: dict[str, dict] = {"robust": {}, "dlt": {}}
    for p in rep["pairs"]:
        common = {"n_putative": p["n_putative"], "n_kept": p["n_pred"], "precision": p["p"], "recall": p["r"]}
        out["robust"][p["key"]] = _record(p["key"], (p["err_R"], p["err_t"]), p["fail_ransac"],
                                          n_inliers=p["n_pose_inliers"], **common)
        out["dlt"][p["key"]] = _record(p["key"], (p["err_dlt_R"], p["err_dlt_t"]), p["fail_dlt"],
                                       n_inliers=p["n_pred"], **common)
    return {k: sorted([*v.values(), *_missing(data, dict(v))], key=lambda r: r["key"]) for k, v in out.items()}


def _score(row: Row, data: Path, pconf: PoseConf, num_corr: int, device: str) -> dict[str, list]:
    if row.checkpoint:
        got = score_checkpoint(data, row.checkpoint, pconf, num_corr, device)
        return {row.name: got["robust"], f"{row.name}+dlt": got["dlt"]}
    return {row.name: score_matcher(data, pconf, use_kept=row.filter != "none")}


def run(source: str, rows: list[Row], proto: Protocol, out: Path, pose_given: dict, resize: int | None = None,
        seed: int = 0, workers: int | None = None, device: str = "auto", num_corr: int = 0,
        quiet: bool = False) -> dict:
    """Build each row's matches (a posed source), score every pair, write the outputs; returns
    benchmark.json's doc."""
    from dcorr.manifests.output import check_output
    from dcorr.manifests.reader import is_dataset

    from .benchmark_report import write_outputs

    out = check_output(out, "--out", source_inputs(source), folder=True)
    pconf = proto.pose_with(pose_given)
    check_checkpoints(rows)
    side = proto.resize if resize is None else resize
    dataset = is_dataset(source)
    out.mkdir(parents=True, exist_ok=True)
    per_row: dict[str, list[dict]] = {}
    for row in rows:
        data = Path(source) if dataset else _build(row, source, out, proto, side, seed, workers, device, quiet)
        per_row.update(_score(row, data, pconf, num_corr, device))
    keys = {name: {p["key"] for p in pairs} for name, pairs in per_row.items()}
    if len({frozenset(k) for k in keys.values()}) > 1:
        raise DcorrError(f"rows were scored on different pairs ({ {k: len(v) for k, v in keys.items()} }); "
                         "remove DIR/data and re-run")
    per_row, unscored = _scorable(per_row)
    return write_outputs(out, per_row, replace(proto, pose=pconf), 0 if dataset else side, source, unscored)


def source_inputs(source: str) -> list[str]:
    """What a benchmark reads: the source (a dataset, or a posed JSON) and the folders of its images."""
    from dcorr.datagen.sources import discover, inputs

    paths = [source] if Path(source).exists() else []
    if Path(source).is_file():
        for spec in discover([source]):
            paths += sorted({str(Path(p).parent) for p in inputs(spec)[1:]})  # [0]: the JSON itself
    return paths


def _scorable(per_row: dict[str, list[dict]]) -> tuple[dict[str, list[dict]], list[str]]:
    """Pairs whose GT cannot score a pose (no R, t = 0, no intrinsics: a 0° translation error would
    be a perfect score) are left out of every row and listed; a source with none scorable is refused."""
    unscored = sorted({p["key"] for pairs in per_row.values() for p in pairs if p["failure"] == NO_GT})
    kept = {name: [p for p in pairs if p["key"] not in set(unscored)] for name, pairs in per_row.items()}
    if not next(iter(kept.values())):
        raise DcorrError("no pair of the source has a GT pose (t ≠ 0) and intrinsics to score against (a benchmark "
                         "needs a posed pair list: dcorr import pairs / megadepth-npz, or a posed JSON with K and "
                         "T_cw)")
    return kept, unscored


__all__ = ["Row", "rows_from", "run", "score_matcher", "score_sample"]
