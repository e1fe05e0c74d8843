"""The comparison view's drawing helpers: the distance heatmap, a box projected into a frame,
and the before / after pair."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from backend.mapview import FrameInfo
from reconstruction.changes import CHANGED, SAME, UNOBSERVED, ChangeObject
from viewer.compare import UNOBSERVED_COLOR, box_corners, change_name, distance_colors, frame_pair


def test_the_heatmap_grades_within_the_tolerance_and_marks_beyond_and_unobserved():
    d = np.array([0.0, 0.05, 0.1, 0.11, 0.4, np.inf, 0.0], np.float32)
    state = np.array([SAME, SAME, SAME, CHANGED, CHANGED, CHANGED, UNOBSERVED])
    c = distance_colors(d, state, 0.1).astype(int)
    brightness = c[:3].sum(axis=1)
    assert brightness[0] < brightness[1] < brightness[2]  # dark blue at 0, pale at the tolerance
    for i in (3, 4, 5):  # beyond it: red, darker further out
        assert c[i, 0] > 120 and c[i, 1] < 60 and c[i, 2] < 60
    assert c[3, 0] > c[4, 0] and tuple(c[4]) == tuple(c[5])  # darkest from three tolerances on
    assert tuple(c[6]) == UNOBSERVED_COLOR  # unobserved never looks like change, however near
    # A looser tolerance turns a "beyond" point into a graded one.
    assert distance_colors(d[3:4], state[3:4], 0.2)[0, 1] > 100


def test_box_corners_span_the_box():
    lo, hi = np.array([0.0, 1.0, 2.0]), np.array([1.0, 3.0, 5.0])
    c = box_corners(lo, hi)
    assert c.shape == (8, 3) and np.array_equal(c.min(axis=0), lo) and np.array_equal(c.max(axis=0), hi)
    assert len({tuple(p) for p in c}) == 8


def _frame(tmp_path: Path, name: str) -> FrameInfo:
    """A 320x240 grey frame at the origin looking along +x (OpenCV axes: z ahead, y down)."""
    path = tmp_path / f"{name}.png"
    cv2.imwrite(str(path), np.full((240, 320, 3), 128, np.uint8))
    T = np.eye(4)
    T[:3, :3] = np.array([[0, 0, 1], [-1, 0, 0], [0, -1, 0]], float)  # camera x, y, z in world columns
    K = np.array([[200.0, 0, 160], [0, 200, 120], [0, 0, 1]])
    return FrameInfo(0, path, 320, 240, True, world_from_cam=T, K=K)


def test_the_pair_draws_the_box_where_each_frame_sees_it(tmp_path):
    f = _frame(tmp_path, "a")
    ahead = box_corners(np.array([2.8, -0.3, -0.3]), np.array([3.2, 0.3, 0.3]))  # 3 m ahead, centred
    behind = ahead - [6, 0, 0]
    img = frame_pair(f, f, ahead, behind, ("A v1 (before)", "B v2 (after)"), (255, 0, 0), width=320)
    assert img.shape == (240 + 24, 2 * 320 + 4, 3)
    red = (img[..., 0] > 200) & (img[..., 1] < 80) & (img[..., 2] < 80)
    left, right = red[24:, :320], red[24:, 324:]
    ys, xs = np.nonzero(left)
    # 0.6 m at 3 m with f = 200 px: about 40 px wide, around the image centre.
    assert abs(xs.mean() - 160) < 5 and abs(ys.mean() - 120) < 5 and 30 < np.ptp(xs) < 50
    assert not right.any()  # behind the camera: nothing drawn


def test_a_missing_frame_is_said_so(tmp_path):
    img = frame_pair(None, _frame(tmp_path, "b"), None, None, ("A", "B"), (0, 255, 0), width=200)
    assert img.shape[1] == 404 and img[24:, :200].mean() < 100  # the dark "no frame shows it" panel


def test_change_names_give_kind_label_size_and_move():
    o = ChangeObject("moved", "obstacle", np.zeros(3), np.array([0.5, 0.4, 0.6]), 0.12, 500, distance_m=2.04)
    assert change_name(3, o) == "#3 moved obstacle · 0.50×0.40×0.60 m · 2.04 m"
