"""The pose stage end to end on demo drives, and its failure paths."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from backend.cli import main
from backend.workspace import Workspace
from data.demo_drive import DriveConfig, generate_version
from reconstruction.align import camera_centers
from reconstruction.pose_metrics import ate_rmse


def _posed(ws: Path, site: str, version: str) -> tuple[list, dict]:
    store = Workspace(ws).store()
    with store.reader() as con:
        vid = store.require_version(con, site, version)
        frames = con.execute("SELECT idx, source_name, registered, cam_from_world, unregistered_reason, num_points "
                             "FROM frames WHERE version_id = ? ORDER BY idx", [vid]).fetchall()
        rec = con.execute("SELECT registered, points, alignment, other_models FROM reconstructions "
                          "WHERE version_id = ?", [vid]).fetchone()
        tracks = con.execute("SELECT count(*), count(DISTINCT point_id), min(frame_idx), max(frame_idx) "
                             "FROM point_tracks WHERE version_id = ?", [vid]).fetchone()
    return frames, {"registered": rec[0], "points": rec[1], "alignment": json.loads(rec[2]),
                    "other_models": json.loads(rec[3]), "tracks": tracks}


@pytest.mark.slow
def test_pose_stage_on_the_demo_corridor_and_turn(tmp_path, capsys):
    # The first half of the demo drive at full size and spacing: the corridor and the turn.
    drive = tmp_path / "drive"
    generate_version(DriveConfig(frames=24, path_fraction=23 / 47), "v2", drive)
    ws = tmp_path / "ws"
    assert main(["--workspace", str(ws), "ingest", "demo", "v2", str(drive), "--fps", "0"]) == 0
    assert main(["--workspace", str(ws), "process", "demo", "v2"]) == 0
    frames, rec = _posed(ws, "demo", "v2")
    assert all(f[2] for f in frames) and rec["registered"] == 24  # every frame registered
    est = np.array([np.reshape(f[3], (3, 4)) for f in frames])
    gt_world_from_cam = np.array([np.loadtxt(drive / f"frame-{i:06d}.pose.txt") for i in range(24)])
    gt = gt_world_from_cam[:, :3, 3]
    length = np.linalg.norm(np.diff(gt, axis=0), axis=1).sum()
    ate, (s, _, _) = ate_rmse(camera_centers(est), gt)
    assert ate < 0.01 * length
    assert abs(s - 1) < 0.03  # metric from the 0.3 m camera height
    assert rec["alignment"]["scale_source"] == "camera_height" and rec["alignment"]["up_source"] == "floor_plane"
    # Z up, floor at z = 0: camera heights are the mount's, and camera rotations differ from
    # the truth only by a yaw.
    assert np.allclose(camera_centers(est)[:, 2], 0.3, atol=0.015)
    true_to_est = np.transpose(est[:, :, :3], (0, 2, 1)) @ np.linalg.inv(gt_world_from_cam)[:, :3, :3]
    assert np.degrees(np.arccos(np.clip(true_to_est[:, 2, 2], -1, 1))).max() < 1.0
    n_obs, n_points, first, last = rec["tracks"]
    assert rec["points"] > 1000 and n_points == rec["points"] and n_obs > 2 * n_points
    assert (first, last) == (0, 23) and all(f[5] > 50 for f in frames)
    assert list((ws / "sites" / "demo" / "v2" / "colmap").glob("pycolmap.log.*"))
    capsys.readouterr()
    assert main(["--workspace", str(ws), "process", "demo", "v2"]) == 0
    assert "pose: already done" in capsys.readouterr().out


def test_blank_frames_give_a_clear_error(tmp_path, capsys):
    src = tmp_path / "blank"
    src.mkdir()
    for i in range(8):
        cv2.imwrite(str(src / f"{i}.png"), np.full((240, 320, 3), 20 + i, np.uint8))
    ws = tmp_path / "ws"
    assert main(["--workspace", str(ws), "ingest", "s", "v1", str(src), "--blur-ratio", "0"]) == 0
    capsys.readouterr()
    assert main(["--workspace", str(ws), "process", "s", "v1"]) == 2
    err = capsys.readouterr().err
    assert "only 0 of 8 frames could be posed" in err and "too dark" in err and "Traceback" not in err
    assert main(["--workspace", str(ws), "status"]) == 0
    assert "FAILED pose" in capsys.readouterr().out


def test_two_unconnected_halves_keep_the_larger_and_say_why(tmp_path, small_drive, capsys):
    src = tmp_path / "halves"
    src.mkdir()
    picks = list(range(0, 12)) + list(range(38, 48))  # the corridor, then the far end of the hall
    for k, i in enumerate(picks):
        (src / f"{k:03d}.png").symlink_to(small_drive / "v1" / f"frame-{i:06d}.color.png")
    (src / "camera-intrinsics.txt").symlink_to(small_drive / "v1" / "camera-intrinsics.txt")
    ws = tmp_path / "ws"
    assert main(["--workspace", str(ws), "ingest", "s", "v1", str(src), "--fps", "0"]) == 0
    assert main(["--workspace", str(ws), "process", "s", "v1"]) == 0
    frames, rec = _posed(ws, "s", "v1")
    assert rec["registered"] == 12 and [f[2] for f in frames] == [True] * 12 + [False] * 10
    assert rec["other_models"] and rec["other_models"][0]["frames"] == 10
    assert all("separate, smaller model of 10 frames" in f[4] for f in frames[12:])
    capsys.readouterr()
    assert main(["--workspace", str(ws), "frames", "s", "v1", "--unregistered"]) == 0
    out = capsys.readouterr().out
    assert "10 frames not registered" in out and "012.png: registered only in a separate" in out
