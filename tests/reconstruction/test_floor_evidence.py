"""Floor evidence of a posed frame from its metric depth, on the demo drive's exact depth and poses."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest

from perception.labels import Label
from reconstruction.floor_homography import floor_depth_evidence, floor_frame_points


def test_floor_depth_evidence_marks_the_floor_and_what_stands_on_it(small_drive):
    drive = small_drive / "v1"
    K = np.loadtxt(drive / "camera-intrinsics.txt")
    for i in (0, 20, 40):
        depth = cv2.imread(str(drive / f"frame-{i:06d}.depth.png"), cv2.IMREAD_UNCHANGED).astype(np.float32) / 1000
        depth[depth == 0] = np.nan
        pose = np.linalg.inv(np.loadtxt(drive / f"frame-{i:06d}.pose.txt"))[:3]
        floor = cv2.imread(str(drive / f"frame-{i:06d}.floor.png"), cv2.IMREAD_GRAYSCALE) > 127
        e = floor_depth_evidence(depth, K, pose)
        assert e.shape == depth.shape and e.dtype == np.float32 and np.all(np.abs(e) <= 1)
        assert (e[floor] > 0.5).mean() > 0.97  # the floor's depth is the floor plane's
        said = (e != 0) & ~floor
        # Walls and obstacles are nearer than the floor behind them, except their lowest ~2 cm
        # (6 % of the 0.3 m camera height): 88-90 % of the pixels they cover here.
        assert said.sum() > 1000 and (e[said] < -0.5).mean() > 0.85
        horizon = int(np.ceil(K[1, 2] + 2))  # the camera looks 4 degrees down: above the centre row is sky
        assert not e[:horizon - 40].any()
        # Exact depth meets the floor plane through the pixel centres: within 0.3 % (through the
        # pixel corners 99.5 % of it is farther off: they aim half a pixel high).
        tight = floor_depth_evidence(depth, K, pose, tolerance=0.003, rise=0.01)
        assert (tight[floor] == 1).mean() > 0.97
    # Unknown depth, and depth beyond the floor (a reflection in a glossy floor), say nothing.
    far = floor_depth_evidence(np.where(floor, depth * 1.5, np.nan), K, pose)
    assert not far.any()


def test_floor_frame_points_say_how_far_ahead_and_how_high(small_drive):
    drive = small_drive / "v1"
    K = np.loadtxt(drive / "camera-intrinsics.txt")
    truth = json.loads((drive / "drive.json").read_text())["frames"]
    for i in (13, 21, 46):  # a chair, a shelf, a desk in the path
        depth = cv2.imread(str(drive / f"frame-{i:06d}.depth.png"), cv2.IMREAD_UNCHANGED).astype(np.float32) / 1000
        depth[depth == 0] = np.nan
        world_from_cam = np.loadtxt(drive / f"frame-{i:06d}.pose.txt")
        pts = floor_frame_points(depth, K, np.linalg.inv(world_from_cam)[:3])
        assert pts.shape == depth.shape + (3,) and pts.dtype == np.float32
        assert np.array_equal(np.isnan(pts).any(axis=2), np.isnan(depth))
        # z is the height above the floor: the floor's pixels lie at 0 (depth in whole mm).
        floor = cv2.imread(str(drive / f"frame-{i:06d}.floor.png"), cv2.IMREAD_GRAYSCALE) > 127
        assert np.abs(pts[floor][:, 2]).max() < 0.01
        # y is the distance ahead: the nearest obstacle pixel in the path's columns lies as far
        # ahead as the ground truth says (measured along the robot's heading; the camera wobbles
        # by a degree or two about it).
        labels = cv2.imread(str(drive / f"frame-{i:06d}.label.png"), cv2.IMREAD_GRAYSCALE)
        w = labels.shape[1]
        band = np.zeros_like(floor)
        band[:, w // 3: 2 * w // 3] = True
        ahead = pts[band & (labels == Label.OBSTACLE)][:, 1]
        assert truth[i]["obstacle_in_path"]
        assert ahead.min() == pytest.approx(truth[i]["nearest_obstacle_m"], abs=0.05)
        # x is to the right: the right half of the image lies right of the camera's axis.
        far_floor = floor & (depth > 1.0)
        right = np.zeros_like(floor)
        right[:, w // 2 + 10:] = True
        assert (pts[far_floor & right][:, 0] > 0).all() and (pts[far_floor & ~right][:, 0] < 0.1).mean() > 0.99
