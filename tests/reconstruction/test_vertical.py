"""Up from plumb edges, and the alignment's checks of up and scale, on exact synthetic geometry."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest

from data.demo_drive import DriveConfig, camera_pose, frame_poses
from reconstruction.align import (
    AlignConfig,
    align,
    camera_centers,
    heading_spread,
    transform_cameras,
    transform_points,
)
from reconstruction.lens import Lens
from reconstruction.vertical import FrameLines, frame_lines, vertical_direction

K = np.array([[500.0, 0, 320], [0, 500.0, 240], [0, 0, 1]])


def _similarity(seed: int) -> np.ndarray:
    """A random world -> SfM similarity (4, 4): x_sfm = s R x_world + t."""
    rng = np.random.default_rng(seed)
    q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    q *= np.sign(np.linalg.det(q))
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = rng.uniform(0.2, 5.0) * q, rng.normal(size=3)
    return T


def _hand_held(n: int = 30, seed: int = 0) -> np.ndarray:
    """(n, 3, 4) cam_from_world of a walker's camera along x: 1.2-1.6 m high, pitched 20-34
    degrees down, a few degrees of roll; world Z up."""
    rng = np.random.default_rng(seed)
    s = np.arange(n) / (n - 1)
    return np.stack([camera_pose(np.array([4.0 * t, 0.2 * math.sin(5 * t)]), 0.3 * math.sin(3 * t),
                                 1.4 + 0.2 * math.sin(7 * t + 1), 27 + 7 * math.sin(9 * t), rng.normal(0, 3))[:3]
                     for t in s])


def _observed(cams: np.ndarray, segments: np.ndarray) -> list[FrameLines]:
    """Each camera's view of 3D segments (S, 2, 3): those in front and inside the 640x480 image,
    drawn within 30 degrees of the image's vertical (as :func:`frame_lines` keeps them)."""
    out = []
    for c in cams:
        pc = segments @ c[:, :3].T + c[:, 3]
        front = np.all(pc[:, :, 2] > 0.1, axis=1)
        uv = (pc @ K.T)[:, :, :2] / pc[:, :, 2:]
        inside = np.all((uv >= 0) & (uv < [640, 480]), axis=(1, 2))
        d = uv[:, 1] - uv[:, 0]
        near_vertical = np.degrees(np.arctan2(np.abs(d[:, 0]), np.abs(d[:, 1]))) < 30
        keep = front & inside & near_vertical
        n = np.cross(pc[keep, 0], pc[keep, 1])
        out.append(FrameLines(n / np.linalg.norm(n, axis=1, keepdims=True), np.linalg.norm(d[keep], axis=1)))
    return out


def _room(seed: int = 0) -> np.ndarray:
    """3D segments (S, 2, 3) of a room along x, world Z up: 40 plumb edges (table legs, shelf
    uprights) against 150 carpet stripes running along the walk, which look near-vertical in a
    camera looking down the room and outnumber the plumb edges."""
    rng = np.random.default_rng(seed)
    foot = np.c_[rng.uniform(1, 9, 40), rng.choice([-1.5, 1.5], 40) + rng.normal(0, 0.3, 40), np.zeros(40)]
    plumb = np.stack([foot, foot + [0, 0, 0.8]], axis=1)
    start = np.c_[rng.uniform(0, 8, 150), rng.uniform(-1.4, 1.4, 150), np.zeros(150)]
    stripes = np.stack([start, start + [0.6, 0, 0]], axis=1)
    return np.concatenate([plumb, stripes])


def test_plumb_edges_give_up_for_a_hand_held_camera_looking_down():
    cams = _hand_held()
    lines = _observed(cams, _room())
    T = _similarity(1)
    v = vertical_direction(_in_sfm(cams, T), lines)
    assert v is not None
    up_sfm = T[:3, :3] @ [0, 0, 1.0]
    # Exact edges; the few stripes whose planes pass within the 1.5-degree band pull it by ~0.01.
    assert np.degrees(np.arccos(v.direction @ up_sfm / np.linalg.norm(up_sfm))) < 0.05
    assert 0.05 < v.support < 0.5 and v.frames_supporting >= 0.9 * v.frames_used
    # The stripes alone are no vertical: no plausible direction has the support asked for.
    assert vertical_direction(_in_sfm(cams, T), _observed(cams, _room()[40:])) is None


def _in_sfm(cams: np.ndarray, T: np.ndarray) -> np.ndarray:
    """World cameras (N, 3, 4) in the SfM frame of :func:`_similarity` ``T``."""
    return transform_cameras(cams, T)


def test_frame_lines_keeps_the_image_verticals_through_the_lens():
    img = np.full((480, 640), 40, np.uint8)
    for x in (100, 250, 400, 550):
        cv2.line(img, (x, 60), (x + 20, 420), 220, 3)  # near-vertical edges
    for y in (20, 440):
        cv2.line(img, (50, y), (600, y + 25), 220, 3)  # near-horizontal: not candidates
    lens = Lens("PINHOLE", (500.0, 500.0, 320.0, 240.0), 640, 480)
    for size in ((640, 480), (320, 240)):  # any size of the calibrated aspect
        fl = frame_lines(cv2.resize(img, size, interpolation=cv2.INTER_AREA), lens)
        assert 4 <= len(fl.length) <= 16  # each thick line gives its two edges (LSD may split one)
        assert np.all(fl.length > 0.6 * size[1])  # the near-horizontal ones are left out
        for x in (100, 250, 400, 550):  # the rays through each drawn line's end points lie in a plane found
            rays = np.linalg.inv(K) @ np.array([[x + 0.5, 60.5, 1], [x + 20.5, 420.5, 1]]).T
            rays /= np.linalg.norm(rays, axis=0)
            # Within the 1.5-pixel offset of a 3-pixel line's edges from its centre line.
            assert np.min(np.abs(fl.normals @ rays).sum(axis=1)) < 0.015


def _floor_points(rng: np.random.Generator, n: int = 3000) -> np.ndarray:
    return np.c_[rng.uniform(-1, 10, (n, 2)), rng.normal(0, 0.002, n)]


def test_the_floor_is_the_plane_the_plumb_edges_agree_with():
    """A hand-held camera looks down 27 degrees, so its own axes point 27 degrees off up. A heap
    of clutter slanted 20 degrees, with more points than the floor, lies within the old 25-degree
    window of the cameras' up; the plumb edges' vertical rules it out."""
    rng = np.random.default_rng(2)
    cams = _hand_held()
    floor = _floor_points(rng, 1500)
    u = rng.uniform(0, 1, (4000, 2))
    slope = np.c_[2 + 6 * u[:, 0], -1.0 + 0.8 * u[:, 1], 0.15 + 0.29 * u[:, 1]]  # 20 degrees about x
    T = _similarity(3)
    cams_sfm, pts_sfm = _in_sfm(cams, T), transform_points(np.vstack([floor, slope]), T)
    lines = _observed(cams, _room())
    a = align(cams_sfm, pts_sfm, cfg=AlignConfig(camera_height_m=None), lines=lines)
    assert a.up_source == "floor_plane" and _up_error_deg(a, T) < 0.05 and a.camera_up_deg > 25
    world = transform_points(pts_sfm, a.world_from_sfm)
    assert np.abs(np.median(world[:1500, 2])) < 0.003 * np.cbrt(np.linalg.det(T[:3, :3]))  # SfM units
    # Without edges the plane found after the refit is 31 degrees from the cameras' up: refused,
    # and up is the cameras', 28 degrees wrong, with a warning.
    blind = align(cams_sfm, pts_sfm, cfg=AlignConfig(camera_height_m=None))
    assert blind.up_source == "camera_up" and _up_error_deg(blind, T) > 25 and "unchecked" in " ".join(blind.warnings())


def _up_error_deg(a, T: np.ndarray) -> float:
    """Angle between the alignment's up and the true up, both in the SfM frame of ``T``."""
    up_sfm = T[:3, :3] @ [0, 0, 1.0]
    found = a.world_from_sfm[2, :3]  # the world z axis as a row: up in SfM coordinates, times the scale
    return float(np.degrees(np.arccos(found @ up_sfm / np.linalg.norm(found) / np.linalg.norm(up_sfm))))


def test_a_hand_held_drive_is_left_unscaled_and_says_so():
    rng = np.random.default_rng(4)
    cams = _hand_held()
    T = _similarity(5)
    cams_sfm, pts_sfm = _in_sfm(cams, T), transform_points(_floor_points(rng), T)
    a = align(cams_sfm, pts_sfm, cfg=AlignConfig(camera_height_m=0.3), lines=_observed(cams, _room()))
    assert a.up_source == "floor_plane" and _up_error_deg(a, T) < 0.05 and a.scale_source == "none" and not a.metric
    assert a.height_spread > 0.04 and a.tilt_spread_deg > 3
    assert "hand-held" in a.scale_rejected
    warned = " ".join(a.warnings())
    assert "unscaled" in warned and "camera height was not used" in warned
    # Given a factor, it is used; the up is right either way.
    f = align(cams_sfm, pts_sfm, cfg=AlignConfig(camera_height_m=0.3, scale_factor=2.0), lines=_observed(cams, _room()))
    assert f.scale_source == "user" and f.metric and f.warnings() == []
    # A height the user gives is the cameras' median height, used with a word on its spread.
    g = align(cams_sfm, pts_sfm, cfg=AlignConfig(camera_height_m=1.4, camera_height_given=True),
              lines=_observed(cams, _room()))
    median = float(np.median(camera_centers(cams)[:, 2]))  # 1.35 m here, not 1.4: the sway is uneven
    assert g.scale_source == "camera_height"
    assert g.scale * np.cbrt(np.linalg.det(T[:3, :3])) == pytest.approx(1.4 / median, rel=0.002)
    assert ["rough" in w for w in g.warnings()] == [True]


def test_a_robot_drive_keeps_its_camera_height_scale():
    rng = np.random.default_rng(6)
    cams = np.stack([camera_pose(np.array([0.3 * i, 0.0]), 0.0, 0.3, 4.0, rng.normal(0, 0.3))[:3] for i in range(30)])
    T = _similarity(7)
    cams_sfm, pts_sfm = _in_sfm(cams, T), transform_points(_floor_points(rng), T)
    a = align(cams_sfm, pts_sfm, cfg=AlignConfig(camera_height_m=0.3), lines=_observed(cams, _room()))
    assert a.scale_source == "camera_height" and a.scale_rejected is None and a.warnings() == []
    assert a.scale * np.cbrt(np.linalg.det(T[:3, :3])) == pytest.approx(1.0, rel=0.002)
    heights = camera_centers(transform_cameras(cams_sfm, a.world_from_sfm))[:, 2]
    assert np.allclose(heights, 0.3, atol=0.002)


def test_a_steady_hand_held_camera_that_looks_about_is_left_unscaled():
    """Someone filming a kitchen holds the camera at one height and pitch, steadier than a robot's
    mount rocks, but pans across the room as they walk: the view swings 50 degrees either side of
    the way they go, which no camera on a wheeled base does."""
    rng = np.random.default_rng(8)
    s = np.arange(40) / 39
    cams = np.stack([camera_pose(np.array([4.0 * t, 0.0]), 0.9 * math.sin(6 * t), 1.4 + rng.normal(0, 0.005),
                                 27 + rng.normal(0, 0.3), rng.normal(0, 0.3))[:3] for t in s])
    T = _similarity(9)
    cams_sfm, pts_sfm = _in_sfm(cams, T), transform_points(_floor_points(rng), T)
    a = align(cams_sfm, pts_sfm, cfg=AlignConfig(camera_height_m=0.3), lines=_observed(cams, _room()))
    assert a.height_spread < 0.01 and a.tilt_spread_deg < 1  # steady: the old test let it through
    assert a.heading_spread_deg > 25 and a.scale_source == "none" and "direction of travel by" in a.scale_rejected
    assert _up_error_deg(a, T) < 0.05


def test_a_robot_travels_where_its_camera_looks_through_its_turns():
    """The demo robot's drive (arcs of 90 degrees and more), its camera mounted 20 degrees to the
    left of its heading: the view keeps its angle to the travel, in any SfM frame, through the
    arcs and through a turn on the spot at the end (the camera ahead of the axle swings sideways
    a few centimetres per frame, steps left out as short)."""
    poses = frame_poses(DriveConfig())
    cams = np.stack([camera_pose(p["position"], p["heading"] + math.radians(20), 0.3, 4.0, 0.0)[:3] for p in poses])
    axle = camera_centers(cams[-1:])[0, :2]
    spin = np.stack([camera_pose(axle + [0.1 * math.cos(h), 0.1 * math.sin(h)], h + math.radians(20), 0.3, 4.0, 0.0)[:3]
                     for h in np.linspace(0, 1.5, 10)])
    cams = np.concatenate([cams, spin])
    T = _similarity(10)
    up_sfm = T[:3, :3] @ [0, 0, 1.0]
    spread = heading_spread(_in_sfm(cams, T), up_sfm)
    assert spread is not None and spread < 0.05
    # Too few steps to tell: no figure rather than a noisy one.
    assert heading_spread(_in_sfm(cams[:4], T), up_sfm) is None
