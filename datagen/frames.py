"""The frame record every source yields, and the small image helpers the stages share."""
from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np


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


def make_frame(index: int, image: np.ndarray, long_side: int | None, **kw) -> Frame:
    h, w = image.shape[:2]
    small, scale = resize_long_side(image, long_side)
    return Frame(index=index, image=small, orig_size=(w, h), scale=scale, **kw)
