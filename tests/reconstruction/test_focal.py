"""The focal length from a Manhattan scene's edges, on drawn images of exact geometry."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest

from data.demo_drive import camera_pose
from reconstruction.focal import FocalConfig, edge_focal, frame_focal


def _room_edges() -> np.ndarray:
    """3D segments (S, 2, 3) of a room 6 x 4 x 2.5 m, world Z up: a tiled floor, the walls'
    panel seams and a shelf's edges, all along the room's three axes."""
    segs = []
    for x in np.arange(-3, 3.01, 0.5):  # floor tiles
        segs.append([[x, -2, 0], [x, 2, 0]])
    for y in np.arange(-2, 2.01, 0.5):
        segs.append([[-3, y, 0], [3, y, 0]])
    for x in np.arange(-3, 3.01, 1.0):  # seams of the walls at y = +-2
        for y in (-2, 2):
            segs.append([[x, y, 0], [x, y, 2.5]])
    for z in (0.8, 1.6, 2.5):
        for y in (-2, 2):
            segs.append([[-3, y, z], [3, y, z]])
        segs.append([[3, -2, z], [3, 2, z]])
    for y in np.arange(-2, 2.01, 1.0):  # the far wall at x = 3
        segs.append([[3, y, 0], [3, y, 2.5]])
    return np.array(segs, float)


def _draw(cam_from_world: np.ndarray, f: float, size: tuple[int, int] = (640, 480)) -> np.ndarray:
    """A grey image of the room's edges as a pinhole camera of focal ``f`` (pixels) sees them."""
    w, h = size
    K = np.array([[f, 0, w / 2], [0, f, h / 2], [0, 0, 1]])
    img = np.full((h, w), 60, np.uint8)
    for a, b in _room_edges():
        pa, pb = (cam_from_world[:3, :3] @ p + cam_from_world[:3, 3] for p in (a, b))
        if pa[2] < 0.05 and pb[2] < 0.05:
            continue
        if pa[2] < 0.05 or pb[2] < 0.05:  # clip to just in front of the camera
            t = (0.05 - pa[2]) / (pb[2] - pa[2])
            q = pa + t * (pb - pa)
            pa, pb = (q, pb) if pa[2] < 0.05 else (pa, q)
        ua, ub = ((K @ p)[:2] / p[2] for p in (pa, pb))
        cv2.line(img, tuple(np.round(ua * 16).astype(int)), tuple(np.round(ub * 16).astype(int)), 220, 2,
                 cv2.LINE_AA, shift=4)
    return img


@pytest.mark.parametrize("f", [330.0, 520.0, 800.0])
def test_a_camera_looking_down_into_a_room_gives_its_focal_length(f):
    """Pitched 30 degrees down and turned 25 degrees from the room's axes, as a hand-held camera
    is held: three finite vanishing points."""
    cam = camera_pose(np.array([-2.0, -0.5]), math.radians(25), 1.5, 30.0, 2.0)
    found = frame_focal(_draw(cam, f))
    assert found == pytest.approx(f, rel=0.02)


def test_edges_parallel_in_the_image_say_nothing_of_the_focal_length():
    """A robot's camera, level and square to a corridor's axes: the lateral and vertical edges
    stay parallel in the image (vanishing points at infinity), so any focal length fits."""
    cam = camera_pose(np.array([-2.5, 0.0]), 0.0, 0.3, 0.0, 0.0)
    assert frame_focal(_draw(cam, 500.0)) is None
    est = edge_focal([_draw(cam, 500.0)] * 2 + [_draw(camera_pose(np.array([-2.0, -0.5]), 0.4, 1.5, 30.0, 0.0), 500.0)])
    assert est.frames_used == 1 and est.frames_tried == 3 and est.focal_px == pytest.approx(500, rel=0.02)
    assert edge_focal([]).focal_px is None and FocalConfig().min_focal < 1


def test_a_self_calibrated_focal_length_far_from_the_edges_one_is_a_warning():
    from reconstruction.align import AlignConfig, Alignment, check_focal
    from reconstruction.focal import FocalEstimate

    a = Alignment(world_from_sfm=np.eye(4), scale=1.0, scale_source="none", scale_uncertainty=None,
                  up_source="floor_plane", floor_normal_sfm=[0, 0, 1.0], floor_inliers=100, up_agreement_deg=1.0,
                  camera_height_sfm=1.0)
    edges = FocalEstimate(585.0, 14, 20)
    bent = check_focal(a, 768.0, edges, AlignConfig())  # COLMAP's first guess, never refined
    assert bent.sfm_focal_px == 768 and bent.edge_focal_px == 585 and bent.edge_focal_frames == 14
    (warning,) = [w for w in bent.warnings() if "focal" in w]
    assert "768 px, 31% longer than the 585 px" in warning and "--intrinsics" in warning
    assert check_focal(a, 503.0, edges, AlignConfig()).focal_mismatch is None  # 14 %: within the edges' error
    few = FocalEstimate(585.0, 4, 20)  # too few frames fixed it: unchecked
    assert check_focal(a, 768.0, few, AlignConfig()).focal_mismatch is None
    assert Alignment.from_dict(bent.to_dict()).focal_mismatch == bent.focal_mismatch
