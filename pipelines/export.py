"""`dcorr export hloc|colmap|oanet DIR --out OUT`: a dcorr dataset in the formats the anchors' tools read.

  hloc    OUT/features.h5 (per image: `keypoints` (K, 2) float32, `image_size` [w, h]) and
          OUT/matches.h5 (per pair `names_to_pair(name0, name1)` = "name0/name1" with '/' in names as
          '-': `matches0` (K0,) int32, −1 unmatched, `matching_scores0` (K0,) float32), every putative;
          OUT/pairs.txt ("name0 name1" per line, hloc's pairs file). Keypoints keep dcorr's (and
          hloc's) pixel-centre convention.
  colmap  OUT/database.db through pycolmap: a PINHOLE camera per image (K, or f = max(w, h) at the
          centre when the sample has none), its keypoints, the putative matches, and the kept set as
          the pair's two-view geometry (CALIBRATED with the filter's E, else UNCALIBRATED with its F);
          coordinates shifted by +0.5 px to COLMAP's corner convention (K's centre with them).
  oanet   OUT/<name>.hdf5 in OANet's dump layout (dump_match/dataset.py): xs (1, N, 4) normalised,
          ys (N, 1) the GT epipolar distance, Rs, ts, ratios (1 − score), mutuals (zeros: not
          recorded), cx1s … f2s; pairs "0", "1", … in key order (their keys in the file's attribute
          `dcorr_keys`); pairs without intrinsics and an epipolar GT are left out and counted.

An image is one frame of a source (its file name where it has one — relative to the images' common
folder, reported as `image_dir`, hloc's and COLMAP's image root —, else SOURCE#INDEX); its keypoints
are the distinct positions over every pair it is in, so one image's keypoints serve all its pairs
(where one keypoint of image 0 has several partners — SIFT's several orientations at one place —,
hloc's matches0 keeps the highest-scoring one; the others are counted). Everything is written under
temporary names in OUT and renamed at the end; a failure leaves nothing.
"""
from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np

from dcorr.manifests.errors import DcorrError

FORMATS = ("hloc", "colmap", "oanet")


def _samples(root: str):
    from dcorr.manifests.codec import decode_sample
    from dcorr.manifests.reader import Dataset, read_tar

    for shard in Dataset(root).shards():
        for raw in read_tar(shard):
            yield decode_sample(raw)


def image_name(meta: dict, side: int) -> str:
    f = meta["frames"][side]
    return f.get("name") or f"{meta['source']}#{f['index']}"


class Images:
    """Every image's distinct keypoints, its size and K, over all pairs (two passes: collect, index)."""

    def __init__(self):
        self.points: dict[str, dict[tuple, int]] = {}
        self.info: dict[str, dict] = {}

    def add(self, name: str, xy: np.ndarray, frame: dict) -> np.ndarray:
        """Indices of the (n, 2) points in the image's keypoint list (new ones appended)."""
        table = self.points.setdefault(name, {})
        self.info.setdefault(name, {"size": frame["size"], "K": frame.get("K")})
        return np.array([table.setdefault(p, len(table)) for p in map(tuple, xy.astype(np.float32).tolist())],
                        np.int64)

    def keypoints(self, name: str) -> np.ndarray:
        return np.array(list(self.points[name]), np.float32).reshape(-1, 2)


def _pairs(root: str) -> tuple[Images, list[dict], str]:
    """(the images, the pairs, the folder image names are relative to: hloc's / COLMAP's image_dir)."""
    images, pairs = Images(), []
    for s in _samples(root):
        names = [image_name(s["meta"], k) for k in (0, 1)]
        idx = [images.add(names[k], s["corr"][:, 2 * k:2 * k + 2], s["meta"]["frames"][k]) for k in (0, 1)]
        pairs.append({"key": s["__key__"], "names": names, "idx": idx, "score": s["score"], "kept": s["kept"],
                      "meta": s["meta"]})
    if not pairs:
        raise DcorrError(f"{root}: no ok pairs to export")
    absolute = [n for n in images.points if os.path.isabs(n)]
    if not absolute or len(absolute) < len(images.points):
        return images, pairs, ""
    base = os.path.commonpath(absolute) if len(absolute) > 1 else os.path.dirname(absolute[0])
    rel = {n: os.path.relpath(n, base) for n in images.points}
    images.points = {rel[n]: v for n, v in images.points.items()}
    images.info = {rel[n]: v for n, v in images.info.items()}
    for p in pairs:
        p["names"] = [rel[n] for n in p["names"]]
    return images, pairs, base


def matches0(p: dict, n0: int) -> tuple[np.ndarray, np.ndarray, int]:
    """hloc's (matches0, matching_scores0) of a pair, and how many putatives did not fit (a keypoint of
    image 0 with a second partner: the higher score stays)."""
    m, sc = np.full(n0, -1, np.int32), np.zeros(n0, np.float32)
    dropped: set[tuple[int, int]] = set()
    for i in np.argsort(-p["score"], kind="stable"):
        a, b = int(p["idx"][0][i]), int(p["idx"][1][i])
        if m[a] == -1:
            m[a], sc[a] = b, p["score"][i]
        elif m[a] != b:
            dropped.add((a, b))  # distinct putatives (an exact repeat of one is not another)
    return m, sc, len(dropped)


def _hloc(images: Images, pairs: list[dict], tmp: Path) -> dict:
    import h5py

    with h5py.File(tmp / "features.h5", "w") as f:
        for name in images.points:
            g = f.create_group(name)
            g.create_dataset("keypoints", data=images.keypoints(name))
            g.create_dataset("image_size", data=np.asarray(images.info[name]["size"], np.int32))
    dropped = 0
    with h5py.File(tmp / "matches.h5", "w") as f:
        for p in pairs:
            m, sc, d = matches0(p, len(images.points[p["names"][0]]))
            g = f.create_group("/".join(n.replace("/", "-") for n in p["names"]))
            g.create_dataset("matches0", data=m)
            g.create_dataset("matching_scores0", data=sc)
            dropped += d
    (tmp / "pairs.txt").write_text("".join(f"{a} {b}\n" for a, b in (p["names"] for p in pairs)))
    return {"images": len(images.points), "pairs": len(pairs), "putatives_not_in_matches0": dropped,
            "files": ["features.h5", "matches.h5", "pairs.txt"]}


def _camera(info: dict):
    import pycolmap

    w, h = info["size"]
    K = np.asarray(info["K"], np.float64) if info["K"] is not None else np.array(
        [[max(w, h), 0, (w - 1) / 2], [0, max(w, h), (h - 1) / 2], [0, 0, 1]])
    return pycolmap.Camera(model="PINHOLE", width=int(w), height=int(h),
                           params=[K[0, 0], K[1, 1], K[0, 2] + 0.5, K[1, 2] + 0.5])


def _geometry(p: dict):
    """The kept set as COLMAP's verified two-view geometry, with the filter's model."""
    import pycolmap

    tvg = pycolmap.TwoViewGeometry()
    kept = np.flatnonzero(p["kept"])
    tvg.inlier_matches = np.stack([p["idx"][0][kept], p["idx"][1][kept]], 1).astype(np.uint32)
    model, kind = p["meta"].get("filter_model"), p["meta"].get("filter_model_kind")
    C = pycolmap.TwoViewGeometryConfiguration
    if model is not None and kind == "E":
        tvg.config, tvg.E = C.CALIBRATED, np.asarray(model, np.float64)
    elif model is not None and kind == "F":
        T = np.array([[1, 0, -0.5], [0, 1, -0.5], [0, 0, 1.0]])  # corner → centre pixels, then dcorr's F
        tvg.config, tvg.F = C.UNCALIBRATED, T.T @ np.asarray(model, np.float64) @ T
    else:
        tvg.config = C.UNCALIBRATED
    return tvg


def _colmap(images: Images, pairs: list[dict], tmp: Path) -> dict:
    import pycolmap

    db = pycolmap.Database.open(str(tmp / "database.db"))
    try:
        ids = {}
        for name, info in images.info.items():
            cam = db.write_camera(_camera(info))
            ids[name] = db.write_image(pycolmap.Image(name=name, camera_id=cam))
            db.write_keypoints(ids[name], images.keypoints(name) + 0.5)  # COLMAP: (0.5, 0.5) is the first centre
        for p in pairs:
            a, b = (ids[n] for n in p["names"])
            db.write_matches(a, b, np.stack(p["idx"], 1).astype(np.uint32))
            db.write_two_view_geometry(a, b, _geometry(p))
    finally:
        db.close()
    return {"images": len(ids), "pairs": len(pairs), "files": ["database.db"]}


def _oanet_pair(s: dict) -> dict | None:
    from dcorr.manifests.geometry import network_coords

    meta, gt = s["meta"], s["meta"].get("gt") or {}
    if "gt_err" not in s or gt.get("R") is None or meta["normalisation"]["kind"] != "intrinsics":
        return None
    K0, K1 = (np.asarray(f["K"], np.float64) for f in meta["frames"])
    f32 = np.float32
    return {"xs": network_coords(s["corr"], meta)[None].astype(f32), "ys": s["gt_err"].astype(f32)[:, None],
            "Rs": np.asarray(gt["R"], f32), "ts": np.asarray(gt["t"], f32).reshape(3, 1),
            "ratios": (1 - s["score"]).astype(f32), "mutuals": np.zeros(len(s["corr"]), f32),
            "cx1s": f32([K0[0, 2]]), "cy1s": f32([K0[1, 2]]), "cx2s": f32([K1[0, 2]]), "cy2s": f32([K1[1, 2]]),
            "f1s": f32([[K0[0, 0], K0[1, 1]]]), "f2s": f32([[K1[0, 0], K1[1, 1]]])}


def _oanet(root: str, tmp: Path, name: str) -> dict:
    import h5py

    from dcorr.datagen.importers.hdf5 import HDF5_GROUPS

    keys, left_out = [], 0
    with h5py.File(tmp / name, "w") as f:
        groups = {g: f.create_group(g) for g in HDF5_GROUPS}
        for s in sorted(_samples(root), key=lambda s: s["__key__"]):
            arrays = _oanet_pair(s)
            if arrays is None:
                left_out += 1
                continue
            for g, v in arrays.items():
                groups[g].create_dataset(str(len(keys)), data=v)
            keys.append(s["__key__"])
        f.attrs["dcorr_keys"] = json.dumps(keys)
    if not keys:
        raise DcorrError(f"{root}: no pair with intrinsics and an epipolar GT (OANet's dumps need both)")
    return {"pairs": len(keys), "left_out_without_gt": left_out, "files": [name]}


def export(fmt: str, root: str, out: Path) -> dict:
    """Write `root` in `fmt` into the new or empty folder `out`; returns what was written."""
    import shutil

    from dcorr.manifests.output import check_output

    if fmt not in FORMATS:
        raise DcorrError(f"export format {fmt!r}: one of {', '.join(FORMATS)}")
    out = check_output(out, "--out", [root], folder=True)
    if out.exists() and any(out.iterdir()):
        raise DcorrError(f"--out {out}: must be a new or empty folder")
    made = not out.exists()
    tmp = out / ".export.tmp"
    try:
        tmp.mkdir(parents=True)
        if fmt == "oanet":
            rep = _oanet(root, tmp, f"{Path(str(root).rstrip('/')).name or 'dcorr'}.hdf5")
        else:
            images, pairs, base = _pairs(root)
            rep = {**(_hloc if fmt == "hloc" else _colmap)(images, pairs, tmp), "image_dir": base}
        for name in rep["files"]:
            os.replace(tmp / name, out / name)
        tmp.rmdir()
    except BaseException:
        shutil.rmtree(out if made else tmp, ignore_errors=True)
        raise
    return {"format": fmt, **rep}


__all__ = ["FORMATS", "export", "image_name", "matches0"]
