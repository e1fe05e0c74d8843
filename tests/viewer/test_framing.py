"""Framing a map between the panels, and the minimap's floor plan: pure geometry, no browser."""

from __future__ import annotations

import numpy as np
import pytest

from perception.labels import Label
from viewer.framing import View, frame_box, project
from viewer.minimap import CAMERA_COLOR, PLAN_COLORS, draw_views, floor_plan


def _corners(lo, hi):
    return np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])


def test_project_puts_the_look_at_point_in_the_middle_and_hides_what_is_behind():
    view = View(np.array([0.0, -5.0, 2.0]), np.array([0.0, 0.0, 0.0]))
    uv = project(np.array([[0.0, 0.0, 0.0], [0.0, -10.0, 4.0], [1.0, 0.0, 0.0]]), view, np.radians(60), 1.5)
    assert uv[0] == pytest.approx([0.5, 0.5]) and np.isnan(uv[1]).all()
    assert uv[2, 0] > 0.5 and uv[2, 1] == pytest.approx(0.5)  # +x is to the right from -y


@pytest.mark.parametrize(("lo", "hi", "aspect", "free"), [
    ((0, 0, 0), (12, 4, 2.5), 16 / 9, (0.0, 0.0, 1.0, 1.0)),
    ((0, 0, 0), (12, 4, 2.5), 1.1, (0.0, 0.0, 0.52, 1.0)),  # a tall free part left of the control panel
    ((-3, 5, 0), (-1, 30, 2.0), 1.6, (0.3, 0.0, 0.75, 1.0)),  # a long corridor along y, the free part off-centre
    ((0, 0, 0), (0.8, 0.6, 1.0), 1.3, (0.0, 0.0, 0.6, 1.0)),  # a small room
])
def test_the_framed_box_sits_in_the_middle_of_the_free_part_filling_it(lo, hi, aspect, free):
    fov = np.radians(75)
    view = frame_box(np.array(lo, float), np.array(hi, float), fov, aspect, free, fill=0.9)
    uv = project(_corners(lo, hi), view, fov, aspect)
    left, top, right, bottom = free
    assert uv[:, 0].min() >= left - 1e-6 and uv[:, 0].max() <= right + 1e-6
    assert uv[:, 1].min() >= top - 1e-6 and uv[:, 1].max() <= bottom + 1e-6
    ext = (uv.max(axis=0) - uv.min(axis=0)) / np.array([right - left, bottom - top])
    assert ext.max() == pytest.approx(0.9, abs=2e-3)  # the larger relative side fills 90 %
    assert (uv.max(axis=0) + uv.min(axis=0)) / 2 == pytest.approx([(left + right) / 2, (top + bottom) / 2], abs=2e-3)
    assert view.position[2] > hi[2]  # from above, looking down


def test_a_long_map_is_framed_along_a_tall_free_part():
    fov, lo, hi = np.radians(75), np.zeros(3), np.array([14.0, 3.0, 2.5])
    def cover(free, aspect):
        uv = project(_corners(lo, hi), frame_box(lo, hi, fov, aspect, free), fov, aspect)
        return np.prod(uv.max(axis=0) - uv.min(axis=0)) / ((free[2] - free[0]) * (free[3] - free[1]))
    # Across the long side in a wide canvas, turned to lie along a tall one: either way, most of it.
    assert cover((0, 0, 1, 1), 2.0) > 0.3 and cover((0, 0, 0.5, 1), 1.1) > 0.3


def test_the_floor_plan_draws_each_label_where_it_lies_and_the_views_on_it():
    # A 4 m x 2 m floor with a wall along y = 2 and a box at (1, 1), the drive along y = 0.5.
    gx, gy = np.meshgrid(np.arange(0, 4, 0.02), np.arange(0, 2, 0.02))
    floor = np.c_[gx.ravel(), gy.ravel(), np.zeros(gx.size)]
    wall = np.c_[np.arange(0, 4, 0.02), np.full(200, 2.0), np.full(200, 1.0)]
    box = np.c_[np.full(10, 1.0), np.full(10, 1.0), np.linspace(0.1, 0.5, 10)]
    ceiling = np.c_[gx.ravel()[:100], gy.ravel()[:100], np.full(100, 2.6)]
    xyz = np.vstack([floor, wall, box, ceiling])
    labels = np.r_[np.full(len(floor), Label.FLOOR), np.full(200, Label.WALL), np.full(10, Label.OBSTACLE),
                   np.full(100, Label.WALL)].astype(np.uint8)
    path = np.c_[np.linspace(0.2, 3.8, 20), np.full(20, 0.5)]
    plan = floor_plan(xyz, labels, path, np.zeros(3), np.array([4.0, 2.0, 2.6]), size_px=300, cut_m=2.2)
    assert plan.image.shape[1] == 300 and plan.image.shape[0] < 200  # the longer side is 300 px, x to the right
    def colour(x, y):
        (u, v), = plan.pixel(np.array([[x, y]]))
        return tuple(plan.image[v, u])
    assert colour(2.0, 2.0) == PLAN_COLORS[Label.WALL] and colour(1.0, 1.0) == PLAN_COLORS[Label.OBSTACLE]
    assert colour(3.0, 1.5) == PLAN_COLORS[Label.FLOOR]
    assert colour(0.3, 0.3) == PLAN_COLORS[Label.FLOOR]  # the ceiling above the cut is not drawn
    assert plan.pixel(np.array([[0.0, 2.0]]))[0][1] < plan.pixel(np.array([[0.0, 0.0]]))[0][1]  # +y is up
    img = draw_views(plan, (np.array([3.0, 1.0, 5.0]), np.array([-1.0, 0.0, -1.0])), None)
    c = plan.pixel(np.array([[3.0, 1.0]]))[0]
    assert tuple(img[c[1], c[0]]) == CAMERA_COLOR  # the camera's dot where it is
    ahead, behind = plan.pixel(np.array([[2.6, 1.0], [3.4, 1.0]]))
    assert (img[ahead[1], ahead[0]] != plan.image[ahead[1], ahead[0]]).any()  # its view wedge towards -x
    assert (img[behind[1], behind[0]] == plan.image[behind[1], behind[0]]).all()


def test_a_view_from_outside_the_plan_is_drawn_at_its_edge():
    xyz = np.c_[np.random.default_rng(0).uniform(0, 4, (2000, 2)), np.zeros(2000)]
    plan = floor_plan(xyz, np.full(2000, Label.FLOOR, np.uint8), np.zeros((0, 2)), np.zeros(3), np.array([4, 4, 2.0]))
    img = draw_views(plan, (np.array([2.0, -20.0, 15.0]), np.array([0.0, 1.0, -1.0])), None)
    col = plan.pixel(np.array([[2.0, 0.0]]))[0][0]
    assert tuple(img[img.shape[0] - 7, col]) == CAMERA_COLOR  # its dot at the bottom edge (it is far to -y)
    rows, cols = np.nonzero(np.all(img == CAMERA_COLOR, axis=2))
    assert rows.min() > img.shape[0] - 35 and abs(cols.mean() - col) < 3  # its heading: up, towards +y
