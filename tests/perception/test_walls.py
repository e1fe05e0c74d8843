"""Walls in a frame's 3D points: long gapless vertical planes, not the objects before them."""

from __future__ import annotations

import numpy as np

from perception.walls import WallConfig, wall_corner, wall_points


def _face(x: tuple[float, float], y: tuple[float, float], top: float, step: float = 0.02) -> np.ndarray:
    """Points on a vertical face from (x0, y0) to (x1, y1), from the floor up to ``top`` (metres)."""
    t = np.arange(0, 1, step / np.hypot(x[1] - x[0], y[1] - y[0]))
    z = np.arange(0.0, top, step)
    tt, zz = np.meshgrid(t, z)
    return np.c_[(x[0] + tt * (x[1] - x[0])).ravel(), (y[0] + tt * (y[1] - y[0])).ravel(), zz.ravel()]


def test_a_long_wall_is_a_wall_and_what_stands_before_it_is_not():
    rng = np.random.default_rng(1)
    wall = _face((-2.0, 2.0), (3.0, 3.2), 1.0)  # 4 m long, seen up to 1 m, a little oblique
    box = _face((-0.3, 0.3), (2.0, 2.0), 0.5)  # a box's face 1 m before it
    shelf = _face((0.8, 2.0), (1.0, 1.0), 1.5)  # a 1.2 m shelf: shorter than a wall
    floor = np.c_[rng.uniform(-2, 2, (500, 2)), np.zeros(500)]
    pts = np.vstack([wall, box, shelf, floor])
    pts[:, :2] += rng.normal(0, 0.01, (len(pts), 2))  # 1 cm of stereo noise
    pts = np.vstack([pts, np.full((5, 3), np.nan)])
    on = wall_points(pts)
    n1, n2, n3 = len(wall), len(wall) + len(box), len(wall) + len(box) + len(shelf)
    assert on[:n1][wall[:, 2] > 0.06].mean() > 0.95  # the floor band is never wall
    assert not on[n1:n2].any() and not on[n2:n3].any() and not on[n3:].any()
    # A wall broken by a doorway wider than the largest gap is two stretches, each too short.
    door = np.vstack([_face((-1.2, 0.0), (3.0, 3.0), 1.0), _face((0.5, 1.7), (3.0, 3.0), 1.0)])
    assert not wall_points(door).any()
    assert wall_points(door, WallConfig(max_gap_m=0.6)).mean() > 0.9
    assert np.array_equal(wall_points(pts), on)  # seeded: the same points, the same walls


def test_the_walls_do_not_depend_on_the_order_of_the_points():
    # A TSDF mesh lists its vertices in the order its threads extracted them: the same map twice
    # must get the same walls. Two noisy walls and a box face, more candidates than the sample,
    # with normals (a map's) and the fused map's settings.
    rng = np.random.default_rng(3)
    parts = [_face((0.0, 4.0), (2.0, 2.0), 1.3, 0.01), _face((0.0, 0.0), (0.0, 4.0), 1.3, 0.01),
             _face((1.0, 1.6), (1.0, 1.0), 0.6, 0.01)]
    normals = np.vstack([np.tile(n, (len(p), 1)) for p, n in zip(parts, ([0, -1, 0], [1, 0, 0], [0, -1, 0]))])
    pts = np.vstack(parts) + rng.normal(0, 0.02, (sum(map(len, parts)), 3))
    cfg = WallConfig(tolerance_m=0.03, min_height_m=0.03, min_top_m=1.2, lines=24, hypotheses=1000)
    on = wall_points(pts, cfg, normals=normals)
    walls, box = slice(0, len(parts[0]) + len(parts[1])), slice(-len(parts[2]), None)
    assert on[walls][pts[walls, 2] > 0.03].mean() > 0.9 and not on[box].any()
    perm = rng.permutation(len(pts))
    assert np.array_equal(wall_points(pts[perm], cfg, normals=normals[perm]), on[perm])
    # Points that face across the plane (a wall's edge, a box side in line with it) are not on it.
    assert not wall_points(pts, cfg, normals=np.tile([0.0, 0.0, 1.0], (len(pts), 1))).any()


def test_the_corner_at_a_walls_foot_is_as_high_as_it_is_near_the_wall():
    wall = np.array([[x, 2.0, z] for x in np.arange(-1.0, 1.0, 0.02) for z in np.arange(0.06, 1.0, 0.05)])
    pts = np.array([[0.0, 1.93, 0.07], [0.0, 1.9, 0.02], [0.0, 1.93, 0.1], [0.0, 1.7, 0.3], [0.0, 1.0, 0.05],
                    [np.nan, 1.93, 0.07]])
    assert wall_corner(pts, wall, 0.15).tolist() == [True, True, False, False, False, False]
    assert not wall_corner(pts, wall[:0], 0.15).any()
