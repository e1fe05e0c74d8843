"""The obstacle modules: the fusion truth table, the paper's boundaries, the gap feature and the
depth module on hand-made scenes."""

from __future__ import annotations

import itertools
from dataclasses import replace

import numpy as np
import pytest

from perception.obstacles import (
    LinearBoundary,
    ObstacleConfig,
    depth_module,
    fuse,
    gap_feature,
    gap_from_points,
    standing_in_path,
)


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
    # The rule people read names the side that says "obstacle".
    assert cfg.gap.rule == "x > 0.188" and cfg.dispersion.rule == "x > 1.510"
    fitted = LinearBoundary(-3.773, 1.312)  # the demo-fitted gap boundary: the paper's opposite sign
    assert fitted.rule == "x < 0.348" and fitted.decide(0.3) and not fitted.decide(0.4)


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


def _cast(h: int, w: int, f: float, boxes: list[tuple[float, ...]], wall_y: float | None,
          noise: float = 0.0) -> np.ndarray:
    """(H, W, 3) floor-frame points (x right, y ahead, z up; metres) that a level camera 0.3 m up
    at the origin, looking along +y, sees of a floor, an optional wall across at ``wall_y`` and
    boxes (x0, x1, y0, y1, top[, bottom: 0]); relative depth ``noise`` (Gaussian, seeded)."""
    v, u = np.indices((h, w), dtype=np.float64)
    ray = np.stack([(u + 0.5 - w / 2) / f, np.ones((h, w)), -(v + 0.5 - h / 2) / f], -1)
    origin = np.array([0.0, 0.0, 0.3])
    best = np.full((h, w), np.inf)
    with np.errstate(divide="ignore", invalid="ignore"):
        best = np.where(ray[..., 2] < 0, -0.3 / ray[..., 2], best)
        if wall_y is not None:
            best = np.minimum(best, wall_y / ray[..., 1])
        for x0, x1, y0, y1, top, *bottom in boxes:
            lo, hi = np.array([x0, y0, bottom[0] if bottom else 0.0]), np.array([x1, y1, top])
            t0, t1 = (lo - origin) / ray, (hi - origin) / ray
            near, far = np.minimum(t0, t1).max(-1), np.maximum(t0, t1).min(-1)
            best = np.where((near <= far) & (near > 0) & (near < best), near, best)
    best = best * (1 + noise * np.random.default_rng(0).standard_normal((h, w)))
    return (origin + best[..., None] * ray).astype(np.float32)


def test_inside_a_drive_what_stands_in_the_path_is_an_obstacle_and_a_wall_is_not():
    h, w, f = 120, 160, 120.0
    masks = np.zeros((h, w), np.int32)
    masks[:, 40:120] = 1  # a segment over the middle of the image; 0 is the floor
    cfg = ObstacleConfig()

    def verdict(points):
        return depth_module(masks, 0, np.full((h, w), np.nan), h / 2, f, cfg, 1 / 0.3, floor_points=points)

    # A long wall 2 m ahead fills the path up to 1 m (a 0.3 m camera sees no higher): no obstacle,
    # even with stereo's 1 % noise.
    wall = _cast(h, w, f, [], 2.0, noise=0.01)
    assert (np.abs(wall[..., 1] - 2.0) < 0.1).mean() > 0.3
    found, obstacles, counted, _ = verdict(wall)
    assert not found and counted < cfg.min_path_share * h * w
    # A box 0.5 m wide in front of that wall is one, and its segment the obstacle mask.
    found, obstacles, counted, _ = verdict(_cast(h, w, f, [(-0.25, 0.25, 1.5, 1.8, 0.4)], 2.0, noise=0.01))
    assert found and counted > 0.02 * h * w
    assert obstacles[0]["segment"] == 1 and obstacles[0]["depth"] == pytest.approx(1.5 / 0.3, rel=0.05)
    # The same box beside the path, or beyond the lookahead (3 m for this camera), is not.
    assert not verdict(_cast(h, w, f, [(1.2, 1.7, 1.5, 1.8, 0.4)], 2.0))[0]
    assert not verdict(_cast(h, w, f, [(-0.25, 0.25, 3.5, 3.8, 0.4)], None))[0]
    # Without a metric scale the points are not used (the masks' rule stands; no depth: no candidate).
    assert depth_module(masks, 0, np.full((h, w), np.nan), h / 2, f, cfg, None,
                        floor_points=wall)[2] == 0


def _verdict(points: np.ndarray, cfg: ObstacleConfig | None = None, f: float = 240.0) -> tuple:
    """The depth module on (H, W, 3) floor-frame points that a level camera 0.3 m up sees
    (focal ``f`` px, the horizon at mid-height), the whole image one segment."""
    h, w = points.shape[:2]
    return depth_module(np.zeros((h, w), np.int32), 0, np.full((h, w), np.nan), h / 2, f, cfg or ObstacleConfig(),
                        1 / 0.3, floor_points=points)


def test_inside_a_drive_the_blurred_corner_at_a_walls_foot_is_not_an_obstacle():
    h, w, f = 240, 320, 240.0
    cfg = ObstacleConfig()
    # Stereo's window blurs the floor's nearer depth into the wall's foot: the wall's points 6-7.5
    # cm up come out 7 cm in front of it (off its plane), two rows across the path: 214 pixels.
    pts = _cast(h, w, f, [], 2.0)
    foot = (pts[..., 1] > 1.99) & (pts[..., 2] > 0.06) & (pts[..., 2] < 0.075)
    pts[..., 1][foot] = 1.93
    assert foot[:, w // 3: 2 * w // 3 + 1].sum() > cfg.min_path_share * h * w
    assert _verdict(pts, replace(cfg, wall_corner_m=0.0))[0]
    found, _, counted, _ = _verdict(pts)
    assert not found and counted == 0
    # A box against the wall, 0.3 m deep and high, stands out of the corner.
    found, _, counted, _ = _verdict(_cast(h, w, f, [(-0.25, 0.25, 1.7, 2.0, 0.3)], 2.0))
    assert found and counted > 0.02 * h * w


def test_inside_a_drive_scattered_stray_points_are_not_an_obstacle_and_thin_legs_are():
    h, w, f = 240, 320, 240.0
    cfg = ObstacleConfig()
    # Stereo's strays on a wall 2 m ahead: 250 single pixels 20 cm before it, every 4th of a patch.
    pts = _cast(h, w, f, [], 2.0)
    rows, cols = np.meshgrid(np.arange(80, 120, 4), np.arange(110, 210, 4), indexing="ij")
    pts[rows, cols, 1] = 1.8
    assert _verdict(pts, replace(cfg, min_cluster_share=0.0))[2] == 250
    found, _, counted, _ = _verdict(pts)
    assert not found and counted == 0
    # Two legs 2 cm thin (3 pixels across) 1.5 m ahead are runs of pixels: they count.
    legs = [(-0.2, -0.18, 1.5, 1.52, 0.4), (0.18, 0.2, 1.5, 1.52, 0.4)]
    found, _, counted, _ = _verdict(_cast(h, w, f, legs, 2.0))
    assert found and counted == _verdict(_cast(h, w, f, legs, 2.0), replace(cfg, min_cluster_share=0.0))[2]


def test_inside_a_drive_the_gap_ends_at_the_footprint_of_what_stands_in_the_path():
    h, w, f = 120, 160, 120.0
    cfg = ObstacleConfig()

    def gap(boxes, wall_y=None):
        pts = _cast(h, w, f, boxes, wall_y, noise=0.005)
        x, boundary = gap_from_points(standing_in_path(pts, 0.3, cfg), pts[..., 1], 0.3, f, cfg)
        return x, boundary.decide(x)

    # The boundary is the floor row 3 m ahead (the lookahead): 120 px * 0.3 m / 3 m below the horizon.
    assert gap([])[1] is False and gap([], 2.0) == (0.0, False)  # a wall ahead does not end the free floor
    x, found = gap([(-0.25, 0.25, 2.0, 2.3, 0.4)], 4.0)
    assert found and x == pytest.approx(f * 0.3 / 2.0 / h, rel=0.05)  # the box's footprint row
    assert not gap([(-0.25, 0.25, 3.4, 3.7, 0.4)])[1]  # beyond the lookahead
    # A chair: a seat 0.45 m up on thin legs, and its back. The floor runs on under the seat and
    # between the legs (the paper's feature, the floor mask's top, sees no gap), yet it ends at
    # the chair's front legs.
    chair = [(-0.22, 0.22, 2.0, 2.4, 0.47, 0.42), (-0.22, 0.22, 2.37, 2.4, 0.9, 0.47),
             (-0.22, -0.19, 2.0, 2.03, 0.42), (0.19, 0.22, 2.0, 2.03, 0.42)]
    x, found = gap(chair)
    assert found and x == pytest.approx(f * 0.3 / 2.0 / h, rel=0.05)
    with np.errstate(invalid="ignore"):
        floor = _cast(h, w, f, chair, None)[..., 2] < 0.01
    assert gap_feature(floor, h / 2, cfg.path_band) < cfg.gap.threshold
