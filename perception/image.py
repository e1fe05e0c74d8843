"""Checking and resizing the images perception is given."""

from __future__ import annotations

import cv2
import numpy as np


class PerceptionError(ValueError):
    """An image perception cannot work on; the message says what is wrong with it."""


#: Smallest side perception accepts (pixels): below it there are too few lines and segments.
MIN_SIDE = 32


def check_rgb(image: np.ndarray, what: str = "image") -> np.ndarray:
    """Return ``image`` as a contiguous (H, W, 3) uint8 RGB array, or raise PerceptionError.

    Accepts (H, W, 3) uint8 only (``what`` names the image in the message): greyscale,
    RGBA, floating point, empty and tiny images are refused with what was found instead.
    """
    if not isinstance(image, np.ndarray):
        raise PerceptionError(f"{what}: expected a numpy array, got {type(image).__name__}")
    if image.size == 0:
        raise PerceptionError(f"{what}: empty image (shape {image.shape})")
    if image.ndim != 3 or image.shape[2] != 3:
        raise PerceptionError(f"{what}: expected an RGB image of shape (H, W, 3), got shape {image.shape}")
    if image.dtype != np.uint8:
        raise PerceptionError(f"{what}: expected uint8 pixels, got {image.dtype}")
    if min(image.shape[:2]) < MIN_SIDE:
        raise PerceptionError(f"{what}: {image.shape[1]}x{image.shape[0]} pixels is too small "
                              f"(at least {MIN_SIDE} on each side)")
    return np.ascontiguousarray(image)


def resize_to_width(image: np.ndarray, width: int, interpolation: int = cv2.INTER_AREA) -> np.ndarray:
    """``image`` scaled (aspect kept) to ``width`` pixels across; unchanged if already that wide."""
    h, w = image.shape[:2]
    if w == width:
        return image
    return cv2.resize(image, (width, max(1, round(h * width / w))), interpolation=interpolation)
