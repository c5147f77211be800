"""Importers: common posed layouts → the `dcorr-posed/1` JSON (see sources/posed.py), COLMAP
models (and SfM run with pycolmap), and OANet/CLNet HDF5 dumps → dcorr shards."""
from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np

from .sources.posed import FORMAT


def _write(doc: dict, out: Path) -> Path:
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_suffix(".tmp")
    tmp.write_text(json.dumps(doc, indent=1))
    tmp.replace(out)
    return out


def _rel(path: Path, base: Path) -> str:
    try:
        return str(Path(path).resolve().relative_to(base.resolve()))
    except ValueError:
        return str(Path(path).resolve())


def _quat_to_R(qx, qy, qz, qw) -> np.ndarray:
    q = np.array([qw, qx, qy, qz], np.float64)
    q /= np.linalg.norm(q)
    w, x, y, z = q
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                     [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                     [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])


# TUM RGB-D intrinsics of the three sensors (vision.in.tum.de, "file formats"); depth is registered to RGB
TUM_K = {"fr1": (517.3, 516.5, 318.6, 255.3), "fr2": (520.9, 521.0, 325.1, 249.7), "fr3": (535.4, 539.2, 320.1, 247.6)}
TUM_DIST = {"fr1": [0.2624, -0.9531, -0.0054, 0.0026, 1.1633], "fr2": [0.2312, -0.7849, -0.0033, -0.0001, 0.9172],
            "fr3": [0, 0, 0, 0, 0]}


def _read_list(path: Path) -> list[list[str]]:
    return [ln.split() for ln in path.read_text().splitlines() if ln.strip() and not ln.startswith("#")]


def tum_to_posed(root: Path, out: Path, sensor: str = "fr1", max_dt: float = 0.02) -> dict:
    """TUM RGB-D folder (rgb.txt, depth.txt, groundtruth.txt: t tx ty tz qx qy qz qw, camera-to-world)
    → posed JSON. Each RGB frame takes the nearest depth and pose within max_dt seconds; frames
    with no pose that close are left without one (their pairs get no GT)."""
    root = Path(root)
    fx, fy, cx, cy = TUM_K[sensor]
    rgb = _read_list(root / "rgb.txt")
    depth = _read_list(root / "depth.txt") if (root / "depth.txt").exists() else []
    gt = np.array([[float(v) for v in r[:8]] for r in _read_list(root / "groundtruth.txt")])
    d_t = np.array([float(r[0]) for r in depth]) if depth else np.zeros(0)
    frames, n_pose, n_depth = [], 0, 0
    base = Path(out).resolve().parent
    for r in rgb:
        t = float(r[0])
        f = {"image": _rel(root / r[1], base), "timestamp": t, "K": [[fx, 0, cx], [0, fy, cy], [0, 0, 1]],
             "dist": TUM_DIST[sensor]}
        if len(gt):
            k = int(np.argmin(np.abs(gt[:, 0] - t)))
            if abs(gt[k, 0] - t) <= max_dt:
                T_wc = np.eye(4)
                T_wc[:3, :3], T_wc[:3, 3] = _quat_to_R(*gt[k, 4:8]), gt[k, 1:4]
                f["T_cw"] = np.linalg.inv(T_wc).tolist()
                n_pose += 1
        if len(d_t):
            k = int(np.argmin(np.abs(d_t - t)))
            if abs(d_t[k] - t) <= max_dt:
                f["depth"], f["depth_scale"] = _rel(root / depth[k][1], base), 5000.0
                n_depth += 1
        frames.append(f)
    _write({"format": FORMAT, "frames": frames, "fps": 30.0, "importer": f"tum/{sensor}"}, out)
    return {"frames": len(frames), "with_pose": n_pose, "with_depth": n_depth}


def scannet_to_posed(root: Path, out: Path) -> dict:
    """ScanNet SensReader export (color/N.jpg, depth/N.png in mm, pose/N.txt camera-to-world,
    intrinsic/intrinsic_color.txt, intrinsic/intrinsic_depth.txt) → posed JSON. Depth maps keep
    their own resolution through depth_K; invalid poses (ScanNet marks them with -inf) get none."""
    root = Path(root)
    K = np.loadtxt(root / "intrinsic" / "intrinsic_color.txt")[:3, :3]
    Kd_path = root / "intrinsic" / "intrinsic_depth.txt"
    Kd = np.loadtxt(Kd_path)[:3, :3] if Kd_path.exists() else None
    base = Path(out).resolve().parent
    frames, n_pose = [], 0
    for img in sorted((root / "color").glob("*.jpg"), key=lambda p: int(p.stem) if p.stem.isdigit() else p.stem):
        f = {"image": _rel(img, base), "K": K.tolist()}
        pose = root / "pose" / f"{img.stem}.txt"
        if pose.exists():
            T_wc = np.loadtxt(pose)
            if T_wc.shape == (4, 4) and np.all(np.isfinite(T_wc)):
                f["T_cw"] = np.linalg.inv(T_wc).tolist()
                n_pose += 1
        d = root / "depth" / f"{img.stem}.png"
        if d.exists():
            f["depth"], f["depth_scale"] = _rel(d, base), 1000.0
            if Kd is not None:
                f["depth_K"] = Kd.tolist()
        frames.append(f)
    _write({"format": FORMAT, "frames": frames, "fps": 30.0, "importer": "scannet"}, out)
    return {"frames": len(frames), "with_pose": n_pose}


def stereo_rig_to_posed(gt_json: Path, out: Path, folder: Path | None = None) -> dict:
    """A calibrated stereo rig (OpenCV stereoCalibrate output: K1, D1, K2, D2, R_1to2, t_1to2[_m],
    and `pairs` of [left, right] file names) → posed JSON with explicit left/right pairs."""
    g = json.loads(Path(gt_json).read_text())
    folder = Path(folder or Path(gt_json).parent)
    base = Path(out).resolve().parent
    R, t = np.asarray(g["R_1to2"]), np.asarray(g.get("t_1to2", g.get("t_1to2_m")))
    T2 = np.eye(4)
    T2[:3, :3], T2[:3, 3] = R, t
    frames, pairs = [], []
    for left, right in g["pairs"]:
        pairs.append([len(frames), len(frames) + 1])
        frames.append({"image": _rel(folder / left, base), "K": g["K1"], "dist": g["D1"], "T_cw": np.eye(4).tolist()})
        frames.append({"image": _rel(folder / right, base), "K": g["K2"], "dist": g["D2"], "T_cw": T2.tolist()})
    _write({"format": FORMAT, "frames": frames, "pairs": pairs, "importer": "stereo-rig"}, out)
    return {"frames": len(frames), "pairs": len(pairs)}


def disparity_pair_to_posed(left: Path, right: Path, disparity: Path, out: Path, scale: float = 1.0) -> dict:
    """A rectified pair with a dense left disparity map (0 = unknown; right x = x − d) → posed JSON."""
    base = Path(out).resolve().parent
    frames = [{"image": _rel(left, base), "disparity": _rel(disparity, base), "disparity_scale": scale},
              {"image": _rel(right, base)}]
    _write({"format": FORMAT, "frames": frames, "pairs": [[0, 1]], "importer": "disparity"}, out)
    return {"frames": 2, "pairs": 1}


# --- COLMAP -----------------------------------------------------------------------------------------

_OPENCV_DIST = {  # COLMAP camera model → (fx, fy, cx, cy, OpenCV distortion) from params
    "SIMPLE_PINHOLE": lambda p: (p[0], p[0], p[1], p[2], None),
    "PINHOLE": lambda p: (p[0], p[1], p[2], p[3], None),
    "SIMPLE_RADIAL": lambda p: (p[0], p[0], p[1], p[2], [p[3], 0, 0, 0]),
    "RADIAL": lambda p: (p[0], p[0], p[1], p[2], [p[3], p[4], 0, 0]),
    "OPENCV": lambda p: (p[0], p[1], p[2], p[3], list(p[4:8])),
}


def colmap_to_posed(model_dir: str | Path, images_dir: str | Path, out: Path, min_covisible: int = 50) -> dict:
    """A COLMAP sparse model → posed JSON over its *registered* images, with covisibility pairs
    (≥ min_covisible shared 3-D points). Records the registered count and mean reprojection error."""
    import pycolmap

    try:
        rec = pycolmap.Reconstruction(str(model_dir))
    except Exception as e:  # noqa: BLE001 - empty / corrupt model folder
        raise ValueError(f"{model_dir}: not a readable COLMAP model ({e})") from e
    if rec.num_reg_images() < 2:
        raise ValueError(f"{model_dir}: {rec.num_reg_images()} registered image(s), need at least 2")
    base = Path(out).resolve().parent
    ids = sorted(rec.reg_image_ids())
    frames, index, skipped = [], {}, []
    for iid in ids:
        im = rec.image(iid)
        cam = rec.camera(im.camera_id)
        conv = _OPENCV_DIST.get(cam.model_name)
        if conv is None:
            skipped.append(f"{im.name}: camera model {cam.model_name} not supported")
            continue
        fx, fy, cx, cy, dist = conv(list(cam.params))
        T = np.eye(4)
        T[:3, :] = np.asarray(im.cam_from_world().matrix())
        index[iid] = len(frames)
        frames.append({"image": _rel(Path(images_dir) / im.name, base), "K": [[fx, 0, cx], [0, fy, cy], [0, 0, 1]],
                       "dist": dist, "T_cw": T.tolist()})
    seen: dict[int, set[int]] = {}
    for iid in index:
        seen[iid] = {p.point3D_id for p in rec.image(iid).points2D if p.has_point3D()}
    pairs = []
    keys = list(index)
    for a in range(len(keys)):
        for b in range(a + 1, len(keys)):
            if len(seen[keys[a]] & seen[keys[b]]) >= min_covisible:
                pairs.append([index[keys[a]], index[keys[b]]])
    stats = {"registered": rec.num_reg_images(), "points3D": rec.num_points3D(),
             "mean_reprojection_error_px": float(rec.compute_mean_reprojection_error()), "pairs": len(pairs),
             "skipped": skipped}
    _write({"format": FORMAT, "frames": frames, "pairs": pairs, "importer": "colmap", "colmap": stats}, out)
    return stats


def run_sfm(images: list[Path], work: Path, sequential: bool = False, quiet: bool = False,
            single_camera: bool | None = None, seed: int = 0) -> tuple[Path, Path, dict]:
    """pycolmap SIFT extraction, exhaustive (or sequential) matching and incremental mapping on CPU.
    Returns (model folder of the largest reconstruction, images folder, stats).

    single_camera (default: = sequential, i.e. video frames) shares one intrinsics model across
    all images; COLMAP's AUTO mode otherwise gives every EXIF-less frame its own camera, which
    on Megamind's 24 frames registered anywhere from 2 to 16 images from run to run. The seed
    goes to COLMAP's global RNG, two-view RANSAC and the mapper, and every stage runs on one
    thread: with threads, the same seed still gave different keypoints (extraction), different
    verified pairs now and then (matching) and different bundle-adjustment results (mapping)."""
    import pycolmap

    if quiet:  # COLMAP logs every step through glog on stderr
        pycolmap.logging.minloglevel = pycolmap.logging.WARNING
    single = sequential if single_camera is None else single_camera
    work = Path(work)
    img_dir = work / "images"
    if work.exists():
        shutil.rmtree(work)
    img_dir.mkdir(parents=True)
    for p in images:
        shutil.copy(p, img_dir / Path(p).name)
    db = work / "database.db"
    pycolmap.set_random_seed(seed)
    mode = pycolmap.CameraMode.SINGLE if single else pycolmap.CameraMode.AUTO
    extract = pycolmap.FeatureExtractionOptions()
    extract.num_threads = 1
    pycolmap.extract_features(db, img_dir, camera_mode=mode, extraction_options=extract,
                              device=pycolmap.Device.cpu)
    match, verify = pycolmap.FeatureMatchingOptions(), pycolmap.TwoViewGeometryOptions()
    match.num_threads, verify.ransac.random_seed = 1, seed
    (pycolmap.match_sequential if sequential else pycolmap.match_exhaustive)(
        db, matching_options=match, verification_options=verify, device=pycolmap.Device.cpu)
    opts = pycolmap.IncrementalPipelineOptions()
    opts.random_seed, opts.num_threads = seed, 1
    maps = pycolmap.incremental_mapping(db, img_dir, work / "sparse", options=opts)
    if not maps:
        raise ValueError(f"SfM registered no model from {len(images)} images")
    best = max(maps, key=lambda k: maps[k].num_reg_images())
    model = work / "sparse" / str(best)
    return model, img_dir, {"images": len(images), "registered": maps[best].num_reg_images(),
                            "mean_reprojection_error_px": float(maps[best].compute_mean_reprojection_error()),
                            "single_camera": single, "seed": seed}


def video_frames(video: Path, out_dir: Path, stride: int) -> list[Path]:
    """Every stride-th frame of a video as JPEG (for SfM)."""
    import cv2

    from .sources import video as vsrc

    out_dir.mkdir(parents=True, exist_ok=True)
    info = vsrc.probe(str(video))
    paths = []
    for i, fr in vsrc.read(str(video), list(range(0, info["n_frames"], stride)), None):
        if isinstance(fr, str):
            continue
        p = out_dir / f"frame{i:06d}.jpg"
        cv2.imwrite(str(p), cv2.cvtColor(fr.image, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, 95])
        paths.append(p)
    return paths


# --- OANet / CLNet HDF5 dumps --------------------------------------------------------------------------

HDF5_GROUPS = ("xs", "ys", "Rs", "ts", "ratios", "mutuals", "cx1s", "cy1s", "cx2s", "cy2s", "f1s", "f2s")


def hdf5_to_dataset(path: Path, out: Path, shard_maxcount: int = 1000, name: str | None = None) -> dict:
    """An OANet/CLNet dump (yfcc-sift-2000-*.hdf5, sun3d-sift-2000-*.hdf5: groups xs, ys, Rs, ts,
    ratios, mutuals, cx1s, cy1s, cx2s, cy2s, f1s, f2s, one dataset per pair "0", "1", …) → dcorr
    shards + manifests with the same sample contract (pixels from the stored normalisation, gt_err =
    the dump's epipolar distances, kept = all, score = 1 − ratio, GT pose in meta)."""
    import h5py

    from dcorr.manifests.schema import dcorr_version

    from .labels import EPI_TH
    from .writer import UnitWriter, encode_sample

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    stem = (name or Path(path).stem).replace(".", "_")
    rows, n = [], 0
    with h5py.File(path, "r") as h5:
        missing = [g for g in HDF5_GROUPS[:4] + ("cx1s", "cy1s", "cx2s", "cy2s", "f1s", "f2s") if g not in h5]
        if missing:
            raise ValueError(f"{path}: missing groups {missing} (expected {', '.join(HDF5_GROUPS)})")
        keys = sorted(h5["xs"].keys(), key=int)
        writer = UnitWriter(out, f"h5-{stem}", shard_maxcount, 512e6)
        for k in keys:
            xs = np.asarray(h5["xs"][k], np.float64).reshape(-1, 4)
            ys = np.asarray(h5["ys"][k], np.float64).reshape(-1)
            R = np.asarray(h5["Rs"][k], np.float64).reshape(3, 3)
            t = np.asarray(h5["ts"][k], np.float64).reshape(3)
            f1, f2 = np.asarray(h5["f1s"][k]).reshape(-1), np.asarray(h5["f2s"][k]).reshape(-1)
            f1 = np.r_[f1, f1][:2] if f1.size == 1 else f1[:2]
            f2 = np.r_[f2, f2][:2] if f2.size == 1 else f2[:2]
            c1 = (float(np.asarray(h5["cx1s"][k]).ravel()[0]), float(np.asarray(h5["cy1s"][k]).ravel()[0]))
            c2 = (float(np.asarray(h5["cx2s"][k]).ravel()[0]), float(np.asarray(h5["cy2s"][k]).ravel()[0]))
            K1 = np.array([[f1[0], 0, c1[0]], [0, f1[1], c1[1]], [0, 0, 1]])
            K2 = np.array([[f2[0], 0, c2[0]], [0, f2[1], c2[1]], [0, 0, 1]])
            corr = np.c_[xs[:, :2] * f1 + c1, xs[:, 2:] * f2 + c2].astype(np.float32)
            ratio = np.asarray(h5["ratios"][k]).reshape(-1) if "ratios" in h5 else np.zeros(len(xs))
            key = f"{stem}-{int(k):06d}"
            size = lambda c: [int(round(2 * c[0] + 1)), int(round(2 * c[1] + 1))]  # noqa: E731 (centred principal point)
            meta = {"key": key, "source": str(path), "source_kind": "hdf5", "domain": "",
                    "frames": [{"index": int(k), "name": "", "timestamp": None, "size": size(c1), "scale": 1.0,
                                "K": K1.tolist(), "dist": None, "gt_note": "size estimated as 2·c"},
                               {"index": int(k), "name": "", "timestamp": None, "size": size(c2), "scale": 1.0,
                                "K": K2.tolist(), "dist": None, "gt_note": "size estimated as 2·c"}],
                    "matcher": {"name": "hdf5-import"}, "filter": {"name": "none"}, "filter_model": None,
                    "filter_model_kind": None, "resize_long_side": None, "normalisation": {"kind": "intrinsics"},
                    "gt": {"R": R.tolist(), "t": t.tolist(), "label_kind": "epipolar"}, "seed": 0}
            arrays = {"corr": corr, "kept": np.ones(len(corr), bool), "score": (1 - ratio).astype(np.float32),
                      "gt_err": ys.astype(np.float32)}
            shard = writer.write(encode_sample(key, arrays, meta))
            inl = ys < EPI_TH
            rows.append({"pair_key": key, "unit": writer.unit, "shard": shard, "source": str(path), "source_kind": "hdf5",
                         "domain": "", "frame0": int(k), "frame1": int(k), "matcher": "hdf5-import", "filter": "none",
                         "n_putative": len(corr), "n_kept": len(corr), "outlier_ratio_gt": float(1 - inl.mean()),
                         "n_labelled": len(corr), "label_kind": "epipolar", "kept_precision_gt": float(inl.mean()),
                         "kept_recall_gt": 1.0, "width0": size(c1)[0], "height0": size(c1)[1], "width1": size(c2)[0],
                         "height1": size(c2)[1], "status": "ok"})
            n += 1
        writer.commit(rows)
    summary = {"source": str(path), "pairs_ok": n, "dcorr_version": dcorr_version(), "importer": "hdf5",
               "complete": True, "status_counts": {"ok": n},
               "shards": sorted(p.name for p in (out / "shards").glob("*.tar"))}
    (out / "dataset.json").write_text(json.dumps(summary, indent=2))
    return summary
