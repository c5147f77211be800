"""COLMAP models → posed JSON with covisibility pairs, and pycolmap SfM runs."""
from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np

from ..sources.posed import FORMAT
from .common import ImporterError, rel, write_posed

_OPENCV_DIST = {  # COLMAP camera model → (fx, fy, cx, cy, OpenCV distortion) from params
    "SIMPLE_PINHOLE": lambda p: (p[0], p[0], p[1], p[2], None),
    "PINHOLE": lambda p: (p[0], p[1], p[2], p[3], None),
    "SIMPLE_RADIAL": lambda p: (p[0], p[0], p[1], p[2], [p[3], 0, 0, 0]),
    "RADIAL": lambda p: (p[0], p[0], p[1], p[2], [p[3], p[4], 0, 0]),
    "OPENCV": lambda p: (p[0], p[1], p[2], p[3], list(p[4:8])),
}


def read_model(model_dir: str | Path):
    import pycolmap

    from dcorr.manifests.store import check_regular

    try:
        for f in Path(model_dir).iterdir():  # pycolmap opens them itself: no FIFO may block it
            if f.suffix in (".bin", ".txt"):
                check_regular(f)
        rec = pycolmap.Reconstruction(str(model_dir))
    except Exception as e:  # noqa: BLE001 - empty / corrupt model folder, a FIFO
        raise ImporterError(f"{model_dir}: not a readable COLMAP model ({e})") from e
    if rec.num_reg_images() < 2:
        raise ImporterError(f"{model_dir}: {rec.num_reg_images()} registered image(s), need at least 2")
    return rec


def covisibility(seen: dict[int, set[int]], min_covisible: int) -> list[tuple[int, int, float]]:
    """(image a, image b, overlap) for pairs sharing ≥ min_covisible 3-D points; overlap =
    shared / max(points of a, points of b), i.e. the smaller of the two images' shared shares."""
    keys, out = sorted(seen), []
    for x in range(len(keys)):
        for y in range(x + 1, len(keys)):
            a, b = seen[keys[x]], seen[keys[y]]
            shared = len(a & b)
            if shared >= min_covisible:
                out.append((keys[x], keys[y], shared / max(len(a), len(b))))
    return out


def model_frames(rec, images_dir: Path, base: Path) -> tuple[list[dict], dict[int, int], list[str]]:
    """Registered images → posed frames (K, dist, T_cw), image id → frame index, skipped notes."""
    frames, index, skipped = [], {}, []
    for iid in sorted(rec.reg_image_ids()):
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
        frames.append({"image": rel(Path(images_dir) / im.name, base), "K": [[fx, 0, cx], [0, fy, cy], [0, 0, 1]],
                       "dist": dist, "T_cw": T.tolist()})
    return frames, index, skipped


def points_seen(rec, ids) -> dict[int, set[int]]:
    return {iid: {p.point3D_id for p in rec.image(iid).points2D if p.has_point3D()} for iid in ids}


def colmap_to_posed(model_dir: str | Path, images_dir: str | Path, out: Path, min_covisible: int = 50) -> dict:
    """A COLMAP sparse model → posed JSON over its *registered* images, with covisibility pairs
    (≥ min_covisible shared 3-D points) and their overlap. Records the registered count and mean
    reprojection error."""
    rec = read_model(model_dir)
    frames, index, skipped = model_frames(rec, Path(images_dir), Path(out).resolve().parent)
    cov = covisibility(points_seen(rec, index), min_covisible)
    pairs = [[index[a], index[b]] for a, b, _ in cov]
    stats = {"registered": rec.num_reg_images(), "points3D": rec.num_points3D(),
             "mean_reprojection_error_px": float(rec.compute_mean_reprojection_error()), "pairs": len(pairs),
             "skipped": skipped}
    write_posed({"format": FORMAT, "frames": frames, "pairs": pairs, "overlap": [round(o, 6) for *_, o in cov],
                 "importer": "colmap", "colmap": stats}, out)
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
        raise ImporterError(f"SfM registered no model from {len(images)} images")
    best = max(maps, key=lambda k: maps[k].num_reg_images())
    model = work / "sparse" / str(best)
    return model, img_dir, {"images": len(images), "registered": maps[best].num_reg_images(),
                            "mean_reprojection_error_px": float(maps[best].compute_mean_reprojection_error()),
                            "single_camera": single, "seed": seed}


def video_frames(video: Path, out_dir: Path, stride: int) -> list[Path]:
    """Every stride-th frame of a video as JPEG (for SfM)."""
    import cv2

    from ..sources import video as vsrc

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
