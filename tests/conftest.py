"""Shared fixtures: the real data folder (skipped when absent) and small demo drives."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

from data.demo_drive import DriveConfig, generate_site

REPO = Path(__file__).resolve().parents[1]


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
