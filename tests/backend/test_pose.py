"""The pose stage's options and failure paths (its accuracy: tests/backend/test_demo.py)."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np

from backend.cli import main
from backend.workspace import Workspace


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
    assert main(["--workspace", str(ws), "process", "s", "v1", "--until", "pose"]) == 0
    frames, rec = _posed(ws, "s", "v1")
    assert rec["registered"] == 12 and [f[2] for f in frames] == [True] * 12 + [False] * 10
    assert rec["other_models"] and rec["other_models"][0]["frames"] == 10
    assert all("separate, smaller model of 10 frames" in f[4] for f in frames[12:])
    capsys.readouterr()
    assert main(["--workspace", str(ws), "frames", "s", "v1", "--unregistered"]) == 0
    out = capsys.readouterr().out
    assert "10 frames not registered" in out and "012.png: registered only in a separate" in out


def test_global_mapper_option(tmp_path, small_drive):
    ws = tmp_path / "ws"
    assert main(["--workspace", str(ws), "ingest", "d", "v1", str(small_drive / "v1"), "--fps", "0",
                 "--max-frames", "20"]) == 0
    assert main(["--workspace", str(ws), "process", "d", "v1", "--mapper", "global",
                 "--intrinsics", "250,250,160,120", "--until", "pose"]) == 0
    frames, rec = _posed(ws, "d", "v1")
    assert rec["registered"] == 20 and all(f[2] for f in frames)
    store = Workspace(ws).store()
    with store.reader() as con:
        sfm = store.last_run(con, "d", "v1", "pose")["config"]["sfm"]
    assert sfm["mapper"] == "global" and sfm["intrinsics"] == [250, 250, 160, 120]


def test_low_resolution_drive_registers_every_frame(tmp_path, small_drive):
    # At 320x240 the mapper tends to split v2 of the demo drive at the turn (43 + 25 frames);
    # continuing from the largest model with relaxed pose thresholds joins the parts.
    ws = tmp_path / "ws"
    assert main(["--workspace", str(ws), "ingest", "d", "v2", str(small_drive / "v2"), "--fps", "0"]) == 0
    assert main(["--workspace", str(ws), "process", "d", "v2", "--until", "pose"]) == 0
    frames, rec = _posed(ws, "d", "v2")
    # Multi-threaded, a few frames at the turn sometimes still posed off the path after
    # re-registration (a CI run: frames 23-26, 0.74 m up) and were dropped with a note. Seeded (as
    # SfM is in tests), one model holds every frame.
    assert rec["registered"] == 48 and all(f[2] for f in frames) and rec["other_models"] == []


def test_eval_poses_with_the_sequences_intrinsics_or_self_calibrated(tmp_path, small_drive, capsys):
    for flag, intrinsics in (([], [250, 250, 160, 120]), (["--self-calibrate"], None)):
        out = tmp_path / f"poses{len(flag)}.json"
        assert main(["eval", "poses", str(small_drive / "v1"), "--limit", "24", "--json", str(out), *flag]) == 0
        result = json.loads(out.read_text())
        assert result["config"]["sfm"]["intrinsics"] == intrinsics
        assert result["registered_fraction"] == 1.0 and result["ate_rmse_m"] < 0.02
        assert ("map_again_s" in result["timings"]) == (intrinsics is None)  # self-calibrated: mapped twice
    assert "ATE" in capsys.readouterr().out


def test_a_hand_held_drive_comes_out_unscaled_with_the_right_up(tmp_path, capsys):
    """A walker's camera, 1.25-1.55 m high and pitched 19-31 degrees down, along a straight
    corridor: its own axes point 25 degrees off up, and the robot's 0.3 m camera height (the
    default) does not apply. Up comes from the floor the plumb edges agree with; the map is
    left unscaled, and process and status say so."""
    from data.demo_drive import DriveConfig, generate_version

    cfg = DriveConfig(frames=20, path_fraction=0.4, width=320, height=240, camera_height_m=1.4, pitch_down_deg=25,
                      height_sway_m=0.15, pitch_sway_deg=6, wobble_deg=2.0)
    generate_version(cfg, "v1", tmp_path / "walk")
    ws = tmp_path / "ws"
    assert main(["--workspace", str(ws), "ingest", "walk", "v1", str(tmp_path / "walk"), "--fps", "0"]) == 0
    capsys.readouterr()
    assert main(["--workspace", str(ws), "process", "walk", "v1", "--until", "pose"]) == 0
    err = capsys.readouterr().err
    assert "warning: walk/v1: the map is unscaled" in err and "a hand-held camera?" in err
    frames, rec = _posed(ws, "walk", "v1")
    a = rec["alignment"]
    assert a["scale_source"] == "none" and a["up_source"] == "floor_plane" and a["camera_up_deg"] > 20
    assert a["tilt_spread_deg"] > 3 and a["lines_up_deg"] < 1
    up_error = []
    for _idx, name, registered, pose, *_ in frames:
        assert registered
        est = np.asarray(pose, float).reshape(3, 4)
        truth = np.linalg.inv(np.loadtxt(tmp_path / "walk" / name.replace(".color.png", ".pose.txt")))
        up_est, up_true = est[:, :3] @ [0, 0, 1.0], truth[:3, :3] @ [0, 0, 1.0]
        up_error.append(np.degrees(np.arccos(np.clip(up_est @ up_true, -1, 1))))
    assert np.median(up_error) < 1.0 and max(up_error) < 2.0
    assert main(["--workspace", str(ws), "status"]) == 0
    out = capsys.readouterr().out
    assert "UNSCALED" in out and "warning: the camera height was not used for scale" in out
