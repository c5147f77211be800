"""Synthetic scenes with exact geometry: textured rectangles ray-cast along a smooth camera path.

`synthetic:NAME` is one of SCENES; `synthetic:NAME@S` is scene S of NAME's family: the same image
size and camera, a new layout (boxes: number, places, sizes), new textures on every surface, new
posters and a new camera path, all drawn from the scene seed S. Different scene seeds give
disjoint scenes (train / eval splits by scene, not only by trajectory); the build seed still
perturbs the trajectory and the sensor noise.

Each frame comes with exact intrinsics K, world-to-camera pose and a z-depth map, so every
correspondence has a true label. Textures are real photographs bundled with scikit-image (offline),
so SIFT and learned features behave as on real images; seeded noise keeps them from being too clean.
World axes follow OpenCV cameras: x right, y down, z forward.
"""
from __future__ import annotations

import math
import zlib
from dataclasses import dataclass, replace
from functools import lru_cache

import cv2
import numpy as np

from ..frames import make_frame


@dataclass(frozen=True)
class Quad:
    """A textured rectangle: origin + s·a + r·b for s, r ∈ [0, 1]; `tile` metres per texture repeat."""

    origin: tuple[float, float, float]
    a: tuple[float, float, float]
    b: tuple[float, float, float]
    texture: str
    tile: float = 0.0  # 0: stretch the texture once over the whole rectangle
    shade: float = 1.0


@dataclass(frozen=True)
class Scene:
    quads: tuple[Quad, ...]
    n_frames: int = 300
    width: int = 640
    height: int = 480
    focal: float = 525.0
    fps: float = 30.0
    # camera centre moves start → end with a vertical bob, looking at `target` (which sways sideways)
    start: tuple[float, float, float] = (-1.2, -0.1, 0.0)
    end: tuple[float, float, float] = (1.2, 0.1, 1.2)
    target: tuple[float, float, float] = (0.0, 0.2, 5.0)
    sway: float = 0.6
    target_follows: bool = False  # target relative to the camera centre: translation-dominated motion
    noise: float = 2.0  # sensor noise sigma, grey levels


def _box(cx: float, cz: float, size: float, height: float, floor_y: float,
         textures: tuple[str, str, str]) -> list[Quad]:
    """Four visible sides + top of an axis-aligned box standing on the floor (y down: top is floor_y - height)."""
    h, s = size / 2, size
    x0, x1, z0, z1, top = cx - h, cx + h, cz - h, cz + h, floor_y - height
    return [
        Quad((x0, top, z0), (s, 0, 0), (0, height, 0), textures[0], shade=1.0),   # front (faces −z)
        Quad((x0, top, z1), (0, 0, -s), (0, height, 0), textures[1], shade=0.75),  # left side
        Quad((x1, top, z0), (0, 0, s), (0, height, 0), textures[1], shade=0.85),   # right side
        Quad((x0, top, z1), (s, 0, 0), (0, 0, -s), textures[2], shade=1.1),        # top
        Quad((x1, top, z1), (-s, 0, 0), (0, height, 0), textures[0], shade=0.7),   # back
    ]


def _default_quads() -> tuple[Quad, ...]:
    floor = 1.5
    room = [
        Quad((-5, floor, -1), (10, 0, 0), (0, 0, 9), "gravel", tile=1.6, shade=0.9),        # floor
        Quad((-5, -2.5, 7.5), (10, 0, 0), (0, floor + 2.5, 0), "coffee", tile=0.0),        # back wall
        Quad((-3.5, -2.5, -1), (0, 0, 8.5), (0, floor + 2.5, 0), "brick", tile=1.5, shade=0.8),  # left wall
        Quad((3.5, -2.5, 7.5), (0, 0, -8.5), (0, floor + 2.5, 0), "immunohistochemistry", tile=2.0),  # right
        Quad((-1.8, -1.2, 7.45), (2.2, 0, 0), (0, 1.6, 0), "astronaut"),                   # poster
        Quad((0.8, -1.0, 7.45), (2.0, 0, 0), (0, 1.4, 0), "rocket"),                        # poster
    ]
    room += _box(-1.0, 3.6, 1.0, 1.0, floor, ("chelsea", "hubble_deep_field", "grass"))
    room += _box(1.3, 4.6, 0.9, 1.6, floor, ("retina", "camera", "moon"))
    return tuple(room)


SCENES: dict[str, Scene] = {
    # a room: floor, three walls, two posters, two boxes at different depths
    "default": Scene(quads=_default_quads()),
    # one textured plane: every pair is related by an exact homography
    "plane": Scene(
        quads=(Quad((-4, -3, 5), (8, 0, 0), (0, 6, 0), "hubble_deep_field"),),
        start=(-1.5, -0.4, 0.0), end=(1.5, 0.4, 1.0), target=(0.0, 0.0, 5.0), sway=0.4, target_follows=True,
    ),
    # a short, small variant for tests and quick looks
    "small": Scene(quads=_default_quads(), n_frames=60, width=320, height=240, focal=262.5),
    # another camera and motion (the experiment's fine-tuning domain): a wide-angle lens (≈ 94° across)
    # looking ahead while it travels, where `default` orbits a fixed target with a 63° lens
    "wide": Scene(quads=_default_quads(), focal=300.0, target_follows=True, target=(0.0, 0.2, 5.0)),
}


WALLS = ("gravel", "brick", "coffee", "immunohistochemistry", "grass", "moon", "page", "coins", "text")
PHOTOS = ("astronaut", "rocket", "chelsea", "hubble_deep_field", "retina", "camera", "coffee", "cat", "moon", "grass",
          "immunohistochemistry", "brick", "gravel", "coins")


def _random_room(rng: np.random.Generator) -> tuple[Quad, ...]:
    floor = float(rng.uniform(1.3, 1.7))
    w = rng.choice(WALLS, 4, replace=False)
    room = [
        Quad((-5, floor, -1), (10, 0, 0), (0, 0, 9), str(w[0]), tile=float(rng.uniform(1.2, 2.2)), shade=0.9),
        Quad((-5, -2.5, 7.5), (10, 0, 0), (0, floor + 2.5, 0), str(w[1]), tile=float(rng.choice([0.0, 2.5]))),
        Quad((-3.5, -2.5, -1), (0, 0, 8.5), (0, floor + 2.5, 0), str(w[2]), tile=float(rng.uniform(1.2, 2.2)),
             shade=0.8),
        Quad((3.5, -2.5, 7.5), (0, 0, -8.5), (0, floor + 2.5, 0), str(w[3]), tile=float(rng.uniform(1.2, 2.5))),
    ]
    for _ in range(int(rng.integers(1, 4))):  # posters on the back wall
        pw, ph = rng.uniform(1.2, 2.4), rng.uniform(1.0, 1.8)
        room.append(Quad((float(rng.uniform(-3.0, 3.0 - pw)), float(rng.uniform(-2.2, -0.2)), 7.45), (float(pw), 0, 0),
                         (0, float(ph), 0), str(rng.choice(PHOTOS))))
    for _ in range(int(rng.integers(1, 5))):  # boxes on the floor
        room += _box(float(rng.uniform(-2.2, 2.2)), float(rng.uniform(2.8, 6.0)), float(rng.uniform(0.5, 1.3)),
                     float(rng.uniform(0.4, 1.9)), floor, tuple(str(t) for t in rng.choice(PHOTOS, 3)))
    return tuple(room)


def _random_scene(base: Scene, family: str, seed: int) -> Scene:
    rng = np.random.default_rng([seed, 7919])
    if family == "plane":
        quads = (Quad((-4, -3, float(rng.uniform(4.0, 6.0))), (8, 0, float(rng.uniform(-1.5, 1.5))), (0, 6, 0),
                      str(rng.choice(PHOTOS))),)
    else:
        quads = _random_room(rng)
    sx, ex = rng.uniform(-1.6, -0.6), rng.uniform(0.6, 1.6)
    return replace(base, quads=quads, start=(float(sx), float(rng.uniform(-0.3, 0.1)), float(rng.uniform(-0.3, 0.3))),
                   end=(float(ex), float(rng.uniform(-0.1, 0.3)), float(rng.uniform(0.6, 1.6))),
                   target=(float(rng.uniform(-0.8, 0.8)), float(rng.uniform(0.0, 0.4)), 5.0),
                   sway=float(rng.uniform(0.3, 0.8)))


def parse_name(name: str) -> tuple[str, int | None]:
    """'default@3' → ('default', 3); 'small' → ('small', None). ValueError for unknown names."""
    family, at, seed = name.partition("@")
    family = family or "default"
    if family not in SCENES:
        raise ValueError(f"unknown synthetic scene {family!r}; known: {', '.join(sorted(SCENES))} (optionally @SEED)")
    if not at:
        return family, None
    if not seed.isdigit():
        raise ValueError(f"synthetic:{name}: the scene seed after '@' must be a non-negative integer")
    return family, int(seed)


@lru_cache(maxsize=64)
def scene(name: str) -> Scene:
    """The Scene a source name (`default`, `small@4`) stands for."""
    family, seed = parse_name(name)
    return SCENES[family] if seed is None else _random_scene(SCENES[family], family, seed)


@lru_cache(maxsize=32)
def _texture(name: str) -> np.ndarray:
    """A bundled scikit-image photograph as float32 RGB; procedural noise when it is unavailable."""
    try:
        import skimage.data

        img = np.asarray(getattr(skimage.data, name)())
        if img.dtype == bool:
            img = img.astype(np.uint8) * 255
        if img.ndim == 2:
            img = np.repeat(img[..., None], 3, axis=2)
        img = img[..., :3]
    except Exception:  # fallback: seeded multi-scale noise, still texture-rich for SIFT
        rng = np.random.default_rng(zlib.crc32(name.encode()))  # not hash(): salted per process
        img = sum(cv2.resize(rng.random((s, s)).astype(np.float32), (512, 512)) for s in (8, 32, 128))
        img = np.repeat((img / 3 * 255)[..., None], 3, axis=2)
    return img.astype(np.float32)


def intrinsics(scene: Scene) -> np.ndarray:
    return np.array([[scene.focal, 0, (scene.width - 1) / 2], [0, scene.focal, (scene.height - 1) / 2], [0, 0, 1]])


def pose(scene: Scene, k: int, seed: int) -> np.ndarray:
    """World-to-camera 4×4 pose of frame k: a smooth look-at path, slightly perturbed by the seed."""
    tau = k / max(scene.n_frames - 1, 1)
    rng = np.random.default_rng(seed)
    phase = rng.uniform(0, 2 * math.pi, size=3)
    s, e = np.array(scene.start), np.array(scene.end)
    c = s + (e - s) * tau
    c = c + 0.05 * np.sin(2 * math.pi * tau * np.array([1.3, 2.1, 0.7]) + phase)
    target = np.array(scene.target) + np.array([scene.sway * math.sin(2 * math.pi * tau + phase[0]), 0.0, 0.0])
    if scene.target_follows:
        target = target + c
    fwd = target - c
    fwd /= np.linalg.norm(fwd)
    right = np.cross(np.array([0.0, 1.0, 0.0]), fwd)
    right /= np.linalg.norm(right)
    down = np.cross(fwd, right)
    R = np.stack([right, down, fwd])
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, -R @ c
    return T


def _window(K, R, t, o, a, b, W, H):
    """Pixel window (x0, x1, y0, y1) that can see the quad; the whole image if a corner is behind the camera."""
    corners = np.stack([o, o + a, o + b, o + a + b]) @ R.T + t
    if (corners[:, 2] <= 1e-3).any():
        return (0, W, 0, H) if (corners[:, 2] > 1e-3).any() else None
    uv = corners @ K.T
    uv = uv[:, :2] / uv[:, 2:]
    x0, y0 = np.floor(uv.min(0)).astype(int)
    x1, y1 = np.ceil(uv.max(0)).astype(int) + 1
    x0, y0, x1, y1 = max(x0, 0), max(y0, 0), min(x1, W), min(y1, H)
    return None if (x0 >= x1 or y0 >= y1) else (x0, x1, y0, y1)


def render(scene: Scene, T: np.ndarray, seed: int | None = None, frame: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Ray-cast the scene. Returns (RGB uint8 (H, W, 3), z-depth float32 (H, W), NaN where nothing is hit)."""
    W, H = scene.width, scene.height
    K = intrinsics(scene)
    R, t = T[:3, :3], T[:3, 3]
    C = -R.T @ t
    Kinv_R = (R.T @ np.linalg.inv(K)).astype(np.float32)  # pixel (x, y, 1) → world ray with z_cam = 1
    depth = np.full((H, W), np.inf, np.float32)
    image = np.zeros((H, W, 3), np.float32)
    for q in scene.quads:
        o, a, b = (np.asarray(v, np.float64) for v in (q.origin, q.a, q.b))
        win = _window(K, R, t, o, a, b, W, H)
        if win is None:
            continue
        x0, x1, y0, y1 = win
        xs, ys = np.meshgrid(np.arange(x0, x1, dtype=np.float32), np.arange(y0, y1, dtype=np.float32))
        rays = np.stack([xs, ys, np.ones_like(xs)], -1) @ Kinv_R.T
        n = np.cross(a, b).astype(np.float32)
        with np.errstate(divide="ignore", invalid="ignore"):
            s = np.float32((o - C) @ n) / (rays @ n)
            P = (C - o).astype(np.float32) + s[..., None] * rays
            al = P @ (a / (a @ a)).astype(np.float32)
            be = P @ (b / (b @ b)).astype(np.float32)
        sub_depth = depth[y0:y1, x0:x1]
        hit = (s > 1e-3) & (s < sub_depth) & (al >= 0) & (al <= 1) & (be >= 0) & (be <= 1)
        if not hit.any():
            continue
        tex = _texture(q.texture)
        th, tw = tex.shape[:2]
        if q.tile > 0:
            u = np.mod(al * np.float32(np.linalg.norm(a) / q.tile), 1.0) * (tw - 1)
            v = np.mod(be * np.float32(np.linalg.norm(b) / q.tile), 1.0) * (th - 1)
        else:
            u, v = al * (tw - 1), be * (th - 1)
        u = np.where(hit, u, 0).astype(np.float32)
        v = np.where(hit, v, 0).astype(np.float32)
        samp = cv2.remap(tex, u, v, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)
        sub_img = image[y0:y1, x0:x1]
        sub_img[hit] = samp[hit] * q.shade
        sub_depth[hit] = s[hit]
    if seed is not None and scene.noise > 0:
        rng = np.random.default_rng([seed, frame])
        image += rng.normal(0, scene.noise, image.shape).astype(np.float32)
    depth[~np.isfinite(depth)] = np.nan
    return np.clip(image, 0, 255).astype(np.uint8), depth.astype(np.float32)


def raycast_depth(scene: Scene, T: np.ndarray, pts: np.ndarray) -> np.ndarray:
    """Exact z-depth at sub-pixel points (N, 2) by ray-casting the quads (float64), NaN on a miss.
    Independent of the rendered depth map: the tests check labels against it."""
    K = intrinsics(scene)
    R, t = T[:3, :3], T[:3, 3]
    C = -R.T @ t
    rays = np.c_[(pts[:, 0] - K[0, 2]) / K[0, 0], (pts[:, 1] - K[1, 2]) / K[1, 1], np.ones(len(pts))] @ R
    best = np.full(len(pts), np.inf)
    for q in scene.quads:
        o, a, b = (np.asarray(v, np.float64) for v in (q.origin, q.a, q.b))
        n = np.cross(a, b)
        with np.errstate(divide="ignore", invalid="ignore"):
            s = ((o - C) @ n) / (rays @ n)
            P = C + s[:, None] * rays - o
            al, be = P @ a / (a @ a), P @ b / (b @ b)
            hit = (s > 1e-3) & (al >= 0) & (al <= 1) & (be >= 0) & (be <= 1)
        best = np.where(hit & (s < best), s, best)
    return np.where(np.isfinite(best), best, np.nan)


def probe(name: str) -> dict:
    sc = scene(name)
    return {"n_frames": sc.n_frames, "fps": sc.fps, "width": sc.width, "height": sc.height}


def read(name: str, indices: list[int], long_side: int | None, seed: int):
    sc = scene(name)
    K = intrinsics(sc)
    for i in sorted(set(indices)):
        T = pose(sc, i, seed)
        img, depth = render(sc, T, seed, i)
        yield i, make_frame(i, img, long_side, timestamp=i / sc.fps, name=f"synthetic:{name}#{i}", K=K, pose=T,
                            depth=depth)


def write_video(name: str, path: str, seed: int = 0, n_frames: int | None = None, fps: int = 30) -> None:
    """Encode a scene's frames to a video file with PyAV (H.264 when available, else MPEG-4)."""
    import av

    sc = scene(name)
    n = n_frames or sc.n_frames
    with av.open(path, "w") as out:
        try:
            st = out.add_stream("libx264", rate=fps)
            st.options = {"crf": "18", "preset": "veryfast"}
        except Exception:
            st = out.add_stream("mpeg4", rate=fps)
            st.bit_rate = 8_000_000
        st.width, st.height, st.pix_fmt = sc.width, sc.height, "yuv420p"
        for i in range(n):
            img, _ = render(sc, pose(sc, i, seed), seed, i)
            for pkt in st.encode(av.VideoFrame.from_ndarray(img, format="rgb24")):
                out.mux(pkt)
        for pkt in st.encode():
            out.mux(pkt)


# --- the source-kind interface (registry in sources/__init__.py) ---------------------------------

def plan(spec) -> dict:
    return probe(spec.path)


def frames(spec, indices: list[int], long_side: int | None, seed: int, max_pixels: int | None = None):
    return read(spec.path, indices, long_side, seed)


def inputs(spec) -> list[str]:
    return []  # rendered: no file is read


def image(meta: dict, side: int):
    """Frame `side` of a sample, rendered again from its scene and seed (RGB)."""
    f = meta["frames"][side]
    sc, seed = scene(meta["source"]), meta.get("seed", 0)
    return render(sc, pose(sc, f["index"], seed), seed, f["index"])[0]


def geometry(spec, indices: list[int], seed: int) -> dict:
    """Plan-time views (exact K, pose, depth) for --pairs overlap."""
    from ..overlap import View, map_lookup

    sc = scene(spec.path)
    out = {}
    for i in sorted(set(indices)):
        T = pose(sc, i, seed)
        depth = render(sc, T, seed, i)[1]
        out[i] = View(intrinsics(sc), T, (sc.width, sc.height), lambda px, d=depth: map_lookup(d, px))
    return out
