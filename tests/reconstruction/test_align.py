"""Gravity and scale alignment on exact synthetic geometry."""

from __future__ import annotations

import math

import numpy as np
import pytest

from data.demo_drive import camera_pose
from reconstruction.align import (
    AlignConfig,
    align,
    camera_centers,
    camera_up,
    transform_cameras,
    transform_points,
)
from reconstruction.pose_metrics import (
    ate_rmse,
    camera_alignment,
    relative_rotation_error_deg,
    rotation_angle_deg,
    umeyama,
)


def _random_similarity(rng: np.random.Generator) -> tuple[float, np.ndarray, np.ndarray]:
    q = rng.normal(size=4)
    q /= np.linalg.norm(q)
    w, x, y, z = q
    R = np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                  [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                  [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])
    return float(rng.uniform(0.05, 5.0)), R, rng.normal(size=3) * 3


def _scene(pitch_deg: float, turn: bool, height: float = 0.3, n: int = 30, seed: int = 0):
    """Cameras driving (or carried) over a floor with some wall points; world frame Z up."""
    rng = np.random.default_rng(seed)
    cams = []
    for i in range(n):
        heading = (math.pi / 2) * i / (n - 1) if turn else 0.0
        pos = np.array([0.3 * i * math.cos(heading / 2), 0.3 * i * math.sin(heading / 2)])
        cams.append(camera_pose(pos, heading, height, pitch_deg, rng.normal(0, 0.3))[:3])
    floor = np.c_[rng.uniform(-2, 12, (3000, 2)), rng.normal(0, 0.001, 3000)]
    wall = np.c_[rng.uniform(-2, 12, 800), np.full(800, 1.5), rng.uniform(0, 2.5, 800)]
    return np.stack(cams), np.vstack([floor, wall])


def _to_sfm(cams: np.ndarray, points: np.ndarray, s: float, R: np.ndarray, t: np.ndarray):
    """Express a metric world scene in an SfM frame: x_sfm = s R x_world + t."""
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = s * R, t
    return transform_cameras(cams, T), transform_points(points, T)


@pytest.mark.parametrize("pitch, turn", [(4.0, True), (4.0, False), (30.0, True)])
def test_align_recovers_up_scale_and_floor(pitch, turn):
    rng = np.random.default_rng(1)
    cams, points = _scene(pitch, turn)
    s, R, t = _random_similarity(rng)
    cams_sfm, points_sfm = _to_sfm(cams, points, s, R, t)
    a = align(cams_sfm, points_sfm, cfg=AlignConfig(camera_height_m=0.3))
    assert a.up_source == "floor_plane" and a.scale_source == "camera_height"
    assert a.scale * s == pytest.approx(1.0, rel=0.005)
    world = transform_points(points_sfm, a.world_from_sfm)
    assert np.abs(np.median(world[:3000, 2])) < 0.001  # the floor is z = 0
    cams_world = transform_cameras(cams_sfm, a.world_from_sfm)
    assert np.allclose(camera_centers(cams_world)[:, 2], 0.3, atol=0.003)
    # Up is the true up: the recovered world differs from the truth by a yaw and a shift only.
    true_to_recovered = np.transpose(cams_world[:, :, :3], (0, 2, 1)) @ cams[:, :, :3]
    tilt = np.degrees(np.arccos(np.clip(true_to_recovered[:, 2, 2], -1, 1)))
    assert tilt.max() < 0.2
    assert a.scale_uncertainty is not None and a.scale_uncertainty < 0.01



@pytest.mark.parametrize("seed", range(3))
def test_floor_offset_to_millimetres_on_a_noisy_long_drive(seed):
    """Metric scale from a 30 cm mount needs the floor to a few millimetres over the whole drive:
    SfM floor points scatter by millimetres, and points just above the floor (object feet,
    skirtings) skew them upwards. On the demo drive a single refit per band once kept a
    0.19-degree tilt (3.6 % scale error); the plane refitted to convergence must not."""
    rng = np.random.default_rng(seed)
    cams, _ = _scene(4.0, True, n=48)
    floor = np.c_[rng.uniform(-1, 14, (800, 2)), rng.normal(0, 0.004, 800)]  # 14 m, 4 mm noise
    feet = np.c_[rng.uniform(-1, 14, (600, 2)), rng.uniform(0.0, 0.05, 600)]
    clutter = np.c_[rng.uniform(-1, 14, (600, 2)), rng.uniform(0.05, 1.0, 600)]
    s, R, t = _random_similarity(rng)
    cams_sfm, points_sfm = _to_sfm(cams, np.vstack([floor, feet, clutter]), s, R, t)
    a = align(cams_sfm, points_sfm, cfg=AlignConfig(camera_height_m=0.3))
    heights = camera_centers(transform_cameras(cams_sfm, a.world_from_sfm))[:, 2] / (a.scale * s)
    assert a.scale * s == pytest.approx(1.0, rel=0.005)  # one RANSAC refit per band: 12-15 %
    assert np.ptp(heights) < 0.002  # no tilt: under 0.01 degrees over 14 m

def test_camera_up_ignores_pitch():
    cams, _ = _scene(30.0, True)
    assert np.degrees(np.arccos(camera_up(cams) @ [0, 0, 1])) < 1.0
    straight, _ = _scene(4.0, False)
    assert np.degrees(np.arccos(camera_up(straight) @ [0, 0, 1])) < 5.0


def test_scale_from_speed_and_from_user():
    cams, points = _scene(4.0, False)
    s, R, t = _random_similarity(np.random.default_rng(3))
    cams_sfm, points_sfm = _to_sfm(cams, points, s, R, t)
    times = np.arange(len(cams)) * 0.6  # 0.3 m every 0.6 s: 0.5 m/s
    a = align(cams_sfm, points_sfm, times, AlignConfig(camera_height_m=None, speed_m_s=0.5))
    assert a.scale_source == "speed" and a.scale * s == pytest.approx(1.0, rel=0.001)
    u = align(cams_sfm, points_sfm, times, AlignConfig(scale_factor=2.0))
    assert u.scale_source == "user" and u.scale == 2.0
    n = align(cams_sfm, points_sfm, None, AlignConfig(camera_height_m=None))
    assert n.scale_source == "none" and n.scale_uncertainty is None


def test_no_floor_falls_back_to_camera_up():
    cams, points = _scene(4.0, True)
    walls_only = points[3000:]
    a = align(cams, walls_only, cfg=AlignConfig(camera_height_m=0.3))
    assert a.up_source == "camera_up" and a.scale_source == "none"


def test_pose_metrics():
    rng = np.random.default_rng(0)
    gt = rng.normal(size=(20, 3))
    s, R, t = _random_similarity(rng)
    est = (gt - t) @ R / s  # gt = s R est + t
    ate, (s2, R2, t2) = ate_rmse(est, gt)
    assert ate < 1e-9 and s2 == pytest.approx(s) and np.allclose(R2, R)
    cams, _ = _scene(4.0, True)
    assert relative_rotation_error_deg(cams, cams) < 1e-6
    assert rotation_angle_deg(np.eye(3)) == pytest.approx(0.0)


def test_camera_alignment_fixes_the_roll_a_straight_path_leaves_open():
    # A straight drive: the centres alone do not say how the map turns about the path; with the
    # cameras' axes the similarity is exact. Centres with 1 mm noise, as SfM's.
    rng = np.random.default_rng(1)
    gt_cams, _ = _scene(4.0, False)
    s, R, t = _random_similarity(rng)
    est = transform_cameras(gt_cams, np.linalg.inv(np.r_[np.c_[s * R, t], [[0, 0, 0, 1]]]))
    noisy = est.copy()
    noisy[:, :, 3] += rng.normal(0, 0.001 / s, (len(est), 3))
    gt_world_from_cam = np.linalg.inv(np.concatenate([gt_cams, np.tile([[[0, 0, 0, 1.0]]], (len(gt_cams), 1, 1))], 1))
    s2, R2, _ = camera_alignment(noisy, gt_world_from_cam)
    assert s2 == pytest.approx(s, rel=1e-3) and rotation_angle_deg(R2 @ R.T) < 0.2
    _, R3, _ = umeyama(camera_centers(noisy), gt_world_from_cam[:, :3, 3])
    assert rotation_angle_deg(R3 @ R.T) > 5  # the centres alone: roll about the path is noise


def test_off_path_finds_a_camera_that_jumps_and_spares_turns_ramps_and_gaps():
    from reconstruction.posing import off_path

    t = np.arange(20.0)
    line = np.c_[t * 0.3, np.zeros(20), np.full(20, 0.3)]
    assert off_path(line, np.arange(20)) == [None] * 20
    for k in (0, 10, 19):  # a wrong registration 1.9 m up, at the start, the middle, the end
        bad = line.copy()
        bad[k, 2] = 2.2
        found = off_path(bad, np.arange(20))
        assert found[k] is not None and found[k] > 5 and all(f is None for i, f in enumerate(found) if i != k)
    angle = t / 19 * np.pi  # a half turn of 5 m radius, climbing a ramp
    arc = np.c_[5 * np.cos(angle), 5 * np.sin(angle), 0.3 + 0.05 * t]
    assert off_path(arc, np.arange(20)) == [None] * 20
    kept = np.r_[0:5, 9:20]  # four frames missing: a longer step there is no jump
    assert off_path(line[kept], kept) == [None] * len(kept)
    rng = np.random.default_rng(0)  # uneven speed and 1 cm noise
    uneven = np.c_[np.cumsum(rng.uniform(0.1, 0.5, 20)), np.zeros(20), np.full(20, 0.3)] + rng.normal(0, 0.01, (20, 3))
    assert off_path(uneven, np.arange(20)) == [None] * 20


def test_detached_runs_cut_off_frames_posed_wrongly_together_and_spare_gaps_and_single_outliers():
    from reconstruction.posing import detached_runs, off_path

    t = np.arange(24.0)
    line = np.c_[t * 0.28, np.zeros(24), np.full(24, 0.3)]
    assert detached_runs(line, np.arange(24)) == [None] * 24
    tail = line.copy()  # the last two frames 0.9 m off, together (seen at a drive's final turn)
    tail[22:] += [0.85, -0.1, -0.25]
    assert [k for k, f in enumerate(off_path(tail, np.arange(24))) if f] == [22]  # the neighbour test sees one
    found = detached_runs(tail, np.arange(24))
    assert [k for k, f in enumerate(found) if f] == [22, 23] and "steps from the drive's camera" in found[22]
    start = line.copy()  # likewise the first three
    start[:3, 1] += 1.2
    assert [k for k, f in enumerate(detached_runs(start, np.arange(24))) if f] == [0, 1, 2]
    one = line.copy()  # one bad camera in the middle: only it goes, the rest of the drive rejoins
    one[12, 2] = 1.5
    assert [k for k, f in enumerate(detached_runs(one, np.arange(24))) if f] == [12]
    kept = np.r_[0:8, 14:24]  # six frames missing: a longer step there is no jump
    assert detached_runs(line[kept], kept) == [None] * len(kept)
    # Given the viewing depth (4 m here), the same: those jumps are a quarter of it or more.
    for moved, cut in ((tail, [22, 23]), (start, [0, 1, 2]), (one, [12]), (line, [])):
        found = detached_runs(moved, np.arange(24), depth=4.0)
        assert [k for k, f in enumerate(found) if f] == cut
        assert all("of the distance to what it sees" in found[k] for k in cut)


def test_detached_runs_keep_a_hand_held_drive_whose_model_bends_a_little():
    """The 7-Scenes kitchen self-calibrated (f 14 % short): 6 mm steps at 30 Hz, 1.9 m from what
    the camera sees, and at frame 162 a step of 3.3 median steps, 2 cm: the drive's last 38
    frames are a little off, not somewhere else. In steps alone they are cut off; against the
    viewing depth (1 % of it) they stay."""
    from reconstruction.posing import detached_runs

    rng = np.random.default_rng(3)
    steps = rng.uniform(0.004, 0.008, (199, 1)) * np.array([[0.8, 0.6, 0.0]])
    centres = np.vstack([[0, 0, 1.4], [0, 0, 1.4] + np.cumsum(steps, axis=0)])
    centres[162:] += [0.0, 0.019, 0.003]
    idx = np.arange(200)
    assert [k for k, f in enumerate(detached_runs(centres, idx)) if f] == list(range(162, 200))
    assert detached_runs(centres, idx, depth=1.9) == [None] * 200


def test_steep_segments_cut_off_what_a_robot_cannot_climb_and_keep_ramps():
    from reconstruction.posing import steep_segments

    t = np.arange(30.0)
    flat = np.c_[t * 0.3, np.zeros(30), np.full(30, 0.3)]
    assert steep_segments(flat, 0.3) == [None] * 30
    ramp = flat.copy()  # a 15 % car-park ramp, 0.9 m up
    ramp[:, 2] += np.clip(t - 10, 0, 10) * 0.3 * 0.15
    assert steep_segments(ramp, 0.3) == [None] * 30
    start = flat.copy()  # SfM put the first four cameras 0.8-2 m up (seen in the 14-frame test drive)
    start[:4, 2] = [2.31, 2.18, 2.04, 1.07]
    found = steep_segments(start, 0.3)
    assert all(found[:4]) and found[4:] == [None] * 26 and "steeper than a robot drives" in found[0]
    one = flat.copy()  # one bad camera between two good runs: only it goes
    one[15, 2] = 1.5
    assert [k for k, f in enumerate(steep_segments(one, 0.3)) if f] == [15]
