"""One work unit: (source, chunk of pairs) → samples + manifest rows, written by the unit itself.

Units are independent and idempotent, so any scheduler (a process pool here) can run them.
Frames stream in index order; a pair is matched as soon as its second frame arrives, and a frame's
features are dropped after its last pair, so memory is bounded by the largest gap, not the unit.
"""
from __future__ import annotations

import hashlib
import traceback
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from .filters import FilterConf, ransac, run_filter
from .labels import label_pair
from .matchers import MatcherConf, make_matcher
from .sources import SourceSpec, read_frames
from .writer import UnitWriter, encode_sample


@dataclass(frozen=True)
class UnitConf:
    """What a worker needs to process any unit of a build (the build config minus planning)."""

    matcher: MatcherConf
    filter: FilterConf
    resize: int | None = None  # long side for matching; None keeps the original size
    min_motion_px: float = 2.0  # median displacement of inliers below this → 'static'
    min_matches: int = 30  # fewer kept (inlier) matches → 'too_few_matches' (shot cuts, no overlap)
    seed: int = 0
    shard_maxcount: int = 1000
    shard_maxsize: float = 512e6


@dataclass(frozen=True)
class Unit:
    name: str  # s003-visp_cube-u00000: also the shard / manifest stem
    source: SourceSpec
    source_id: str
    domain: str
    pairs: tuple[tuple[int, int], ...]
    fps: float | None = None


def pair_seed(seed: int, key: str) -> int:
    return int.from_bytes(hashlib.sha256(f"{seed}:{key}".encode()).digest()[:4], "little")


def _base_row(unit: Unit, conf: UnitConf, key: str, i: int | None, j: int | None) -> dict:
    return {"pair_key": key, "unit": unit.name, "source": unit.source.path, "source_kind": unit.source.kind,
            "domain": unit.domain, "frame0": i, "frame1": j, "matcher": conf.matcher.name,
            "filter": conf.filter.name}


def _frame_meta(f) -> dict:
    return {"index": f.index, "name": f.name, "timestamp": f.timestamp, "size": list(f.orig_size),
            "scale": f.scale, "K": None if f.K is None else np.asarray(f.K).tolist(),
            "dist": None if f.dist is None else np.asarray(f.dist).tolist(), "gt_note": f.extra.get("gt_note")}


def process_pair(matched, conf: UnitConf, unit: Unit, key: str, f0, f1):
    """Filter and label one matched pair (corr, score). Returns (row updates, sample or None)."""
    corr, score = matched
    n = len(corr)
    row = {"n_putative": n, "width0": f0.orig_size[0], "height0": f0.orig_size[1],
           "width1": f1.orig_size[0], "height1": f1.orig_size[1]}
    seed = pair_seed(conf.seed, key)
    if n < conf.min_matches:
        return {**row, "n_kept": 0, "status": "too_few_matches", "error": f"{n} putative matches"}, None
    res = run_filter(corr, f0.K, f1.K, conf.filter, seed, sizes=(f0.orig_size, f1.orig_size))
    if res.error is not None and conf.filter.name != "none":
        return {**row, "n_kept": 0, "status": "filter_error", "error": res.error}, None
    # camera-motion and overlap checks need geometric inliers: under --filter none run MAGSAC just for them
    inl = res.kept if conf.filter.name != "none" else ransac.ransac_filter(corr, f0.K, f1.K, FilterConf(), seed).kept
    n_inl = int(inl.sum())
    motion = float(np.median(np.linalg.norm(corr[inl, 2:] - corr[inl, :2], axis=1))) if n_inl else 0.0
    row.update(n_kept=int(res.kept.sum()), median_motion_px=motion)
    if conf.filter.name != "none":
        row["outlier_ratio_est"] = 1.0 - row["n_kept"] / n
    if n_inl < conf.min_matches:
        return {**row, "status": "too_few_matches", "error": f"{n_inl} geometric inliers"}, None
    if motion < conf.min_motion_px:
        return {**row, "status": "static", "error": f"median inlier motion {motion:.2f}px"}, None

    arrays = {"corr": corr.astype(np.float32), "kept": res.kept.astype(bool), "score": score.astype(np.float32)}
    labels, geo = label_pair(corr, f0, f1)
    if labels is not None:
        if labels.epi is not None:
            arrays["gt_err"] = labels.epi.astype(np.float32)
        if labels.kind == "reprojection":
            arrays["gt_reproj"] = labels.err.astype(np.float32)
        elif labels.kind in ("homography", "disparity"):
            arrays["gt_px"] = labels.err.astype(np.float32)  # transfer / disparity error in pixels
        lab, inlier, kept = labels.labelled, labels.inlier, res.kept
        n_lab = int(lab.sum())
        row.update(n_labelled=n_lab, label_kind=labels.kind)
        if n_lab:
            row["outlier_ratio_gt"] = 1.0 - inlier[lab].sum() / n_lab
            if (kept & lab).any():
                row["kept_precision_gt"] = float(inlier[kept & lab].mean())
            if inlier.any():
                row["kept_recall_gt"] = float(kept[inlier].mean())
    notes = "; ".join(n for n in (f0.extra.get("gt_note"), f1.extra.get("gt_note")) if n)
    if notes:
        row["error"] = f"GT limited: {notes}"
    norm = ({"kind": "intrinsics"} if f0.K is not None and f1.K is not None else
            {"kind": "image_size", "rule": "(x - (w-1)/2) / max(w, h)"})
    meta = {"key": key, "source": unit.source.path, "source_kind": unit.source.kind, "domain": unit.domain,
            "frames": [_frame_meta(f0), _frame_meta(f1)], "matcher": asdict(conf.matcher),
            "filter": asdict(conf.filter), "filter_model": None if res.model is None else res.model.tolist(),
            "filter_model_kind": res.model_kind, "resize_long_side": conf.resize, "normalisation": norm,
            "gt": {**geo, "label_kind": labels.kind if labels else None}, "seed": conf.seed}
    return {**row, "status": "ok"}, encode_sample(key, arrays, meta)


def pair_key(unit: Unit, i: int, j: int) -> str:
    return f"{unit.source_id}-{i:06d}-{j:06d}"


def run_unit(unit: Unit, conf: UnitConf, out_dir: str, progress=None) -> dict:
    """Process and commit one unit. Returns counts by status. Never raises for bad input.

    progress: optional callable, called with 1 after each pair (a queue's put, a bar's advance).
    """
    import cv2

    cv2.setNumThreads(1)  # one process per core: no oversubscription
    writer = UnitWriter(Path(out_dir), unit.name, conf.shard_maxcount, conf.shard_maxsize)
    rows: list[dict] = []
    matcher = make_matcher(conf.matcher)
    pairs = sorted(unit.pairs, key=lambda p: (p[1], p[0]))
    needed = sorted({f for p in pairs for f in p})
    last_use = {}
    for i, j in pairs:
        last_use[i] = max(last_use.get(i, -1), j)
        last_use[j] = max(last_use.get(j, -1), j)
    by_second: dict[int, list[int]] = {}
    for i, j in pairs:
        by_second.setdefault(j, []).append(i)
    cache: dict[int, tuple] = {}  # frame index → (Frame, features) or error string
    # Pairs wait in `pending` until a batch is full, so a batched matcher (learned ones on CUDA) sees
    # several pairs per forward; each entry holds its frames, so evicting them from the cache is safe.
    on_cuda = getattr(getattr(matcher, "device", None), "type", "cpu") == "cuda"
    batch = max(1, conf.matcher.batch) if on_cuda and hasattr(matcher, "match_batch") else 1
    pending: list[tuple] = []

    def flush():
        ready = [(k, p) for k, p in enumerate(pending) if p[2] is not None]
        matched: dict[int, object] = {}
        try:
            if len(ready) > 1:
                res = matcher.match_batch([(p[2][1], p[3][1]) for _, p in ready])
                matched = {k: m for (k, _), m in zip(ready, res)}
        except Exception as e:  # noqa: BLE001 - fall back to one pair at a time, which records its own error
            print(f"batched matching failed ({type(e).__name__}: {e}); matching pairs one by one")
        for k, (key, row, a, b) in enumerate(pending):
            if a is not None:
                (f0, x0), (f1, x1) = a, b
                try:
                    m = matched[k] if k in matched else matcher.match(x0, x1)
                    upd, sample = process_pair(m, conf, unit, key, f0, f1)
                except Exception as e:  # noqa: BLE001 - record, keep going
                    upd, sample = {"status": "error", "error": f"{type(e).__name__}: {e}"}, None
                    traceback.print_exc()
                row.update(upd)
                if sample is not None:
                    row["shard"] = writer.write(sample)
            rows.append(row)
            if progress is not None:
                progress(1)
        pending.clear()

    for idx, frame in read_frames(unit.source, needed, conf.resize, conf.seed):
        try:
            cache[idx] = frame if isinstance(frame, str) else (frame, matcher.features(frame))
        except Exception as e:  # noqa: BLE001 - a feature failure is this frame's problem only
            cache[idx] = f"feature error: {type(e).__name__}: {e}"
        for i in by_second.get(idx, []):
            key = pair_key(unit, i, idx)
            row = _base_row(unit, conf, key, i, idx)
            a, b = cache.get(i, "frame missing"), cache[idx]
            if isinstance(a, str) or isinstance(b, str):
                row.update(status="decode_error", error=a if isinstance(a, str) else b)
                pending.append((key, row, None, None))
            else:
                row.update(t0=a[0].timestamp, t1=b[0].timestamp)
                pending.append((key, row, a, b))
            if len(pending) >= batch:
                flush()
        for f in [f for f in cache if last_use.get(f, -1) <= idx]:
            del cache[f]
    flush()
    writer.commit(rows)
    counts: dict[str, int] = {}
    for r in rows:
        counts[r["status"]] = counts.get(r["status"], 0) + 1
    return counts


def record_source_failure(out_dir: str, unit: Unit, conf: UnitConf, status: str, error: str) -> dict:
    """A source that cannot be planned (unreadable, no media, one frame) gets one manifest row."""
    writer = UnitWriter(Path(out_dir), unit.name, conf.shard_maxcount, conf.shard_maxsize)
    row = _base_row(unit, conf, f"{unit.source_id}-source", None, None)
    row.update(status=status, error=error)
    writer.commit([row])
    return {status: 1}
