"""An ordered folder of images (sorted names) read with OpenCV."""
from __future__ import annotations

import cv2

from ..frames import make_frame


def read(files: tuple[str, ...], indices: list[int], long_side: int | None):
    for i in sorted(set(indices)):
        path = files[i]
        img = cv2.imread(path, cv2.IMREAD_COLOR)
        if img is None:
            yield i, f"unreadable image: {path}"
            continue
        img = cv2.cvtColor(img, cv2.COLOR_BGR2RGB)
        yield i, make_frame(i, img, long_side, name=path)
