"""`dcorr refilter SRC --out DST --filter …`: the same putatives, another filter.

Comparing two filters on separate builds compares them on putatives that agree only because the
seed was shared. Re-filtering copies an existing dataset's pairs — keys, units, putatives, scores,
GT arrays, the pair set — and replaces only the filter's decision: `kept`, the filter's model in
meta.json, and the manifest's n_kept, outlier_ratio_est and kept precision / recall (GT and
epipolar), recomputed from the labels the samples carry. `stats SRC DST --by filter` then compares
like with like. Chosen over a second kept mask per sample (`--filter ransac,pruner`): the sample
contract keeps one kept set, and any number of checkpoints can be compared without re-matching.

Resumable and atomic per unit like a build (the unit's manifest is its commit); a different filter
config into the same DST is refused.
"""
from __future__ import annotations

import json
from dataclasses import asdict

import numpy as np

from dcorr.datagen.conf import FilterConf, Runtime
from dcorr.datagen.filters import run_filter
from dcorr.datagen.labels import Labels
from dcorr.datagen.worker import label_stats, pair_seed
from dcorr.datagen.writer import UnitWriter
from dcorr.manifests.codec import decode_sample, encode_sample, make_row
from dcorr.manifests.geometry import primary_inliers, primary_labelled
from dcorr.manifests.layout import DATASET_JSON, Layout
from dcorr.manifests.lease import hold
from dcorr.manifests.reader import Dataset, read_tar, summary_doc

from .conf import BuildError
from .out_dir import prepare_out


def _labels(s: dict) -> Labels | None:
    true, lab = primary_inliers(s), primary_labelled(s)
    if true is None:
        return None
    kind = (s["meta"].get("gt") or {}).get("label_kind") or "epipolar"
    err = next(s[k] for k in ("gt_reproj", "gt_px", "gt_err") if k in s)
    return Labels(kind, err, true & lab, lab, s.get("gt_err"))


def _refilter_sample(s: dict, fconf: FilterConf, seed: int, runtime: Runtime) -> tuple[dict, dict]:
    """(sample to write, manifest fields) with the new filter's decision."""
    meta = s["meta"]
    K = [None if f.get("K") is None else np.asarray(f["K"], np.float64) for f in meta["frames"]]
    sizes = [tuple(f["size"]) for f in meta["frames"]]
    res = run_filter(s["corr"], K[0], K[1], fconf, pair_seed(seed, s["__key__"]), sizes=sizes, runtime=runtime)
    arrays = {k: s[k] for k in ("corr", "score", "gt_err", "gt_reproj", "gt_px") if k in s}
    arrays["kept"] = res.kept.astype(bool)
    meta = {**meta, "filter": asdict(fconf), "filter_model": None if res.model is None else res.model.tolist(),
            "filter_model_kind": res.model_kind}
    upd = {"filter": fconf.name, "n_kept": int(res.kept.sum()), "outlier_ratio_est": None}
    if fconf.name != "none" and res.error is None:
        upd["outlier_ratio_est"] = 1.0 - upd["n_kept"] / max(1, len(res.kept))
    labels = _labels(s)
    if labels is not None:
        st = label_stats(labels, res.kept)
        upd.update({k: st.get(k) for k in ("kept_precision_gt", "kept_recall_gt", "kept_precision_epi")})
    return encode_sample(s["__key__"], arrays, meta), upd


def _unit(src: Dataset, dst: str, unit: str, rows: list[dict], fconf: FilterConf, seed: int, runtime) -> None:
    by_key = {r["pair_key"]: r for r in rows}
    w = UnitWriter(dst, unit, 1000, 512e6)
    out = []
    for name in sorted({r["shard"] for r in rows if r["status"] == "ok"}):
        for raw in read_tar(src.layout.shard_url(name)):
            s = decode_sample(raw)
            sample, upd = _refilter_sample(s, fconf, seed, runtime)
            row = {**by_key[s["__key__"]], **upd, "shard": w.write(sample)}
            out.append(row)
    done = {r["pair_key"] for r in out}
    out += [r for r in rows if r["pair_key"] not in done]  # skipped pairs keep their rows
    w.commit([make_row(**{k: v for k, v in r.items() if k != "shard_sha256"}) for r in
              sorted(out, key=lambda r: r["pair_key"])])


def _check_apart(src: str, dst: str) -> None:
    """DST may not be SRC, nor inside it, nor hold it (local paths or object-store prefixes)."""
    from dcorr.manifests.store import is_url

    if is_url(src) or is_url(dst):
        a, b = src.rstrip("/") + "/", dst.rstrip("/") + "/"
        if a.startswith(b) or b.startswith(a):
            raise BuildError(f"--out {dst} overlaps the source dataset {src}: re-filter into a separate prefix")


def _check_shards(ds: Dataset, rows: list[dict]) -> None:
    """Every shard the source's ok rows name: a plain shard name of this dataset, a regular file."""
    import os
    import stat

    from dcorr.manifests.layout import check_shard_name

    for name in sorted({r["shard"] for r in rows if r["status"] == "ok"}):
        check_shard_name(name, f"{ds.root} manifests")
        if not ds.store.remote:
            path = ds.store.path(ds.layout.shard_rel(name))
            if os.path.lexists(path) and not stat.S_ISREG(os.lstat(path).st_mode):
                raise BuildError(f"{path}: not a regular file (a FIFO, socket, device or link): not read")


def refilter(src: str, dst: str, fconf: FilterConf, runtime: Runtime | None = None, quiet: bool = False) -> dict:
    """Re-filter every committed unit of `src` into `dst`; returns dst's dataset.json summary."""
    runtime = runtime or Runtime()
    ds = Dataset(src)  # a bad source is refused here, before anything is written into DST
    rows = ds.manifests().to_pylist()
    if fconf.name == "pruner":
        from dcorr.datagen.filters.pruner import check_checkpoint

        if not fconf.checkpoint:
            raise BuildError("--filter pruner needs --checkpoint")
        check_checkpoint(fconf.checkpoint)
    config = {"refilter": {"source": str(src), "source_config": ds.doc.get("config"), "filter": asdict(fconf)}}
    _check_apart(src, dst)
    _check_shards(ds, rows)  # a `../` or FIFO shard is refused before DST gets a lock, a .tmp or a dataset.json
    prepare_out(dst, [], False, given=(src,))
    lay = Layout(dst)
    with hold(dst, new=True):
        if lay.store.isfile(DATASET_JSON):
            old = json.loads(lay.store.read_bytes(DATASET_JSON))
            if old.get("config") != json.loads(json.dumps(config)):
                raise BuildError(f"{dst} holds another re-filtering; use a new --out")
        seed = int(ds.doc.get("seed") or 0)
        units: dict[str, list[dict]] = {}
        for r in rows:
            units.setdefault(r["unit"], []).append(r)
        expected = {u: {r["pair_key"] for r in rs} for u, rs in units.items()}
        done = Dataset(dst).complete_units(expected) if lay.has_manifests() else set()
        lay.write_json(DATASET_JSON, summary_doc(dst, config, seed, ds.source_weights(), False))
        for unit in sorted(set(units) - done):
            _unit(ds, dst, unit, units[unit], fconf, seed, runtime)
        doc = summary_doc(dst, config, seed, ds.source_weights(), True)
        lay.write_json(DATASET_JSON, doc)
    return doc


__all__ = ["refilter"]
