"""Shared fixtures: the real data folder (skipped when absent) and small demo drives."""

from __future__ import annotations

import os
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path

import pytest

from data.demo_drive import DriveConfig, generate_site
from reconstruction.sfm import DETERMINISTIC_ENV

REPO = Path(__file__).resolve().parents[1]

# SfM in tests gives the same answer on every run (issue 25 item 7): pycolmap single-threaded and
# seeded, here and in the `mapreview` processes the tests start (they inherit the environment).
os.environ[DETERMINISTIC_ENV] = "1"


def shared_data_dir() -> Path:
    """``../shared/data`` next to the repository (override with $MAPREVIEW_SHARED_DATA)."""
    return Path(os.environ.get("MAPREVIEW_SHARED_DATA", REPO.parent / "shared" / "data"))


@pytest.fixture(scope="session")
def shared_data() -> Path:
    path = shared_data_dir()
    if not (path / "README.md").exists():
        pytest.skip(f"real data not found at {path} (set MAPREVIEW_SHARED_DATA to the shared/data folder)")
    return path


#: A small drive for fast tests: the demo's frame spacing, at a quarter of the pixels.
SMALL_DRIVE = DriveConfig(frames=48, width=320, height=240)


@pytest.fixture(scope="session")
def small_drive(tmp_path_factory) -> Path:
    """Both versions of the demo drive at 320x240, 48 frames each (read-only for tests)."""
    out = tmp_path_factory.mktemp("drive")
    generate_site(out, SMALL_DRIVE)
    return out


@dataclass(frozen=True)
class DemoRun:
    """A workspace made by ``mapreview demo --no-view`` as the README runs it (read-only: copy
    it to change it)."""

    workspace: Path
    stdout: str
    stderr: str


@pytest.fixture(scope="session")
def demo_run(tmp_path_factory) -> DemoRun:
    """The demo, run once for the whole session (about 6 minutes on 2 cores).

    ``$MAPREVIEW_TEST_DEMO_WORKSPACE`` names a finished demo workspace to use instead (for
    iterating on the viewer's tests; the demo's own test then fails on the missing output)."""
    given = os.environ.get("MAPREVIEW_TEST_DEMO_WORKSPACE")
    if given:
        return DemoRun(Path(given), "", "")
    ws = tmp_path_factory.mktemp("demo") / "ws"
    cmd = [sys.executable, "-m", "backend.cli", "--workspace", str(ws), "demo", "--no-view"]
    out = subprocess.run(cmd, capture_output=True, text=True, timeout=1500)
    assert out.returncode == 0, out.stderr
    return DemoRun(ws, out.stdout, out.stderr)
