"""The frame record every source yields, and the image helpers the sources share."""
from __future__ import annotations

import os
from dataclasses import dataclass, field

import cv2
import numpy as np

from .conf import DEFAULT_LONG_SIDE, MAX_PIXELS  # noqa: F401 - the frame helpers' defaults


@dataclass
class Frame:
    """One decoded frame (or image) with whatever geometry the source knows.

    image: (H, W, 3) uint8 RGB or (H, W) uint8 grey, at matching resolution (after resize).
    scale: matching-resolution pixels per original pixel (1.0 when not resized).
    orig_size: (width, height) of the original image; correspondences are stored in these pixels.
    K: (3, 3) float64 intrinsics of the *original* image, or None.
    pose: (4, 4) float64 world-to-camera [R | t], or None.
    depth: (Hd, Wd) float32 z-depth in metres, NaN where unknown, or None; registered to the image
        (same size) unless depth_K gives the depth camera's own intrinsics (same pose).
    dist: OpenCV distortion coefficients (k1, k2, p1, p2[, k3]) of the original image, or None.
    disparity: (H, W) float32 left-image disparity of a rectified pair (x2 = x1 − d), NaN unknown.
    """

    index: int
    image: np.ndarray
    orig_size: tuple[int, int]
    scale: float = 1.0
    timestamp: float | None = None
    name: str = ""
    K: np.ndarray | None = None
    pose: np.ndarray | None = None
    depth: np.ndarray | None = None
    depth_K: np.ndarray | None = None
    dist: np.ndarray | None = None
    disparity: np.ndarray | None = None
    extra: dict = field(default_factory=dict)

    @property
    def gray(self) -> np.ndarray:
        if self.image.ndim == 2:
            return self.image
        return cv2.cvtColor(self.image, cv2.COLOR_RGB2GRAY)


def resize_long_side(image: np.ndarray, long_side: int | None) -> tuple[np.ndarray, float]:
    """Resize so that max(H, W) == long_side (never upsample). Returns (image, scale)."""
    h, w = image.shape[:2]
    if not long_side or max(h, w) <= long_side:
        return image, 1.0
    scale = long_side / max(h, w)
    size = (max(1, round(w * scale)), max(1, round(h * scale)))
    return cv2.resize(image, size, interpolation=cv2.INTER_AREA), scale


def make_frame(index: int, image: np.ndarray, long_side: int | None, orig_size: tuple[int, int] | None = None,
               **kw) -> Frame:
    """orig_size: the file's size when `image` was decoded at a reduced size (JPEG scaling)."""
    h, w = image.shape[:2]
    small, scale = resize_long_side(image, long_side)
    if orig_size is not None and tuple(orig_size) != (w, h):  # decoded reduced: scale against the file's size
        scale = max(small.shape[:2]) / max(orig_size)
    return Frame(index=index, image=small, orig_size=tuple(orig_size or (w, h)), scale=scale, **kw)


def rescale(frame: Frame, long_side: int | None, upscale: bool = False, interp: str = "linear") -> Frame:
    """The protocols' resize of a frame read at its original size: to long_side, enlarging only with
    `upscale` (cv2.INTER_LINEAR), shrinking with cv2.INTER_LINEAR (SuperGlue's process_resize +
    cv2.resize, LoFTR's test loader) or INTER_AREA; size round(w·s) × round(h·s). Only the matching
    image changes: correspondences, depth and labels stay in original pixels."""
    w, h = frame.orig_size
    if not long_side or max(w, h) == long_side or (max(w, h) < long_side and not upscale):
        return frame
    scale = long_side / max(w, h)
    area = scale < 1 and interp == "area"
    frame.image = cv2.resize(frame.image, (max(1, round(w * scale)), max(1, round(h * scale))),
                             interpolation=cv2.INTER_AREA if area else cv2.INTER_LINEAR)
    frame.scale = scale
    return frame


def not_regular(path: str) -> str | None:
    """Why `path` must not be opened (missing, a FIFO, socket or device: a FIFO would block the
    reader forever), or None for a regular file (a symlink to one is fine)."""
    if not os.path.exists(path):
        return f"no such file: {path}"
    if not os.path.isfile(path):
        return f"not a regular file (a FIFO, socket or device): {path}"
    return None


def image_size(path: str) -> tuple[int, int] | None:
    """(width, height) from the file header only (Pillow reads no pixels); None if not an image."""
    from PIL import Image

    Image.MAX_IMAGE_PIXELS = None  # dcorr applies its own limit (max_pixels) to the size read here
    try:
        with Image.open(path) as im:
            return im.size
    except Exception:  # noqa: BLE001 - Pillow raises many types for non-images
        return None


def _truncated_jpeg(data: bytes) -> bool:
    """A JPEG must end with the end-of-image marker (FF D9), allowing trailing padding / trailers
    after it; libjpeg decodes a cut file to a grey lower half and only warns."""
    if data[:2] != b"\xff\xd8":
        return False
    eoi = data.rfind(b"\xff\xd9")
    return eoi < 0 or eoi < 0.5 * len(data)


_REDUCED = {2: cv2.IMREAD_REDUCED_COLOR_2, 4: cv2.IMREAD_REDUCED_COLOR_4, 8: cv2.IMREAD_REDUCED_COLOR_8}


def load_image(path: str, max_pixels: int | None = MAX_PIXELS, long_side: int | None = None):
    """RGB uint8 (H, W, 3) of an image file and its original (w, h), or an error string (a skip reason).
    Refuses headers over max_pixels, truncated JPEGs and undecodable files. With long_side, a JPEG
    much larger than it is decoded at 1/2, 1/4 or 1/8 scale (libjpeg's own scaling): a 12000×9000
    photo then never exists in memory at full size."""
    why = not_regular(path)
    if why:
        return f"unreadable image: {why}"
    size = image_size(path)
    if size is None:
        return f"unreadable image: {path}"
    w, h = size
    if max_pixels and w * h > max_pixels:
        return f"image {w}×{h} exceeds {max_pixels / 1e6:.0f} MP (decompression-bomb guard): {path}"
    try:
        data = np.fromfile(path, np.uint8)
    except OSError as e:
        return f"unreadable image: {path} ({e.strerror})"
    if _truncated_jpeg(data.tobytes()):
        return f"truncated JPEG (no end-of-image marker): {path}"
    factor = max([r for r in _REDUCED if long_side and max(w, h) / r >= long_side] or [1])
    img = cv2.imdecode(data, _REDUCED.get(factor, cv2.IMREAD_COLOR))
    if img is None:
        return f"unreadable image: {path}"
    return cv2.cvtColor(img, cv2.COLOR_BGR2RGB), (w, h)
