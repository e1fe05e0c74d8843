"""TSDF fusion and label fusion on a synthetic room rendered by ray casting (exact depth)."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from perception.labels import Label
from reconstruction.fusion import (
    MAP_LABELS,
    FusionConfig,
    FusionFrame,
    LabelFusion,
    StructureConfig,
    blocks_touched,
    fuse_labels,
    integrate,
    refine_labels,
    voxel_size,
)

K = np.array([[120.0, 0, 80], [0, 120.0, 60], [0, 0, 1]])
W, H = 160, 120


def _room_depth(pose: np.ndarray, box: tuple[float, float, float, float]) -> tuple[np.ndarray, np.ndarray]:
    """Depth and labels of a 4 x 6 x 2.5 m room (floor z = 0, walls at x = 0, 4 and y = -1, 5)
    with a 0.4 m box (x0, x1, y0, y1) on the floor, seen from the camera ``pose``."""
    v, u = np.indices((H, W), dtype=np.float64)
    rays_cam = np.stack([(u + 0.5 - K[0, 2]) / K[0, 0], (v + 0.5 - K[1, 2]) / K[1, 1], np.ones((H, W))], -1)
    R, t = pose[:, :3], pose[:, 3]
    centre = -R.T @ t
    rays = rays_cam @ R  # world directions (rows: R^T d)
    best = np.full((H, W), np.inf)
    label = np.zeros((H, W), np.uint8)

    def hit(axis, value, lab, lo, hi):
        with np.errstate(divide="ignore", invalid="ignore"):
            s = (value - centre[axis]) / rays[..., axis]
        p = centre + s[..., None] * rays
        inside = (s > 0) & np.all((p >= lo - 1e-9) & (p <= hi + 1e-9), axis=-1) & (s < best)
        best[inside], label[inside] = s[inside], lab

    room_lo, room_hi = np.array([0, -1, 0]), np.array([4, 5, 2.5])
    hit(2, 0.0, Label.FLOOR, room_lo, room_hi)
    for axis, value in ((0, 0.0), (0, 4.0), (1, -1.0), (1, 5.0)):
        hit(axis, value, Label.WALL, room_lo, room_hi)
    x0, x1, y0, y1 = box
    lo, hi = np.array([x0, y0, 0]), np.array([x1, y1, 0.4])
    for axis, value in ((0, x0), (0, x1), (1, y0), (1, y1), (2, 0.4)):
        hit(axis, value, Label.OBSTACLE, lo, hi)
    depth = (best * rays_cam[..., 2]).astype(np.float32)  # ray parameter -> depth along z
    depth[~np.isfinite(best)] = np.nan
    return depth, label


def _pose(x: float, y: float, yaw_deg: float, z: float = 1.0) -> np.ndarray:
    """cam_from_world of a level camera at (x, y, z) looking along yaw (0: +y)."""
    a = np.radians(yaw_deg)
    forward = np.array([np.sin(a), np.cos(a), 0.0])
    right = np.array([np.cos(a), -np.sin(a), 0.0])
    R = np.stack([right, [0, 0, -1.0], forward])
    return np.c_[R, -R @ np.array([x, y, z])]


@pytest.fixture(scope="module")
def room():
    box = (1.6, 2.4, 2.6, 3.4)
    frames = []
    for i, (x, y, yaw) in enumerate([(2, 0, 0), (1.5, 0.3, 15), (2.5, 0.6, -15), (2, 1.0, 30), (2, 1.2, -30),
                                     (1.2, 0.0, 40), (2.8, 0.0, -40), (2, -0.5, 0)]):
        pose = _pose(x, y, yaw)
        depth, labels = _room_depth(pose, box)
        color = np.dstack([labels * 40, labels * 20 + 60, np.full_like(labels, 128)]).astype(np.uint8)
        frames.append(FusionFrame(i, depth, color, K, pose, labels, np.ones((H, W), np.float32)))
    return frames


def test_tsdf_fusion_puts_the_surfaces_where_they_are(room):
    cfg = FusionConfig()
    median = float(np.nanmedian(np.stack([f.depth for f in room])))
    voxel = voxel_size(median, cfg)
    assert voxel == pytest.approx(median / cfg.depth_per_voxel) and 0.015 < voxel < 0.03  # 3.4 m / 150
    fused = integrate(room, voxel, cfg)
    v = fused.vertices
    assert len(v) > 10000 and len(fused.faces) > 10000 and fused.frames == len(room)
    # Every vertex lies on a room surface or on the box: distance to the nearest of them.
    d_room = np.min(np.abs(np.c_[v[:, 2], v[:, 0], 4 - v[:, 0], v[:, 1] + 1, 5 - v[:, 1]]), axis=1)
    on_box = (v[:, 0] > 1.55) & (v[:, 0] < 2.45) & (v[:, 1] > 2.55) & (v[:, 1] < 3.45) & (v[:, 2] < 0.45)
    assert np.median(d_room[~on_box]) < 0.3 * voxel and np.percentile(d_room[~on_box], 95) < voxel
    assert on_box.sum() > 500
    assert set(fused.seconds) == {"integrate", "extract"}


def test_filled_depth_weighs_less_than_measured(room):
    """Where a frame's filled depth disagrees with measured depth, the surface stays nearer the
    measured one: the far wall (y = 5) measured by four frames and filled 8 cm too near by the
    other four sits a third of the way over at ``measured_weight`` 2, halfway at 1. A surface only
    filled depth saw needs three frames."""
    from dataclasses import replace

    from reconstruction.depth import pixel_rays

    frames = []
    for f in room:
        R, t = f.cam_from_world[:, :3], f.cam_from_world[:, 3]
        centre_y = float((-R.T @ t)[1])
        world_y = np.einsum("j,jhw->hw", R[:, 1], pixel_rays(K, H, W) * f.depth) + centre_y  # R^T X_cam + centre
        wall = np.isfinite(world_y) & (world_y > 4.99)
        if f.idx % 2:  # filled, and 8 cm too near: the point on the ray at y = 4.92
            depth = np.where(wall, f.depth * (4.92 - centre_y) / (5.0 - centre_y), f.depth).astype(np.float32)
            frames.append(replace(f, depth=depth, filled=wall))
        else:
            frames.append(replace(f, filled=np.zeros_like(wall)))

    def wall_y(frames, cfg):  # the middle of the far wall, which every frame sees
        v = integrate(frames, 0.02, cfg).vertices
        mid = (v[:, 1] > 4.7) & (v[:, 2] > 0.8) & (v[:, 2] < 1.8) & (v[:, 0] > 1.5) & (v[:, 0] < 2.5)
        return float(np.median(v[mid, 1])), int(mid.sum())

    weighted, n = wall_y(frames, FusionConfig(measured_weight=2))
    even, _ = wall_y(frames, FusionConfig(measured_weight=1))
    assert n > 1000
    assert weighted == pytest.approx(5 - 0.08 / 3, abs=0.005) and even == pytest.approx(5 - 0.04, abs=0.005)
    cfg = FusionConfig(measured_weight=2)
    only_filled = [replace(f, filled=np.ones((H, W), bool)) for f in room]
    assert len(integrate(only_filled[:2], 0.02, cfg).vertices) == 0  # two frames' filled depth: nothing
    assert len(integrate(only_filled[:3], 0.02, cfg).vertices) > 1000
    one_each = [only_filled[0], replace(room[1], filled=np.zeros((H, W), bool))]
    assert len(integrate(one_each, 0.02, cfg).vertices) > 1000  # one measured frame and one filled
    for c in (cfg, FusionConfig()):
        assert len(integrate(room[:1], 0.02, c).vertices) == 0  # one frame alone makes no surface
    assert len(integrate(only_filled[:2], 0.02, FusionConfig()).vertices) > 1000  # all alike: two frames do


def test_the_tsdf_is_sized_to_the_blocks_the_depth_touches(room):
    """open3d's hash map is allocated up front (80 kB a block): sized by ``blocks_touched``, not
    a fixed 40000 (3.3 GB), it holds what integration needs, and the mesh is the same."""
    import open3d as o3d
    import open3d.core as o3c

    voxel, cfg = 0.02, FusionConfig()
    estimate = blocks_touched(room, voxel, voxel * cfg.trunc_voxels, cfg.depth_max_m)
    vbg = o3d.t.geometry.VoxelBlockGrid(("tsdf", "weight", "color"), (o3c.float32,) * 3, ((1), (1), (3)), voxel, 16,
                                        100, o3c.Device("CPU:0"))
    for f in room:
        depth = o3d.t.geometry.Image(o3c.Tensor(np.nan_to_num(f.depth)))
        T = o3c.Tensor(np.vstack([f.cam_from_world, [0, 0, 0, 1]]))
        vbg.hashmap().activate(vbg.compute_unique_block_coordinates(depth, o3c.Tensor(K), T, 1.0, 8.0,
                                                                    float(cfg.trunc_voxels)))
    used = vbg.hashmap().size()
    assert used <= 1.2 * estimate and estimate <= 1.5 * used  # 1081 used, 998 estimated
    sized, fixed = integrate(room, voxel, cfg), integrate(room, voxel, FusionConfig(block_count=40000))
    assert len(sized.vertices) == len(fixed.vertices) and len(sized.faces) == len(fixed.faces)
    assert np.allclose(np.sort(sized.vertices, axis=0), np.sort(fixed.vertices, axis=0))


def test_label_fusion_votes_and_remembers_the_frames(room):
    fused = integrate(room, 0.015, FusionConfig())
    lf = fuse_labels(fused.vertices, room)
    v = fused.vertices
    floor = np.abs(v[:, 2]) < 0.005
    wall = (np.abs(v[:, 1] - 5) < 0.005) & (v[:, 2] > 0.1)
    box_top = (np.abs(v[:, 2] - 0.4) < 0.005) & (v[:, 0] > 1.7) & (v[:, 0] < 2.3) & (v[:, 1] > 2.7) & (v[:, 1] < 3.3)
    assert np.mean(lf.labels[floor] == Label.FLOOR) > 0.95 and np.mean(lf.labels[wall] == Label.WALL) > 0.95
    assert np.mean(lf.labels[box_top] == Label.OBSTACLE) > 0.95
    assert np.all(lf.confidence >= 0) and np.all(lf.confidence <= 1)
    # The back wall straight ahead was seen by most frames; each frame list is sorted and valid.
    k = int(np.flatnonzero(wall)[0])
    frames = lf.frames_of(k)
    assert len(frames) >= 4 and np.all(np.diff(frames) > 0) and set(frames) <= set(range(len(room)))
    assert lf.frame_ptr[-1] == len(lf.frame_idx)

    # Without perception's wall votes, geometry finds the walls, floor and box.
    no_walls = [FusionFrame(f.idx, f.depth, f.color, f.K, f.cam_from_world,
                            np.where(f.labels == Label.WALL, Label.OTHER, f.labels).astype(np.uint8)) for f in room]
    refined = refine_labels(v, fused.vertex_normals, fuse_labels(v, no_walls))
    assert np.mean(refined.labels[wall] == Label.WALL) > 0.9
    assert np.mean(refined.labels[floor] == Label.FLOOR) > 0.95
    assert np.mean(refined.labels[box_top] == Label.OBSTACLE) > 0.95


def _grid(x: tuple[float, float], y: tuple[float, float], z: tuple[float, float], normal, step: float = 0.02):
    """Points on an axis-aligned rectangle (one of x, y, z ranges is a single value) and their normals."""
    axes = [np.arange(a, b + 1e-9, step) if b > a else np.array([a]) for a, b in (x, y, z)]
    p = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)
    return p, np.tile(np.asarray(normal, float), (len(p), 1))


def _refined(parts: list[tuple[np.ndarray, np.ndarray]], cfg: StructureConfig | None = None) -> list[np.ndarray]:
    """``refine_labels`` of the surface made of ``parts`` (points, normals) with no perception
    votes at all, split back into the parts' labels."""
    pos = np.vstack([p for p, _ in parts])
    nrm = np.vstack([n for _, n in parts])
    n = len(pos)
    nothing = LabelFusion(np.full(n, Label.OTHER, np.uint8), np.zeros(n, np.float32), np.zeros(n + 1, np.int64),
                          np.zeros(0, np.int32), np.zeros((n, len(MAP_LABELS)), np.float32))
    labels = refine_labels(pos, nrm, nothing, cfg or StructureConfig()).labels
    start = np.cumsum([0] + [len(p) for p, _ in parts])
    return [labels[a:b] for a, b in itertools.pairwise(start)]


def test_a_desk_under_a_noisy_ceiling_is_no_wall():
    # A hall: floor, a wall at y = 3 up to the 2.8 m ceiling, a 0.72 m desk front at y = 1, and a
    # ceiling of which every third patch faces sideways (as a fused ceiling's noise does).
    parts = [_grid((0, 2), (0, 3), (0, 0), (0, 0, 1)), _grid((0, 2), (3, 3), (0.04, 2.8), (0, -1, 0)),
             _grid((0.5, 1.5), (1, 1), (0.04, 0.72), (0, -1, 0))]
    ceiling, normals = _grid((0, 2), (0, 3), (2.8, 2.8), (0, 0, -1))
    normals[::3] = (1, 0, 0)
    parts.append((ceiling, normals))
    floor, wall, desk, ceil = _refined(parts)
    # The wall, but where it meets the floor and the ceiling: there the surface around a point
    # bends (the rules' normals come from 12 cm around it).
    height = parts[1][0][:, 2]
    assert np.all(floor == Label.FLOOR) and np.all(wall[(height > 0.1) & (height < 2.7)] == Label.WALL)
    assert np.mean(wall == Label.WALL) > 0.95
    assert np.all(desk == Label.OBSTACLE)  # the ceiling's sideways patches above it reach 2.8 m
    assert not np.any(ceil[::3][(ceiling[::3, 1] < 2.8)] == Label.WALL)


def test_a_long_wall_seen_only_low_is_a_wall_and_boxes_stay_obstacles():
    # A 0.3 m camera sees a corridor wall 2 m away only to about 1.3 m, never to the 2 m of the
    # height rule: it is a wall for being a long vertical plane. A box's 0.6 m front and a long
    # but low cabinet front (2 m, 0.45 m high) are not.
    parts = [_grid((0, 4), (0, 2), (0, 0), (0, 0, 1)), _grid((0, 4), (2, 2), (0.04, 1.3), (0, -1, 0)),
             _grid((1.0, 1.6), (1, 1), (0.04, 0.6), (0, -1, 0)), _grid((2.0, 4.0), (0.5, 0.5), (0.04, 0.45), (0, -1, 0))]
    floor, wall, box, cabinet = _refined(parts)
    assert np.all(floor == Label.FLOOR) and np.mean(wall == Label.WALL) > 0.98
    assert np.all(box == Label.OBSTACLE) and np.all(cabinet == Label.OBSTACLE)
    without = _refined(parts, StructureConfig(walls=None))[1]
    assert np.mean(without == Label.WALL) < 0.02  # the height rule alone: "obstacle"



def test_a_bumpy_wall_is_a_wall_by_the_surface_around_each_point():
    """A fused wall's vertex normals follow stereo's bumps: here each faces up to 60 degrees up
    or down at random. The rules read the normal of the surface around each vertex, and the wall
    is a wall; by the vertex normals alone most of it is not."""
    rng = np.random.default_rng(3)
    floor = _grid((0, 4), (0, 2), (0, 0), (0, 0, 1))
    wall, _ = _grid((0, 4), (2, 2), (0.04, 1.3), (0, -1, 0))
    wall[:, 1] += rng.normal(0.0, 0.005, len(wall))  # 5 mm of noise off the plane
    tilt = rng.uniform(-np.radians(60), np.radians(60), len(wall))
    bumpy = np.c_[np.zeros(len(wall)), -np.cos(tilt), np.sin(tilt)]
    box = _grid((1.0, 1.6), (1, 1), (0.04, 0.6), (0, -1, 0))
    _, labels, box_labels = _refined([floor, (wall, bumpy), box])
    assert np.mean(labels == Label.WALL) > 0.98 and np.all(box_labels == Label.OBSTACLE)
    raw = _refined([floor, (wall, bumpy), box], StructureConfig(normal_radius_m=None))[1]
    assert np.mean(raw == Label.WALL) < 0.5
