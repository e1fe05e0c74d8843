"""Real-data smoke test: a real low-mounted robot video (320x240, 24 fps, MPEG-4 in AVI)."""

from __future__ import annotations

import cv2

from backend.cli import main
from backend.workspace import Workspace


def test_ingest_real_robot_video(shared_data, tmp_path, capsys):
    video = shared_data / "robot-carpet-videos" / "video2.avi"
    ws = tmp_path / "ws"
    assert main(["--workspace", str(ws), "ingest", "robot", "carpet", str(video), "--fps", "2"]) == 0
    store = Workspace(ws).store()
    with store.reader() as con:
        rows = con.execute("SELECT idx, timestamp_s, image_path, width, height, sharpness FROM frames "
                           "ORDER BY idx").fetchall()
        summary = store.last_run(con, "robot", "carpet", "ingest")["summary"]
    # 630 frames = 26.25 s at 24 fps: 53 windows at 2 fps, minus the few blurred ones.
    assert summary["decoded_windows"] == 53
    assert 45 <= len(rows) <= 53 and len(rows) + len([s for s in summary["skipped"] if "blurred" in s["reason"]]) == 53
    times = [r[1] for r in rows]
    assert times[0] < 0.5 and 25.0 < times[-1] < 26.3 and all(b > a for a, b in zip(times, times[1:]))
    vdir = Workspace(ws).version_dir("robot", "carpet")
    img = cv2.imread(str(vdir / rows[10][2]))
    assert img.shape == (240, 320, 3) and (rows[10][3], rows[10][4]) == (320, 240)
    assert "frames ingested" in capsys.readouterr().out
