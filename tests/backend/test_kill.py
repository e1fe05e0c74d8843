"""A process killed in the middle of a stage leaves the store as it was before the stage."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import cv2
import numpy as np
import pytest
from drives import link_first_frames  # tests/support/drives.py

from backend.cli import main
from backend.workspace import Workspace


def _frames(ws: Path) -> list[tuple]:
    store = Workspace(ws).store()
    with store.reader() as con:
        return con.execute("SELECT idx, image_path, source_name FROM frames ORDER BY idx").fetchall()


def _long_video(path: Path, n: int = 400) -> Path:
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 24.0, (640, 480))
    rng = np.random.default_rng(0)
    base = cv2.resize((rng.random((120, 200, 3)) * 255).astype(np.uint8), (1600, 960), interpolation=cv2.INTER_NEAREST)
    for i in range(n):
        writer.write(base[i: i + 480, i: i + 640])
    writer.release()
    return path


def test_kill_during_ingest_keeps_the_previous_frames(tmp_path):
    ws = tmp_path / "ws"
    first = tmp_path / "first"
    first.mkdir()
    for i in range(3):
        cv2.imwrite(str(first / f"{i}.png"), (np.random.default_rng(i).random((240, 320, 3)) * 255).astype(np.uint8))
    assert main(["--workspace", str(ws), "ingest", "s", "v1", str(first)]) == 0
    before = _frames(ws)
    vdir = Workspace(ws).version_dir("s", "v1")
    (old_folder,) = [p for p in vdir.iterdir()]

    video = _long_video(tmp_path / "long.avi")
    proc = subprocess.Popen(
        [sys.executable, "-m", "backend.cli", "--workspace", str(ws), "ingest", "s", "v1", str(video),
         "--fps", "0", "--force"], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.monotonic() + 60
    try:
        # Kill it once it has written a good part of the new frames, well before it commits.
        while time.monotonic() < deadline:
            staged = [p for p in vdir.iterdir() if p != old_folder]
            if staged and len(list(staged[0].iterdir())) >= 40:
                break
            assert proc.poll() is None, "ingest finished before it could be killed"
            time.sleep(0.02)
        else:
            raise AssertionError("ingest never started writing frames")
        os.kill(proc.pid, signal.SIGKILL)
    finally:
        proc.wait(timeout=30)
    assert proc.returncode == -signal.SIGKILL

    # The store is exactly as before: same frames, same files, no trace of the killed run.
    assert _frames(ws) == before
    assert all((vdir / rel).exists() for _, rel, _ in before)
    store = Workspace(ws).store()
    with store.reader() as con:
        assert con.execute("SELECT stage, status FROM runs ORDER BY run_id").fetchall() == [("ingest", "done")]
    # A new run cleans up the killed run's partial folder and completes.
    assert main(["--workspace", str(ws), "ingest", "s", "v1", str(video), "--fps", "2", "--force"]) == 0
    after = _frames(ws)
    assert len(after) == 34 and after[0][2] != before[0][2]  # 400 frames at 24 fps = 16.7 s, at 2 fps
    assert [p.name for p in vdir.iterdir()] == [after[0][1].split("/")[0]]


def _children(pid: int) -> list[int]:
    """The processes whose parent is ``pid`` (Linux /proc)."""
    out = []
    for p in Path("/proc").iterdir():
        if p.name.isdigit():
            try:
                stat = (p / "stat").read_text()
            except OSError:
                continue
            if int(stat.rsplit(")", 1)[1].split()[1]) == pid:
                out.append(int(p.name))
    return out


def test_workers_die_with_a_killed_parent(tmp_path):
    # A parent running slow jobs on two spawned workers is killed with SIGKILL (no clean-up runs).
    code = ("import time\n"
            "from backend.workers import process_map\n"
            "list(process_map(time.sleep, [60, 60, 60, 60], workers=2))\n")
    parent = subprocess.Popen([sys.executable, "-c", code], cwd=Path(__file__).parents[2])
    try:
        def workers() -> list[int]:  # the pool's workers (spawn_main), not its resource tracker
            return [c for c in _children(parent.pid)
                    if b"spawn_main" in Path(f"/proc/{c}/cmdline").read_bytes()]
        deadline = time.monotonic() + 60
        while len(workers()) < 2:
            assert time.monotonic() < deadline and parent.poll() is None, "the workers never started"
            time.sleep(0.1)
        time.sleep(2)  # the workers run their initializer, then a job
        pids = workers()
        os.kill(parent.pid, signal.SIGKILL)
    finally:
        parent.wait(timeout=30)
    deadline = time.monotonic() + 10
    while any(Path(f"/proc/{p}").exists() and "Z" not in Path(f"/proc/{p}/stat").read_text().rsplit(")", 1)[1][:3]
              for p in pids):
        assert time.monotonic() < deadline, f"workers {pids} outlived their killed parent"
        time.sleep(0.1)


def test_sigterm_during_sfm_ends_quietly_and_the_stage_runs_again(tmp_path, small_drive):
    # pycolmap's glog handler used to answer SIGTERM with a stack dump ("*** SIGTERM received").
    ws = tmp_path / "ws"
    assert main(["--workspace", str(ws), "ingest", "s", "v1", str(small_drive / "v1"), "--fps", "0"]) == 0
    colmap = Workspace(ws).version_dir("s", "v1") / "colmap"
    proc = subprocess.Popen([sys.executable, "-m", "backend.cli", "--workspace", str(ws), "process", "s", "v1",
                             "--until", "pose"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 60
        while not list(colmap.glob("**/database.db")):  # inside pycolmap: extracting features
            assert proc.poll() is None and time.monotonic() < deadline, "pose finished or never started SfM"
            time.sleep(0.02)
        time.sleep(0.5)
        proc.terminate()
        _, err = proc.communicate(timeout=30)
    finally:
        proc.kill()
    assert proc.returncode == -signal.SIGTERM
    assert "SIGTERM" not in err and "***" not in err and "Traceback" not in err, err
    with Workspace(ws).store().reader() as con:
        assert con.execute("SELECT stage FROM runs ORDER BY run_id").fetchall() == [("ingest",)]
    assert main(["--workspace", str(ws), "process", "s", "v1", "--until", "pose"]) == 0
    with Workspace(ws).store().reader() as con:
        assert con.execute("SELECT count(*) FROM frames WHERE registered").fetchone() == (48,)


STAGES = ("ingest", "pose", "depth", "perceive", "fuse")


def _outcome(ws: Path) -> dict:
    """What a processed version holds: frames posed, verdicts, label counts, mesh size."""
    store = Workspace(ws).store()
    with store.reader() as con:
        return {
            "frames": con.execute("SELECT idx, source_name, registered FROM frames ORDER BY idx").fetchall(),
            "poses": np.array(con.execute("SELECT cam_from_world FROM frames WHERE registered ORDER BY idx")
                              .fetchall(), float).reshape(-1, 12),
            "verdicts": con.execute("SELECT frame_idx, module, verdict FROM detections ORDER BY ALL").fetchall(),
            "map": con.execute("SELECT vertices, faces, labels FROM maps").fetchone(),
            "damaged": [p for stage in STAGES for p in _damaged(ws, stage)],
        }


def _damaged(ws: Path, stage: str) -> list[str]:
    from backend.stage import StageContext

    return StageContext(Workspace(ws), "s", "v1", stage, None).damaged()


def _done_stages(ws: Path) -> list[str]:
    with Workspace(ws).store().reader() as con:
        return [r[0] for r in con.execute("SELECT stage FROM runs WHERE status = 'done' ORDER BY run_id").fetchall()]


def _stderr_lines(proc: subprocess.Popen) -> list[str]:
    """The lines the process writes to stderr, as it writes them (read by a thread)."""
    lines: list[str] = []

    def read() -> None:
        for line in proc.stderr:
            lines.append(line)

    threading.Thread(target=read, daemon=True).start()
    return lines


@pytest.mark.slow
def test_process_killed_at_random_points_of_every_stage_resumes_to_the_same_map(tmp_path, small_drive, capsys):
    """SIGKILL once inside each stage, at a seeded random moment of its duration in an
    uninterrupted run, each time resuming as a user would: the final store matches that run.
    Then a damaged and a missing file of the result: reported, and built again."""
    from backend.errors import MapreviewError
    from backend.export import export_map
    from backend.mapview import load_map_view

    drive = link_first_frames(small_drive, tmp_path / "drive", 20)
    ingest = ["ingest", "s", "v1", str(drive), "--fps", "0"]
    reference = tmp_path / "reference"
    assert main(["--workspace", str(reference), *ingest]) == 0
    assert main(["--workspace", str(reference), "process", "s", "v1"]) == 0
    with Workspace(reference).store().reader() as con:
        spans = dict(con.execute("SELECT stage, epoch(ended_at - started_at) FROM runs WHERE status = 'done'")
                     .fetchall())
    want = _outcome(reference)

    ws, rng, kills = tmp_path / "ws", np.random.default_rng(25), []
    for stage in STAGES:
        if stage != "ingest" and "ingest" not in _done_stages(ws):
            assert main(["--workspace", str(ws), *ingest]) == 0  # the killed ingest, run again
        command = ingest if stage == "ingest" else ["process", "s", "v1"]
        proc = subprocess.Popen([sys.executable, "-m", "backend.cli", "--workspace", str(ws), *command],
                                stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
                                cwd=Path(__file__).parents[2])
        lines = _stderr_lines(proc)
        try:
            deadline = time.monotonic() + 120
            vdir = Workspace(ws).version_dir("s", "v1")  # ingest has begun when its frames folder has
            while not (any(f"s/v1 {stage}: running" in line for line in lines) if stage != "ingest"
                       else vdir.is_dir() and any(vdir.glob("frames-*"))):
                assert proc.poll() is None and time.monotonic() < deadline, f"{stage} never ran: {''.join(lines)}"
                time.sleep(0.01)
            wait = float(rng.uniform(0.05, 0.6)) * spans[stage]
            time.sleep(wait)
            assert proc.poll() is None, f"{stage} ended before {wait:.2f} s of its {spans[stage]:.2f} s"
            os.kill(proc.pid, signal.SIGKILL)
            kills.append(stage)
        finally:
            proc.wait(timeout=60)
        assert stage not in _done_stages(ws)  # a killed run leaves no record of itself
    assert kills == list(STAGES)
    assert main(["--workspace", str(ws), "process", "s", "v1"]) == 0
    got = _outcome(ws)
    assert got["frames"] == want["frames"] and len(got["frames"]) == 20
    assert got["verdicts"] == want["verdicts"] and len(got["verdicts"]) > 20
    assert np.abs(got["poses"] - want["poses"]).max() < 1e-6
    assert got["map"] == want["map"] and got["damaged"] == []

    # A damaged file is reported by the readers, never used; a missing one is built again by process.
    vdir = Workspace(ws).version_dir("s", "v1")
    (mesh,) = vdir.glob("map-*/mesh.ply")
    with open(mesh, "r+b") as f:  # one flipped byte in the middle of the mesh
        f.seek(mesh.stat().st_size // 2)
        byte = f.read(1)
        f.seek(-1, 1)
        f.write(bytes([byte[0] ^ 0xFF]))
    for read in (lambda: load_map_view(Workspace(ws), "s", "v1"),
                 lambda: export_map(Workspace(ws), "s", "v1", "glb", tmp_path / "m.glb")):
        with pytest.raises(MapreviewError, match=r"mesh.ply: damaged \(its checksum differs.*`mapreview process s "
                                                 r"v1` builds it again"):
            read()
    next(vdir.glob("perception/frames-*/frame-5.labels.png")).unlink()
    capsys.readouterr()
    assert main(["--workspace", str(ws), "process", "s", "v1"]) == 0
    err = capsys.readouterr().err
    assert "frame-5.labels.png: missing: stage perceive runs again" in err
    assert "s/v1 depth: running" not in err and "s/v1 fuse: running" in err  # fuse: its labels are newer
    assert load_map_view(Workspace(ws), "s", "v1").mesh is not None
    assert next(vdir.glob("perception/frames-*/frame-5.labels.png")).exists()
    assert _outcome(ws)["damaged"] == [] and _outcome(ws)["map"] == want["map"]
