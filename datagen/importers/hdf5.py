"""OANet / CLNet HDF5 dumps (yfcc-sift-2000-*.hdf5, sun3d-sift-2000-*.hdf5) → dcorr shards + manifests.

Groups xs, ys, Rs, ts, ratios, mutuals, cx1s, cy1s, cx2s, cy2s, f1s, f2s, one dataset per pair
"0", "1", … — the same twelve in the train, val and test dumps (OANet dump_match/dataset.py writes
one `data_type` list for every split; its test loader reads xs, ys, Rs, ts and the c*/f* groups):
xs (1, N, 4) normalised, ys (N, 1) the GT epipolar distance. Written through the same writer, row
builder and label statistics as `dcorr build` (one unit, gate `gt`): pixels from the stored
normalisation, gt_err = the dump's epipolar distances, kept = all (the dump has no filter), score =
1 − ratio, GT pose in meta. A pair whose t is zero or not finite has no epipolar geometry and is
recorded as a skip (status error), not imported as ok.
"""
from __future__ import annotations

import re
from pathlib import Path

import h5py
import numpy as np

from dcorr.manifests.codec import encode_sample
from dcorr.manifests.layout import Layout, pair_key, unit_name, write_json
from dcorr.manifests.reader import summary_doc
from dcorr.manifests.values import MIN_BASELINE, check_pose_and_intrinsics

from ..conf import FilterConf, MatcherConf, UnitConf
from ..labels import EPI_TH, Labels
from ..sources import SourceSpec
from ..worker import Unit, base_row, label_stats
from ..writer import UnitWriter
from .common import ImporterError

HDF5_GROUPS = ("xs", "ys", "Rs", "ts", "ratios", "mutuals", "cx1s", "cy1s", "cx2s", "cy2s", "f1s", "f2s")
REQUIRED = ("xs", "ys", "Rs", "ts", "cx1s", "cy1s", "cx2s", "cy2s", "f1s", "f2s")
CONF = UnitConf(MatcherConf(name="hdf5-import"), FilterConf(name="none"))


MAX_N = 200_000  # correspondences of one pair: a dataset declaring more is refused before it is read
SHAPES = {"xs": (None, 4), "ys": (None,), "Rs": (9,), "ts": (3,), "cx1s": (1,), "cy1s": (1,), "cx2s": (1,),
          "cy2s": (1,), "f1s": (1, 2), "f2s": (1, 2), "ratios": (None,)}  # per pair, after squeezing: N or fixed
NAME_RE = re.compile(r"^(0|[1-9][0-9]*)\Z")  # "1", not "01" / "001" (one key) nor "²" (isdigit, not int)


def _member(h5, group: str, k: str, path):
    """The dataset group/k as a plain dataset stored in this file: hard links only (an external link
    or a soft link — which can loop — is refused), no external raw storage, no virtual dataset."""
    link = h5[group].get(k, getlink=True)
    if link is None:
        return None
    if not isinstance(link, h5py.HardLink):
        raise ImporterError(f"{path}: {group}/{k} is a {type(link).__name__}: only data stored in the file is read")
    ds = h5[group][k]
    if not isinstance(ds, h5py.Dataset) or ds.external or ds.is_virtual:
        raise ImporterError(f"{path}: {group}/{k} is not a dataset stored in this file (external or virtual "
                            "storage is never followed)")
    return ds


def _shape_ok(name: str, shape: tuple) -> bool:
    size = int(np.prod(shape, dtype=np.float64))
    want = SHAPES[name]
    if want[0] is None:  # N rows
        n = size // want[1] if len(want) == 2 else size
        return size <= MAX_N * (want[1] if len(want) == 2 else 1) and n * (want[1] if len(want) == 2 else 1) == size
    return size in (int(np.prod(want)), 1) if name in ("f1s", "f2s") else size == int(np.prod(want))


def _pair(h5, k: str, path) -> dict | str:
    """One pair's arrays (float64), or why it is skipped (a wrong shape or dtype, checked before
    anything is read)."""
    g = {}
    for name in (*REQUIRED, "ratios"):
        ds = _member(h5, name, k, path) if name in h5 else None
        if ds is None:
            if name == "ratios":
                continue
            raise ImporterError(f"{path}: pair {k!r} is missing from group {name}")
        if ds.dtype.kind not in "fiu" or not _shape_ok(name, ds.shape):
            return f"{name}/{k} has shape {ds.shape} and dtype {ds.dtype} (expected {SHAPES[name]} numbers)"
        g[name] = np.asarray(ds[()], np.float64)
    return {**{n: g[n] for n in REQUIRED}, "ratio": g["ratios"].reshape(-1) if "ratios" in g else None}


def _intrinsics(g: dict) -> tuple[np.ndarray, np.ndarray, tuple, tuple]:
    f1, f2 = g["f1s"].reshape(-1), g["f2s"].reshape(-1)
    f1 = np.r_[f1, f1][:2] if f1.size == 1 else f1[:2]
    f2 = np.r_[f2, f2][:2] if f2.size == 1 else f2[:2]
    c1 = (float(g["cx1s"].ravel()[0]), float(g["cy1s"].ravel()[0]))
    c2 = (float(g["cx2s"].ravel()[0]), float(g["cy2s"].ravel()[0]))
    K1 = np.array([[f1[0], 0, c1[0]], [0, f1[1], c1[1]], [0, 0, 1]])
    K2 = np.array([[f2[0], 0, c2[0]], [0, f2[1], c2[1]], [0, 0, 1]])
    return K1, K2, c1, c2


def _size(c) -> list[int]:
    return [int(round(2 * c[0] + 1)), int(round(2 * c[1] + 1))]  # centred principal point


def _frame(k: int, c, K) -> dict:
    return {"index": k, "name": "", "timestamp": None, "size": _size(c), "scale": 1.0, "K": K.tolist(), "dist": None,
            "gt_note": "size estimated as 2·c"}


def _one(unit: Unit, k: str, g: dict | str, path) -> tuple[dict, dict | None]:
    idx = int(k)
    key = pair_key(unit.source_id, idx, idx)
    row = base_row(unit, CONF, key, idx, idx)
    if isinstance(g, str):
        return {**row, "status": "error", "error": g}, None
    xs, ys = g["xs"].reshape(-1, 4), g["ys"].reshape(-1)
    if len(xs) == 0:
        return {**row, "status": "error", "error": "no correspondences"}, None
    R, t = g["Rs"].reshape(3, 3), g["ts"].reshape(3)
    K1, K2, c1, c2 = _intrinsics(g)
    row.update(n_putative=len(xs), width0=_size(c1)[0], height0=_size(c1)[1], width1=_size(c2)[0],
               height1=_size(c2)[1], gate="gt")
    if len(ys) != len(xs):
        return {**row, "status": "error", "error": f"ys has {len(ys)} entries for {len(xs)} correspondences"}, None
    if not np.all(np.isfinite(t)) or np.linalg.norm(t) <= MIN_BASELINE or not np.all(np.isfinite(R)):
        return {**row, "status": "error",
                "error": "the GT pose is not finite or t is zero (no epipolar geometry)"}, None
    why = check_pose_and_intrinsics(R, K1, K2) or (None if np.all(np.isfinite(xs)) and np.all(np.isfinite(ys))
                                                   and (ys >= 0).all() else "non-finite or negative values")
    if why:
        return {**row, "status": "error", "error": why}, None
    corr = np.c_[xs[:, :2] * K1[[0, 1], [0, 1]] + c1, xs[:, 2:] * K2[[0, 1], [0, 1]] + c2].astype(np.float32)
    kept = np.ones(len(corr), bool)
    labels = Labels("epipolar", ys, ys < EPI_TH, np.ones(len(ys), bool), ys)
    row.update(n_kept=len(corr), status="ok", **label_stats(labels, kept))
    ratio = g["ratio"] if g["ratio"] is not None and len(g["ratio"]) == len(corr) else np.zeros(len(corr))
    meta = {"key": key, "source": str(path), "source_kind": "hdf5", "domain": "",
            "frames": [_frame(idx, c1, K1), _frame(idx, c2, K2)], "matcher": {"name": "hdf5-import"},
            "filter": {"name": "none"}, "filter_model": None, "filter_model_kind": None, "resize_long_side": None,
            "normalisation": {"kind": "intrinsics"}, "gt": {"R": R.tolist(), "t": t.tolist(), "label_kind": "epipolar"},
            "seed": 0}
    arrays = {"corr": corr, "kept": kept, "score": (1 - ratio).astype(np.float32), "gt_err": ys.astype(np.float32)}
    return row, encode_sample(key, arrays, meta)


def _keys(h5, path) -> list[str]:
    missing = [g for g in REQUIRED if g not in h5 or not isinstance(h5.get(g, getlink=True), h5py.HardLink)
               or not isinstance(h5[g], h5py.Group)]
    if missing:
        raise ImporterError(f"{path}: missing groups {missing} (expected {', '.join(HDF5_GROUPS)}, each a group "
                            "stored in the file)")
    bad = [k for k in h5["xs"].keys() if not NAME_RE.match(k)]
    if bad:
        raise ImporterError(f"{path}: group xs has the pair name {bad[0]!r} (expected \"0\", \"1\", … without "
                            "leading zeros: \"1\" and \"01\" would be one pair key)")
    return sorted(h5["xs"].keys(), key=int)


def hdf5_to_dataset(path: Path, out: Path, shard_maxcount: int = 1000, name: str | None = None) -> dict:
    out = Path(out)
    if out.exists() and (not out.is_dir() or any(out.iterdir())):
        raise ImporterError(f"--out {out}: must be a new or empty folder")
    stem = (name or Path(path).stem).replace(".", "_")
    sid = f"h5-{stem}"
    unit = Unit(unit_name(sid, 0), SourceSpec("hdf5", str(path)), sid, "", ())
    from dcorr.manifests.errors import DcorrError
    from dcorr.manifests.store import check_regular

    try:
        check_regular(path)  # h5py would block on a FIFO
        h5 = h5py.File(path, "r", locking=False)
    except (OSError, DcorrError) as e:
        raise ImporterError(f"{path}: not a readable HDF5 file ({e})") from None
    made = not out.exists()
    try:
        with h5:
            _write(h5, _keys(h5, path), unit, out, shard_maxcount, path)
    except BaseException:  # a refused pair layout, a full disk, Ctrl-C: nothing of the import is left
        _remove(out, made)
        raise
    summary = summary_doc(out, {"importer": "hdf5", "source": str(path)}, 0, {}, True, importer="hdf5",
                          source=str(path))
    write_json(Layout(out).dataset_json, summary)
    return summary


def _write(h5, keys: list[str], unit: Unit, out: Path, shard_maxcount: int, path) -> None:
    out.mkdir(parents=True, exist_ok=True)
    writer = UnitWriter(out, unit.name, shard_maxcount, 512e6)
    rows = []
    try:
        for k in keys:
            row, sample = _one(unit, k, _pair(h5, k, path), path)
            if sample is not None:
                row["shard"] = writer.write(sample)
            rows.append(row)
        writer.commit(rows)
    except BaseException:
        writer.abort()
        raise


def _remove(out: Path, made: bool) -> None:
    """Undo a failed import: the folder it made, or what it put into the empty folder it was given."""
    import shutil

    if made:
        shutil.rmtree(out, ignore_errors=True)
    elif out.is_dir():
        for p in out.iterdir():
            shutil.rmtree(p, ignore_errors=True) if p.is_dir() and not p.is_symlink() else p.unlink(missing_ok=True)
