"""`dcorr show DIR KEY`: the two images side by side with the pair's correspondences.

Without GT: kept matches green, rejected red. With GT (reprojection or epipolar labels): the kept
matches only, green when truly correct and red when not, as in the papers' figures. If the source
images are gone, blank canvases of the recorded sizes are used (and the caller is told).
"""
from __future__ import annotations

import io
import json
import tarfile
from pathlib import Path

import cv2
import numpy as np
import pyarrow.compute as pc
import pyarrow.dataset as ds

GREEN, RED = (0, 200, 0), (0, 0, 230)  # BGR


def read_sample(root: Path, key: str) -> dict:
    d = ds.dataset(str(root / "manifests"), format="parquet")
    rows = d.to_table(filter=pc.equal(pc.field("pair_key"), key), columns=["pair_key", "shard", "status"]).to_pylist()
    if not rows:
        raise KeyError(f"{key}: not in {root}/manifests")
    if rows[0]["status"] != "ok":
        raise KeyError(f"{key}: status {rows[0]['status']} (no sample was written)")
    out = {}
    with tarfile.open(root / "shards" / rows[0]["shard"]) as tf:
        for m in tf:
            name, _, ext = m.name.partition(".")
            if name != key:
                continue
            data = tf.extractfile(m).read()
            out[ext[:-4] if ext.endswith(".npy") else ext[:-5]] = (
                np.load(io.BytesIO(data), allow_pickle=False) if ext.endswith(".npy") else json.loads(data))
    return out


def _frame_image(meta: dict, side: int) -> np.ndarray | None:
    """Re-read the frame from its source; None when it is gone or unreadable."""
    f = meta["frames"][side]
    src, kind = meta["source"], meta["source_kind"]
    try:
        if kind == "images" and f.get("name") and Path(f["name"]).exists():
            return cv2.imread(f["name"], cv2.IMREAD_COLOR)
        if kind == "video" and Path(src).exists():
            from dcorr.datagen.sources import video

            for _, fr in video.read(src, [f["index"]], None):
                return None if isinstance(fr, str) else cv2.cvtColor(fr.image, cv2.COLOR_RGB2BGR)
        if kind == "synthetic":
            from dcorr.datagen.sources import synthetic

            name = src
            sc = synthetic.SCENES[name]
            seed = meta.get("seed", 0)
            img, _ = synthetic.render(sc, synthetic.pose(sc, f["index"], seed), seed, f["index"])
            return cv2.cvtColor(img, cv2.COLOR_RGB2BGR)
    except Exception:  # noqa: BLE001 - a missing / broken source falls back to a canvas
        return None
    return None


def truth(sample: dict) -> np.ndarray | None:
    if "gt_reproj" in sample:
        e = sample["gt_reproj"]
        return np.where(np.isnan(e), np.nan, (e < 3.0).astype(float))
    if "gt_err" in sample:
        return (sample["gt_err"] < 1e-4).astype(float)
    return None


def render(root: Path, key: str, out: Path, max_lines: int = 400, seed: int = 0) -> dict:
    """Draw and write `out`. Returns {'path', 'size', 'images_found', 'n_drawn', 'mode'}."""
    s = read_sample(Path(root), key)
    meta, corr, kept = s["meta"], s["corr"], s["kept"]
    imgs, found = [], []
    for side in (0, 1):
        img = _frame_image(meta, side)
        w, h = meta["frames"][side]["size"]
        found.append(img is not None and img.shape[1] == w and img.shape[0] == h)
        imgs.append(img if found[-1] else np.full((h, w, 3), 235, np.uint8))
    H = max(i.shape[0] for i in imgs)
    canvas = np.full((H, imgs[0].shape[1] + imgs[1].shape[1], 3), 255, np.uint8)
    canvas[: imgs[0].shape[0], : imgs[0].shape[1]] = imgs[0]
    canvas[: imgs[1].shape[0], imgs[0].shape[1]:] = imgs[1]
    ok = truth(s)
    if ok is not None:  # GT: kept matches, coloured by truth (unlabelled ones not drawn)
        sel = np.flatnonzero(kept & ~np.isnan(ok))
        colour = lambda i: GREEN if ok[i] > 0 else RED  # noqa: E731
        mode = "gt"
    else:
        sel = np.arange(len(corr))
        colour = lambda i: GREEN if kept[i] else RED  # noqa: E731
        mode = "kept"
    if len(sel) > max_lines:
        sel = np.sort(np.random.default_rng(seed).choice(sel, max_lines, replace=False))
    dx = imgs[0].shape[1]
    for i in sel:
        x1, y1, x2, y2 = corr[i]
        cv2.line(canvas, (int(round(x1)), int(round(y1))), (int(round(x2 + dx)), int(round(y2))), colour(i), 1,
                 cv2.LINE_AA)
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(out), canvas)
    return {"path": str(out), "size": [canvas.shape[1], canvas.shape[0]], "images_found": all(found),
            "n_drawn": int(len(sel)), "mode": mode}
