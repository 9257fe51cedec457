"""Colour, depth and label images read with PIL (errors name the file and the field) and
resampled to a frame size."""

from __future__ import annotations

from pathlib import Path

import numpy as np
from PIL import Image


def read_image(path: Path, field: str) -> np.ndarray:
    if not path.is_file():
        raise ValueError(f"{path}: missing file")
    try:
        with Image.open(path) as im:
            im.load()
            return np.array(im)
    except (OSError, SyntaxError, ValueError) as e:
        raise ValueError(f"{path}: field '{field}' is not a readable image ({e})") from None


def resize_image(a: np.ndarray, w: int, h: int, resample: int) -> np.ndarray:
    """``a`` ([H,W] or [H,W,C] uint8, or int64 labels) resampled to ``w`` x ``h`` with PIL's ``resample``."""
    if a.shape[:2] == (h, w):
        return a
    if a.dtype == np.int64:
        im = Image.fromarray(a.astype(np.int32), mode="I")
        return np.array(im.resize((w, h), resample)).astype(np.int64)
    return np.array(Image.fromarray(a).resize((w, h), resample))
