"""Vanishing points: edge VP on a corridor with a known VP, the pyramid's regions and weights,
Var(d) of Eq. 3, the depth VP."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
from synthetic import corridor  # tests/support/synthetic.py

from perception.vanishing import (
    PyramidConfig,
    degrade,
    depth_vp,
    edge_vp,
    fuse_vps,
    pairwise_distance_variance,
    pyramid_region,
)


@pytest.mark.parametrize("vp", [(352.0, 200.0), (250.0, 260.0)])
def test_edge_vp_finds_the_corridor_vp(vp):
    rgb, _ = corridor(vp=vp)
    r = edge_vp(cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY), focal_px=500)
    assert r.point is not None
    assert np.linalg.norm(r.point - vp) < 2.0
    assert r.inliers.sum() >= 4  # at least the four edges of the corridor agree


def test_edge_vp_of_a_blank_image_is_none():
    r = edge_vp(np.full((240, 320), 128, np.uint8))
    assert r.point is None and r.support == 0


def test_pyramid_regions_and_their_boundaries():
    cfg = PyramidConfig(half_sizes=(0.05, 0.10, 0.15, 0.20))
    shape = (200, 400)  # region i spans ±half*400 px in x and ±half*200 px in y
    depth = np.array([200.0, 100.0])
    assert pyramid_region(depth, depth, shape, cfg) == 0
    assert pyramid_region(depth + [20.0, 0.0], depth, shape, cfg) == 0  # on region 0's edge: inner
    assert pyramid_region(depth + [20.01, 0.0], depth, shape, cfg) == 1
    assert pyramid_region(depth + [0.0, 10.0], depth, shape, cfg) == 0
    assert pyramid_region(depth + [0.0, 10.01], depth, shape, cfg) == 1
    assert pyramid_region(depth + [60.0, 30.0], depth, shape, cfg) == 2
    assert pyramid_region(depth + [80.0, 0.0], depth, shape, cfg) == 3
    assert pyramid_region(depth + [80.01, 0.0], depth, shape, cfg) == -1


def test_fusion_weights_follow_algorithm_1():
    shape = (200, 400)
    depth = np.array([200.0, 100.0])
    halves = PyramidConfig().half_sizes  # the default regions: an offset inside each
    offsets = [400 * (inner + outer) / 2 for inner, outer in zip((0.0, *halves[:-1]), halves)]
    for region_expected, (offset, edge_weight) in enumerate(zip(offsets, (0.5, 0.4, 0.3, 0.2))):
        edge = depth + [offset, 0.0]
        fused, region = fuse_vps(edge, depth, shape)
        assert fused == pytest.approx(depth + [edge_weight * offset, 0.0])
        assert region == region_expected
    far = depth + [150.0, 0.0]
    assert fuse_vps(far, depth, shape)[0] == pytest.approx(depth)  # outside: the depth VP (paper)
    assert fuse_vps(far, depth, shape, outside="edge")[0] == pytest.approx(far)
    assert fuse_vps(None, depth, shape) == (pytest.approx(depth), -2)


def test_var_d_is_the_variance_of_pairwise_distances():
    # A 3-4-5 triangle: distances 3, 4, 5, variance 2/3 (in a 640-px-wide frame).
    pts = np.array([[0.0, 0.0], [3.0, 0.0], [0.0, 4.0]])
    assert pairwise_distance_variance(pts, 640) == pytest.approx(2 / 3)
    assert pairwise_distance_variance(pts / 2, 320) == pytest.approx(2 / 3)  # resolution-free
    assert pairwise_distance_variance(np.ones((5, 2)), 640) == 0.0


def test_depth_vp_is_the_smoothed_farthest_point():
    depth = np.ones((120, 160), np.float32)
    depth[40:50, 100:110] = 10.0
    depth[5, 5] = 50.0  # one far outlier pixel does not win
    vp = depth_vp(depth)
    assert abs(vp[0] - 105) < 3 and abs(vp[1] - 45) < 3
    assert depth_vp(depth, row=33.0)[1] == 33.0
    assert depth_vp(np.full((10, 10), np.nan)) is None


def test_degrade_keeps_the_size_and_loses_detail():
    rgb, _ = corridor()
    out = degrade(rgb, 0.2)
    assert out.shape == rgb.shape
    assert np.abs(cv2.Laplacian(out, cv2.CV_32F)).mean() < 0.5 * np.abs(cv2.Laplacian(rgb, cv2.CV_32F)).mean()
