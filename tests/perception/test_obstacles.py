"""The obstacle modules: the fusion truth table, the paper's boundaries, the gap feature and the
depth module on hand-made scenes."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from perception.obstacles import LinearBoundary, ObstacleConfig, depth_module, fuse, gap_feature


def test_fusion_truth_table():
    for gap, dispersion, depth in itertools.product((False, True), repeat=3):
        expected = gap if gap == dispersion else depth
        assert fuse(gap, dispersion, depth) is expected
    assert fuse(True, True, False) and not fuse(False, False, True)


def test_paper_boundaries():
    cfg = ObstacleConfig()
    assert cfg.gap.threshold == pytest.approx(4.431 / 23.518)  # 0.188
    assert cfg.gap.decide(0.19) and not cfg.gap.decide(0.18)
    assert cfg.dispersion.threshold == pytest.approx(1 / 0.6624)  # log10 Var(d) > 1.51
    assert cfg.dispersion.decide(1.52) and not cfg.dispersion.decide(1.50)
    assert LinearBoundary(-2.0, 1.0).decide(0.0)  # the sign of the weight is honoured


def test_gap_is_the_free_run_of_the_floor_in_the_path():
    h, w = 100, 90
    floor = np.zeros((h, w), bool)
    floor[40:] = True  # floor up to row 40 everywhere; the VP at row 30
    assert gap_feature(floor, 30.0, (1 / 3, 2 / 3)) == pytest.approx(0.10)
    floor[60:80, 30:45] = False  # an obstacle over half of the path's columns, floor behind it
    assert gap_feature(floor, 30.0, (1 / 3, 2 / 3)) == pytest.approx(0.50)
    assert gap_feature(floor, 30.0, (1 / 3, 2 / 3), share=1.0) == pytest.approx(0.10)  # the paper's top
    assert gap_feature(np.zeros((h, w), bool), 30.0, (1 / 3, 2 / 3)) == pytest.approx(0.70)


def _scene(with_box: bool):
    """A floor below row 50 (horizon 40, focal 100), a far wall above it, a picture on the wall
    above the horizon, side walls, and optionally a box standing in the path."""
    h, w = 120, 150
    masks = np.full((h, w), 1, np.int32)  # 1: far wall
    masks[50:] = 0  # 0: floor
    masks[10:30, 60:90] = 2  # picture, wholly above the horizon
    masks[:50, :20] = 3  # left wall
    masks[:50, 130:] = 4  # right wall
    if with_box:
        masks[70:95, 60:90] = 5  # box, in the path, standing on the floor at row 95
    floor = masks == 0
    plane = 100.0 / (np.arange(h) + 0.5 - 40.0)
    plane = np.where(plane > 0, plane, np.nan)[:, None] * np.ones((1, w))
    from perception.depth import vertical_world_depth

    return masks, vertical_world_depth(floor, plane.astype(np.float32))


def test_depth_module_finds_the_box_and_never_the_picture():
    cfg = ObstacleConfig(min_path_area=0.003, lookahead=10.0)
    masks, depth = _scene(with_box=True)
    verdict, found, n, median = depth_module(masks, 0, depth, 40.0, 100.0, cfg, height_unit=1.0)
    assert verdict and [o["segment"] for o in found] == [5]
    assert found[0]["depth"] == pytest.approx(100.0 / (95.5 - 40.0), rel=0.05)
    assert n == 4  # far wall, two side walls, box; the picture is above the horizon
    masks, depth = _scene(with_box=False)
    verdict, found, _, _ = depth_module(masks, 0, depth, 40.0, 100.0, cfg, height_unit=1.0)
    assert not verdict and found == []


def test_inside_a_drive_elevated_points_in_the_path_decide():
    cfg = ObstacleConfig(lookahead=10.0, points_needed=20)
    masks, depth = _scene(with_box=False)
    # 20 points on the floor ahead (height 0), in the path: no obstacle.
    floor_pts = np.c_[np.full(20, 75.0), np.linspace(60, 110, 20), np.full(20, 3.0), np.zeros(20)]
    verdict, found, n, _ = depth_module(masks, 0, depth, 40.0, 100.0, cfg, 1.0, floor_pts)
    assert not verdict and n == 0
    # One point 0.5 camera heights up, 2 heights ahead, in the path: an obstacle, on the far wall's mask.
    up = np.vstack([floor_pts, [75.0, 45.0, 2.0, 0.5]])
    verdict, found, n, _ = depth_module(masks, 0, depth, 40.0, 100.0, cfg, 1.0, up)
    assert verdict and n == 1 and found[0]["segment"] == 1 and found[0]["points"] == 1
    far = np.vstack([floor_pts, [75.0, 45.0, 12.0, 0.5]])  # beyond the lookahead
    side = np.vstack([floor_pts, [5.0, 45.0, 2.0, 0.5]])  # outside the path's columns
    high = np.vstack([floor_pts, [75.0, 45.0, 2.0, 6.0]])  # above 4 camera heights (a ceiling lamp)
    for pts in (far, side, high):
        assert not depth_module(masks, 0, depth, 40.0, 100.0, cfg, 1.0, pts)[0]
    # Too few points in the frame: the masks' median depth decides, as for a single image.
    masks_box, depth_box = _scene(with_box=True)
    assert depth_module(masks_box, 0, depth_box, 40.0, 100.0, cfg, 1.0, up[:5])[0]
