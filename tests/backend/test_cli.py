"""The demo, process and status commands end to end, as a user runs them."""

from __future__ import annotations

import json
import subprocess
import sys

from backend.cli import main


def test_demo_builds_two_versions_and_status_lists_them(tmp_path):
    ws = tmp_path / "ws"
    # The installed console script, as the README runs it (small size to keep the test short).
    cmd = [sys.executable, "-m", "backend.cli", "--workspace", str(ws), "demo", "--no-view",
           "--frames", "8", "--size", "160x120"]
    out = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr
    assert "v1" in out.stdout and "v2" in out.stdout and "stages done: ingest" in out.stdout
    for v in ("v1", "v2"):
        assert (ws / "sources" / "demo" / v / "drive.json").exists()
    # Running it again re-renders nothing and re-ingests nothing.
    again = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    assert again.returncode == 0 and "rendering" not in again.stderr

    assert main(["--workspace", str(ws), "status", "--json", str(tmp_path / "status.json")]) == 0
    status = json.loads((tmp_path / "status.json").read_text())
    (site,) = status["sites"]
    assert site["name"] == "demo"
    assert [v["name"] for v in site["versions"]] == ["v1", "v2"]
    for v in site["versions"]:
        assert {"name", "frames", "registered", "stages_done"} <= set(v)
        assert v["frames"] == 8 and v["registered"] == 0 and v["stages_done"] == ["ingest"]
    store_runs = subprocess.run([sys.executable, "-c", (
        "import duckdb,sys; c=duckdb.connect(sys.argv[1], read_only=True);"
        "print(c.execute(\"SELECT count(*) FROM runs WHERE stage='ingest' AND status='done'\").fetchone()[0])"),
        str(ws / "maps.duckdb")], capture_output=True, text=True)
    assert store_runs.stdout.strip() == "2"


def test_process_skips_what_is_done_and_records_config(tmp_path, capsys, small_drive):
    ws = tmp_path / "ws"
    assert main(["--workspace", str(ws), "ingest", "demo", "v1", str(small_drive / "v1"), "--fps", "0"]) == 0
    assert main(["--workspace", str(ws), "process", "demo", "v1"]) == 0
    assert "ingest: already done" in capsys.readouterr().out
    from backend.workspace import Workspace

    store = Workspace(ws).store()
    with store.reader() as con:
        run = store.last_run(con, "demo", "v1", "ingest")
    assert run["config"]["fps"] == 0.0 and run["config"]["source"] == str(small_drive / "v1")
    assert run["packages"]["duckdb"] and run["packages"]["python"]
    assert run["summary"]["frames"] == 48 and run["ended_at"] >= run["started_at"]


def test_process_of_an_unknown_version_names_what_exists(tmp_path, capsys):
    assert main(["--workspace", str(tmp_path / "ws"), "process", "lobby", "v9"]) == 2
    assert "no version lobby/v9" in capsys.readouterr().err
