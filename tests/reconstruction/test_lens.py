"""Lens distortion: a camera's own image resampled to its pinhole image and back."""

from __future__ import annotations

import cv2
import numpy as np
import pycolmap
import pytest

from reconstruction.depth import scale_intrinsics
from reconstruction.lens import Lens, to_camera, to_pinhole
from reconstruction.sfm import camera_matrix

#: 7-Scenes' colour camera as SfM calibrated it (SIMPLE_RADIAL: f, cx, cy, k).
LENS = Lens("SIMPLE_RADIAL", (498.0, 320.0, 240.0, -0.044), 640, 480)


def _dots(points: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """A float32 image of Gaussian dots (sigma 1.5 px) centred at ``points`` (N, 2) pixels."""
    u, v = np.meshgrid(np.arange(size[0], dtype=np.float32), np.arange(size[1], dtype=np.float32))
    img = np.zeros((size[1], size[0]), np.float32)
    for x, y in points:
        img += np.exp(-((u - x) ** 2 + (v - y) ** 2) / (2 * 1.5 ** 2))
    return img


def _centroids(img: np.ndarray, near: np.ndarray) -> np.ndarray:
    """The intensity centroid of ``img`` within 6 px of each of ``near`` (N, 2)."""
    u, v = np.meshgrid(np.arange(img.shape[1]), np.arange(img.shape[0]))
    out = []
    for x, y in near:
        w = np.where((u - x) ** 2 + (v - y) ** 2 <= 36, np.nan_to_num(img), 0)
        out.append([(w * u).sum() / w.sum(), (w * v).sum() / w.sum()])
    return np.array(out)


@pytest.mark.parametrize("width", [640, 320])
def test_points_land_where_the_pinhole_camera_sees_them(width):
    # Dots where the distorted camera sees a grid of rays; in its pinhole image they must lie
    # where K projects those rays (the corners move by ~10 px at 640 px, k = -0.044).
    s = width / 640
    size = (width, round(480 * s))
    rays = np.array([[x, y] for x in (-0.55, -0.3, 0.0, 0.3, 0.55) for y in (-0.42, 0.0, 0.42)])
    camera = pycolmap.Camera(model=LENS.model, width=640, height=480, params=list(LENS.params))
    seen = camera.img_from_cam(np.c_[rays, np.ones(len(rays))])  # pixels at 640 px
    seen = seen * s - 0.5  # pixel indices at this size (COLMAP's coordinates put pixel centres at +0.5)
    K = scale_intrinsics(camera_matrix(LENS.model, list(LENS.params)), s)
    pinhole = rays @ K[:2, :2].T + K[:2, 2] - 0.5
    assert np.abs(seen - pinhole).max() > 4.5 * s  # the lens moves them: the test would see a no-op
    found = _centroids(to_pinhole(_dots(seen, size), LENS), pinhole)
    assert np.abs(found - pinhole).max() < 0.1
    back = _centroids(to_camera(_dots(pinhole, size), LENS, cv2.INTER_LINEAR), seen)
    assert np.abs(back - seen).max() < 0.1


def test_a_camera_without_distortion_is_left_as_it_is():
    img = np.arange(48 * 64, dtype=np.float32).reshape(48, 64)
    for lens in (Lens("PINHOLE", (50.0, 50.0, 32.0, 24.0), 64, 48), Lens("SIMPLE_RADIAL", (50.0, 32.0, 24.0, 0.0), 64, 48)):
        assert not lens.distorted
        assert to_pinhole(img, lens) is img and to_camera(img, lens) is img


def test_unseen_pixels_are_unknown_and_a_wrong_aspect_is_refused():
    # Pincushion (k > 0): the pinhole image's corners lie outside what the camera saw.
    lens = Lens("SIMPLE_RADIAL", (300.0, 320.0, 240.0, 0.2), 640, 480)
    depth = to_pinhole(np.full((240, 320), 2.0, np.float32), lens, cv2.INTER_NEAREST)
    assert np.isnan(depth[0, 0]) and depth[120, 160] == 2.0
    rgb = to_pinhole(np.full((240, 320, 3), 200, np.uint8), lens)
    assert rgb[0, 0].tolist() == [0, 0, 0] and rgb[120, 160].tolist() == [200, 200, 200]
    points = to_pinhole(np.ones((240, 320, 3), np.float32), lens, cv2.INTER_NEAREST)  # a 3D point per pixel
    assert np.isnan(points[0, 0]).all() and (points[120, 160] == 1).all()
    with pytest.raises(ValueError, match="aspect"):
        to_pinhole(np.zeros((100, 100), np.float32), lens)


def test_a_refined_known_k_is_refined_with_its_lens():
    from reconstruction.sfm import SfmConfig, with_intrinsics

    square, wide = (585.0, 585.0, 320.0, 240.0), (585.0, 560.0, 320.0, 240.0)
    assert with_intrinsics(SfmConfig(), square).camera_model == "PINHOLE"  # kept fixed: the K as given
    refined = with_intrinsics(SfmConfig(refine_intrinsics=True), square)
    assert refined.camera_model == "SIMPLE_RADIAL" and refined.intrinsics == square
    assert with_intrinsics(SfmConfig(refine_intrinsics=True), wide).camera_model == "OPENCV"
