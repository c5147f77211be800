"""`dcorr show`: look at pairs.

    dcorr show DIR                      list keys (status, outlier ratios; --sort, --status, --limit)
    dcorr show DIR KEY --out pair.png   draw one pair
    dcorr show DIR --worst 10 --out d/  draw the 10 pairs with the highest GT outlier ratio (--best: lowest)

Drawing: both images side by side under a title with the counts (putatives, kept, GT outlier %,
the kept set's precision / recall). With GT every putative is drawn, true green, false red,
unlabelled grey; kept matches are drawn thicker (`--lines kept`: the kept set only, `--lines gt`:
the GT-true set only). Without GT: kept green, rejected red. Lines are thin and translucent, the
minority colour is drawn last (on top), and at most --max-lines are drawn, sampled with the seed in
proportion to each colour. If the source images are gone,
blank canvases of the recorded sizes are used (and the caller is told).
"""
from __future__ import annotations

import numpy as np
import pyarrow.compute as pc

from dcorr.manifests.errors import DcorrError, SampleError
from dcorr.manifests.geometry import primary_inliers
from dcorr.manifests.reader import Dataset

GREEN, RED, GREY = (0, 200, 0), (0, 0, 230), (150, 150, 150)  # BGR
HEADER = 44  # px of title strip above the images
LIST_COLUMNS = ["pair_key", "status", "n_putative", "n_kept", "outlier_ratio_gt", "outlier_ratio_est", "error"]


class ShowError(DcorrError):
    """Bad --out, unknown key, malformed sample: one line."""


def list_keys(root: str, sort: str | None = None, status: str | None = None, limit: int = 50) -> list[dict]:
    """Manifest rows to print (pair_key, status, counts, outlier ratios), optionally filtered / sorted
    (descending) by a column."""
    t = Dataset(root).manifests(LIST_COLUMNS)
    if status:
        t = t.filter(pc.equal(t["status"], status))
    if sort:
        col = {"outlier_gt": "outlier_ratio_gt", "outlier_est": "outlier_ratio_est"}.get(sort, sort)
        if col not in t.schema.names:
            raise ShowError(f"--sort {sort!r}: one of outlier_gt, outlier_est, n_putative, n_kept")
        t = t.filter(pc.is_valid(t[col])).sort_by([(col, "descending"), ("pair_key", "ascending")])
    return t.slice(0, limit).to_pylist()


def _frame_image(meta: dict, side: int) -> np.ndarray | None:
    """Re-read the frame from its source (BGR); None when it is gone or unreadable."""
    import cv2

    from dcorr.datagen.sources import frame_image

    img = frame_image(meta, side)
    if img is None:
        return None
    return cv2.cvtColor(img, cv2.COLOR_RGB2BGR) if img.ndim == 3 else cv2.cvtColor(img, cv2.COLOR_GRAY2BGR)


def truth(sample: dict) -> np.ndarray | None:
    """(N,) float: 1 true, 0 false, NaN unlabelled, under the primary label; None without GT."""
    inl = primary_inliers(sample)
    if inl is None:
        return None
    out = inl.astype(float)
    for k in ("gt_reproj", "gt_px"):
        if k in sample:
            out[np.isnan(sample[k])] = np.nan
            break
    return out


def _canvas(meta: dict) -> tuple[np.ndarray, int, bool]:
    imgs, found = [], []
    for side in (0, 1):
        img = _frame_image(meta, side)
        w, h = meta["frames"][side]["size"]
        found.append(img is not None and img.shape[1] == w and img.shape[0] == h)
        imgs.append(img if found[-1] else np.full((h, w, 3), 235, np.uint8))
    H = max(i.shape[0] for i in imgs)
    canvas = np.full((H + HEADER, imgs[0].shape[1] + imgs[1].shape[1], 3), 255, np.uint8)
    canvas[HEADER: HEADER + imgs[0].shape[0], : imgs[0].shape[1]] = imgs[0]
    canvas[HEADER: HEADER + imgs[1].shape[0], imgs[0].shape[1]:] = imgs[1]
    return canvas, imgs[0].shape[1], all(found)


LINES = ("all", "kept", "gt")  # --lines: every putative, the kept set, the GT-true set


def _classes(s: dict, lines: str) -> tuple[list[tuple[tuple, np.ndarray]], str]:
    """[(colour, indices)] to draw and the mode ('gt' | 'kept')."""
    kept = s["kept"]
    ok = truth(s)
    if lines == "gt" and ok is None:
        raise ShowError("--lines gt: this pair has no ground truth (use --lines kept or all)")
    base = kept if lines == "kept" else (ok == 1) if lines == "gt" else np.ones(len(kept), bool)
    if ok is None:
        return [(GREEN, np.flatnonzero(kept)), (RED, np.flatnonzero(~kept & base))], "kept"
    return [(GREEN, np.flatnonzero(base & (ok == 1))), (RED, np.flatnonzero(base & (ok == 0))),
            (GREY, np.flatnonzero(base & np.isnan(ok)))], "gt"


def _draw(canvas, corr, kept, classes, dx: int, max_lines: int, seed: int) -> dict:
    import cv2

    rng = np.random.default_rng(seed)
    total = sum(len(i) for _, i in classes)
    drawn = {}
    # majority first, minority last (on top); each class blended on its own so it stays visible
    for colour, idx in sorted(classes, key=lambda c: -len(c[1])):
        if total > max_lines and len(idx):
            idx = np.sort(rng.choice(idx, max(1, round(max_lines * len(idx) / total)), replace=False))
        layer = canvas.copy()
        for i in idx:
            x1, y1, x2, y2 = corr[i]
            p, q = (int(round(x1)), int(round(y1)) + HEADER), (int(round(x2 + dx)), int(round(y2)) + HEADER)
            cv2.line(layer, p, q, colour, 2 if kept[i] else 1, cv2.LINE_AA)
        cv2.addWeighted(layer, 0.65, canvas, 0.35, 0, dst=canvas)
        drawn[colour] = int(len(idx))
    return drawn


def _title(canvas, s: dict, mode: str, key: str) -> dict:
    import cv2

    n, kept = len(s["corr"]), s["kept"]
    counts = {"putative": n, "kept": int(kept.sum())}
    parts = [key, f"{n} putative, {counts['kept']} kept"]
    ok = truth(s)
    if ok is not None:
        lab = ~np.isnan(ok)
        true = lab & (ok == 1)
        counts["outlier_gt"] = float(1 - true[lab].mean()) if lab.any() else None
        counts["kept_precision"] = float(true[kept & lab].mean()) if (kept & lab).any() else None
        counts["kept_recall"] = float(kept[true].mean()) if true.any() else None
        fmt = lambda v: "-" if v is None else f"{v:.2f}"  # noqa: E731
        parts.append(f"GT outliers {fmt(counts['outlier_gt'] and 100 * counts['outlier_gt'])} %, kept P/R "
                     f"{fmt(counts['kept_precision'])}/{fmt(counts['kept_recall'])}")
        legend = "green true, red false, grey unlabelled; thick = kept"
    else:
        legend = "green kept, red rejected (no GT)"
    cv2.putText(canvas, " | ".join(parts), (6, 17), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 1, cv2.LINE_AA)
    cv2.putText(canvas, legend, (6, 37), cv2.FONT_HERSHEY_SIMPLEX, 0.42, (60, 60, 60), 1, cv2.LINE_AA)
    return counts


def _ext(out: str) -> str:
    ext = "." + str(out).rsplit(".", 1)[-1].lower() if "." in str(out).rsplit("/", 1)[-1] else ""
    if ext not in (".png", ".jpg", ".jpeg"):
        raise ShowError(f"--out {out}: give a .png or .jpg file name")
    return ext


def render(root: str, key: str, out: str, max_lines: int = 400, seed: int = 0, lines: str = "all") -> dict:
    """Draw and write `out` (a path or an object-store URL). Returns {'path', 'size', 'images_found',
    'mode', 'drawn', 'counts'}."""
    import cv2

    from dcorr.manifests.output import mark_image, write_file
    from dcorr.manifests.store import is_url

    ext = _ext(out)
    if lines not in LINES:
        raise ShowError(f"--lines {lines!r}: one of {', '.join(LINES)}")
    try:
        s = Dataset(root).sample(key)
    except SampleError as e:
        raise ShowError(f"{key}: malformed sample ({e})") from None
    canvas, dx, found = _canvas(s["meta"])
    classes, mode = _classes(s, lines)
    drawn = _draw(canvas, s["corr"], s["kept"], classes, dx, max_lines, seed)
    counts = _title(canvas, s, mode, key)
    ok, data = cv2.imencode(ext, canvas)
    if not ok:
        raise ShowError(f"--out {out}: could not encode the image")
    path = write_file(out, mark_image(data.tobytes()), inputs=[] if is_url(str(root)) else [root])
    names = {GREEN: "green", RED: "red", GREY: "grey"}
    return {"path": path, "size": [canvas.shape[1], canvas.shape[0]], "images_found": found, "mode": mode,
            "drawn": {names[c]: v for c, v in drawn.items()}, "n_drawn": sum(drawn.values()), "counts": counts}


def render_extremes(root: str, n: int, worst: bool, folder: str, **kw) -> list[dict]:
    """The n ok pairs with the highest (worst) / lowest (best) GT outlier ratio, drawn into `folder`."""
    t = Dataset(root).manifests(["pair_key", "status", "outlier_ratio_gt"])
    t = t.filter(pc.and_(pc.equal(t["status"], "ok"), pc.is_valid(t["outlier_ratio_gt"])))
    if len(t) == 0:
        raise ShowError(f"{root}: no ok pair with GT outlier ratios (--worst / --best need ground truth)")
    t = t.sort_by([("outlier_ratio_gt", "descending" if worst else "ascending"), ("pair_key", "ascending")])
    from dcorr.manifests.output import join

    return [render(root, k, join(folder, f"{rank:02d}-{k}.png"), **kw)
            for rank, k in enumerate(t["pair_key"].to_pylist()[:n], start=1)]


__all__ = ["LINES", "render", "render_extremes", "list_keys", "truth", "ShowError"]
