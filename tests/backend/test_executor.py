"""`--executor ray`: the same drives on a local Ray cluster give the local run's results."""

from __future__ import annotations

import hashlib
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from drives import link_first_frames  # tests/support/drives.py

from backend.cli import main
from backend.workers import Executor, current_executor
from backend.workspace import Workspace

FRAMES = 20


def _outcome(ws: Path) -> dict:
    """What the processed versions hold: poses, verdicts, maps, changes, and every depth and
    label image's bytes (by name)."""
    store = Workspace(ws).store()
    with store.reader() as con:
        got = {
            "frames": con.execute("SELECT v.name, idx, registered FROM frames JOIN versions v USING (version_id) "
                                  "ORDER BY ALL").fetchall(),
            "poses": np.array(con.execute("SELECT cam_from_world FROM frames WHERE registered ORDER BY version_id, idx")
                              .fetchall(), float).reshape(-1, 12),
            "verdicts": con.execute("SELECT version_id, frame_idx, module, verdict FROM detections ORDER BY ALL")
                        .fetchall(),
            "maps": con.execute("SELECT version_id, vertices, faces, labels FROM maps ORDER BY ALL").fetchall(),
            "changes": con.execute("SELECT kind, label FROM change_objects ORDER BY ALL").fetchall(),
        }
    # By version, stage and name (a folder's name has the run's id, which differs between runs).
    got["images"] = {(p.parts[-4], p.parts[-3], p.name): hashlib.sha256(p.read_bytes()).hexdigest()
                     for stage in ("depth", "perception") for p in Workspace(ws).root.glob(f"sites/s/*/{stage}/*/*.png")}
    return got


def _ray_processes() -> list[str]:
    out = subprocess.run(["ps", "-eo", "args"], capture_output=True, text=True).stdout.splitlines()
    return [line for line in out if "raylet" in line or "gcs_server" in line or "ray::" in line]


@pytest.mark.slow
def test_two_drives_on_a_local_ray_cluster_match_the_local_run(tmp_path, small_drive):
    pytest.importorskip("ray")
    before = _ray_processes()
    runs = {}
    for executor in ("local", "ray"):
        ws = tmp_path / executor
        for version in ("v1", "v2"):
            src = link_first_frames(small_drive, tmp_path / f"{executor}-{version}", FRAMES, version)
            assert main(["--workspace", str(ws), "ingest", "s", version, str(src), "--fps", "0"]) == 0
        # In a process of its own, as a user runs it: Ray's cluster ends with that process.
        cmd = [sys.executable, "-m", "backend.cli", "--workspace", str(ws), "process", "s", "v1", "v2",
               "--executor", executor, *(["--ray-cpus", "2"] if executor == "ray" else [])]
        t0 = time.perf_counter()
        out = subprocess.run(cmd, capture_output=True, text=True, timeout=300, cwd=Path(__file__).parents[2])
        print(f"\n{executor}: two drives processed in {time.perf_counter() - t0:.1f} s")
        assert out.returncode == 0, out.stderr
        assert "s/v2 compare: with v1:" in out.stdout, out.stdout
        runs[executor] = _outcome(ws)
    local, ray = runs["local"], runs["ray"]
    assert len(local["frames"]) == 2 * FRAMES and all(r[2] for r in local["frames"])
    assert ray["frames"] == local["frames"]
    assert np.abs(ray["poses"] - local["poses"]).max() < 1e-9
    assert ray["verdicts"] == local["verdicts"] and len(local["verdicts"]) > 2 * FRAMES
    assert ray["maps"] == local["maps"] and len(local["maps"]) == 2
    assert ray["changes"] == local["changes"]
    assert len(local["images"]) > 4 * FRAMES and ray["images"] == local["images"]
    assert _ray_processes() == before  # no Ray process outlives the command


def test_an_unreachable_ray_cluster_is_one_error_line(tmp_path, small_drive, capsys):
    pytest.importorskip("ray")
    ws = tmp_path / "ws"
    src = link_first_frames(small_drive, tmp_path / "src", FRAMES)
    assert main(["--workspace", str(ws), "ingest", "s", "v1", str(src), "--fps", "0"]) == 0
    assert main(["--workspace", str(ws), "process", "s", "v1", "--executor", "ray",
                 "--ray-address", "127.0.0.1:9"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: Ray: cannot start or join 127.0.0.1:9") and "Traceback" not in err
    assert current_executor() == Executor()  # the next command in this process runs here, not on Ray
    with Workspace(ws).store().reader() as con:  # told before any work
        assert con.execute("SELECT stage, status FROM runs ORDER BY run_id").fetchall() == [("ingest", "done")]


_STARVED_MAP = """
import time
import ray
from backend.workers import Executor, process_map, use_executor

use_executor(Executor("ray", cpus=2))

@ray.remote(num_cpus=1)
class Holder:  # another drive's actor, holding one of the two CPUs
    def ready(self):
        return True

holder = Holder.remote()
ray.get(holder.ready.remote())
t0 = time.perf_counter()
print(list(process_map(abs, [-3, -1, -4, -1, -5], progress=lambda d, n: print(f"{d}/{n}", end=" "))))
print(f"{time.perf_counter() - t0:.1f} s")
"""


@pytest.mark.slow
def test_a_map_finishes_on_the_actors_the_cluster_can_start(tmp_path):
    """Two drives' maps on a 2-CPU cluster each got one of their two actors; jobs handed to the
    actors that could not start waited for ever (the CI run of stop 35)."""
    pytest.importorskip("ray")
    out = subprocess.run([sys.executable, "-c", _STARVED_MAP], capture_output=True, text=True, timeout=120,
                         cwd=Path(__file__).parents[2])
    assert out.returncode == 0, out.stderr
    lines = out.stdout.splitlines()
    assert lines[0] == "1/5 2/5 3/5 4/5 5/5 [3, 1, 4, 1, 5]", out.stdout
    print(lines[-1])
