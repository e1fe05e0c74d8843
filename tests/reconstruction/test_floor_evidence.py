"""Floor evidence of a posed frame from its metric depth, on the demo drive's exact depth and poses."""

from __future__ import annotations

import cv2
import numpy as np

from reconstruction.floor_homography import floor_depth_evidence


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
    # Unknown depth, and depth beyond the floor (a reflection in a glossy floor), say nothing.
    far = floor_depth_evidence(np.where(floor, depth * 1.5, np.nan), K, pose)
    assert not far.any()
