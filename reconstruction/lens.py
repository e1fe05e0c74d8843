"""Lens distortion: resampling between a camera's own (distorted) image and its pinhole image.

The geometry of the depth and fuse stages (plane-sweep homographies, TSDF integration) assumes a
pinhole camera. A camera whose COLMAP model has distortion parameters (SIMPLE_RADIAL, the pose
stage's default for a video without known intrinsics; RADIAL; OPENCV; ...) is resampled to its
**pinhole image**: the image the same K (:func:`reconstruction.sfm.camera_matrix`) would see
without the lens's distortion. Depth maps are stored in that pinhole image; images and labels
are resampled to it where they meet depth.

Pixel coordinates are COLMAP's (pixel centres at +0.5; :func:`reconstruction.depth.scale_intrinsics`),
at any image size of the calibrated aspect; ``cv2.remap`` addresses pixel indices, half a pixel
less. A model without distortion gives the identity (no resampling at all).
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import cv2
import numpy as np
import pycolmap

from reconstruction.sfm import camera_matrix


@dataclass(frozen=True)
class Lens:
    """A camera as COLMAP calibrated it, at the size of the images it was calibrated on."""

    model: str  #: COLMAP camera model name, e.g. ``SIMPLE_RADIAL``
    params: tuple[float, ...]  #: COLMAP's parameters of that model (focal lengths, principal point, distortion)
    width: int  #: calibrated image width, pixels
    height: int  #: calibrated image height, pixels

    def __post_init__(self) -> None:  # the store's lists become a hashable tuple
        object.__setattr__(self, "params", tuple(float(p) for p in self.params))

    @functools.cached_property
    def distorted(self) -> bool:
        """Whether the model has non-zero distortion (False: the camera is its own pinhole image)."""
        return not _camera(self).is_undistorted()


def _camera(lens: Lens) -> pycolmap.Camera:
    return pycolmap.Camera(model=lens.model, width=lens.width, height=lens.height, params=list(lens.params))


@functools.lru_cache(maxsize=16)
def _map(lens: Lens, size: tuple[int, int], to_pinhole: bool) -> np.ndarray:
    """(h, w, 2) float32 ``cv2.remap`` map at ``size`` (w, h): for each pixel of the target image
    (the pinhole image if ``to_pinhole``, else the camera's own), where it lies in the source."""
    w, h = size
    s = np.array([w / lens.width, h / lens.height])
    K = camera_matrix(lens.model, list(lens.params))
    f, c = np.array([K[0, 0], K[1, 1]]), K[:2, 2]
    u, v = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
    full = (np.c_[u.ravel(), v.ravel()] + 0.5) / s  # the target pixels' centres at the calibrated size
    cam = _camera(lens)
    if to_pinhole:
        x = (full - c) / f
        src = cam.img_from_cam(np.c_[x, np.ones(len(x))], check_cheirality=False)
    else:
        src = cam.cam_from_img(full) * f + c
    return (src * s - 0.5).reshape(h, w, 2).astype(np.float32)  # pixel indices at ``size``


def _remap(image: np.ndarray, lens: Lens, to_pinhole: bool, interpolation: int) -> np.ndarray:
    if not lens.distorted:
        return image
    h, w = image.shape[:2]
    if abs(w / h - lens.width / lens.height) > 0.02:
        raise ValueError(f"a {w}x{h} image is not of the calibrated {lens.width}x{lens.height} camera's aspect")
    m = _map(lens, (w, h), to_pinhole)
    border = (np.nan,) * 4 if image.dtype.kind == "f" else 0
    return cv2.remap(image, m[..., 0], m[..., 1], interpolation, borderMode=cv2.BORDER_CONSTANT,
                     borderValue=border)


def to_pinhole(image: np.ndarray, lens: Lens, interpolation: int = cv2.INTER_LINEAR) -> np.ndarray:
    """The camera's own image (H, W[, C], any size of the calibrated aspect) resampled to its
    pinhole image of the same size; pixels the camera did not see are 0 (NaN for float images).
    Use ``cv2.INTER_NEAREST`` for labels and depth."""
    return _remap(image, lens, True, interpolation)


def to_camera(image: np.ndarray, lens: Lens, interpolation: int = cv2.INTER_NEAREST) -> np.ndarray:
    """A pinhole image (a depth map, H×W[×C]) resampled back to the camera's own pixels, same size."""
    return _remap(image, lens, False, interpolation)
