"""`mapreview bench`: every stage timed from scratch, with memory, threads, machine, packages."""

from __future__ import annotations

import json
import time

from backend.bench import run_bench
from backend.cli import main
from backend.workspace import Workspace
from data.demo_drive import DriveConfig, generate_site


def test_bench_times_every_stage_of_both_versions_with_their_workers_memory(tmp_path):
    # The demo's two versions, 12 frames each at the demo's spacing (a quarter of its path).
    generate_site(tmp_path / "drive", DriveConfig(frames=12, width=320, height=240, path_fraction=0.25))
    ws = Workspace(tmp_path / "ws")
    t0 = time.perf_counter()
    result = run_bench(ws, [("bench-demo", [("v1", tmp_path / "drive" / "v1"), ("v2", tmp_path / "drive" / "v2")])])
    wall = time.perf_counter() - t0
    (drive,) = result.drives
    assert list(drive.stages) == ["ingest", "pose", "depth", "perceive", "fuse", "compare"]
    assert drive.frames == 24 and all(b.frames == 24 for n, b in drive.stages.items() if n != "compare")
    assert drive.stages["compare"].frames == 12  # v2 against v1: per frame of v2
    pipeline = sum(b.seconds for n, b in drive.stages.items() if n != "compare")
    # The stages' spans in the store are the run: nearly all of the wall time, never more.
    assert 0.8 * wall < pipeline + drive.stages["compare"].seconds <= wall
    assert abs(drive.end_to_end_seconds_per_frame - pipeline / 24) < 1e-9
    # Depth runs in worker processes (about 200 MB each): their memory is counted with ours.
    assert drive.stages["depth"].peak_rss_mib > drive.stages["ingest"].peak_rss_mib + 150
    d = result.to_dict()
    assert {"machine", "threads", "stages", "end_to_end_seconds_per_frame", "packages"} <= set(d)
    assert d["stages"]["pose"]["seconds_per_frame"] == drive.stages["pose"].seconds_per_frame
    assert d["machine"]["cores"] >= 1 and d["threads"]["depth_workers"] >= 1 and d["packages"]["pycolmap"]
    assert d["threads"]["sfm"] == "1 (deterministic, seeded)"  # the suite runs SfM seeded (tests/conftest.py)
    # The store keeps what the bench made: both maps, and the comparison.
    with ws.store().reader() as con:
        assert con.execute("SELECT count(*) FROM maps").fetchone() == (2,)


def test_bench_command_writes_its_json(tmp_path, capsys, monkeypatch):
    import backend.bench as bench

    calls = []

    def fake(ws, drives):  # the command's part: the demo drive's versions, a sequence's frames
        calls.append(drives)
        return bench.BenchResult({"cpu": "x", "cores_usable": 2, "memory_gib": 1, "os": "y"}, {}, {}, [])

    monkeypatch.setattr(bench, "run_bench", fake)
    seq = tmp_path / "seq"
    seq.mkdir()
    for i in range(3):
        (seq / f"frame-{i:06d}.color.png").write_bytes(b"")
        (seq / f"frame-{i:06d}.pose.txt").write_text("1 0 0 0\n0 1 0 0\n0 0 1 0\n0 0 0 1\n")
    (seq / "camera-intrinsics.txt").write_text("500 0 320\n0 500 240\n0 0 1\n")
    out = tmp_path / "bench.json"
    assert main(["--workspace", str(tmp_path / "ws"), "bench", "--frames", "4", "--size", "64x48",
                 "--sequence", str(seq), "--limit", "2", "--json", str(out)]) == 0
    (drives,) = calls
    assert [site for site, _ in drives] == ["bench-demo", "bench-seq"]
    assert [v for v, _ in drives[0][1]] == ["v1", "v2"]
    images = drives[1][1][0][1]
    assert sorted(p.name for p in images.iterdir()) == ["camera-intrinsics.txt", "frame-000000.color.png",
                                                        "frame-000001.color.png"]
    assert json.loads(out.read_text())["machine"]["cpu"] == "x"
    assert "machine: x, 2 cores" in capsys.readouterr().out
