"""Short drives for the stage tests, cut from the small demo drive."""

from __future__ import annotations

import shutil
from pathlib import Path

from backend.cli import main


def ingest_first_frames(drive: Path, ws: Path, frames: int, *, site: str = "s", version: str = "v1") -> Path:
    """Copy the first ``frames`` colour frames of ``drive``'s v1 (and its intrinsics) into a folder
    beside ``ws``, ingest them as site/version into the workspace ``ws``; the folder's path."""
    src = ws.parent / f"drive-{frames}"
    src.mkdir(parents=True, exist_ok=True)
    for i in range(frames):
        shutil.copy(drive / "v1" / f"frame-{i:06d}.color.png", src / f"frame-{i:06d}.color.png")
    shutil.copy(drive / "v1" / "camera-intrinsics.txt", src)
    assert main(["--workspace", str(ws), "ingest", site, version, str(src), "--fps", "0", "--blur-ratio", "0"]) == 0
    return src


def link_first_frames(drive: Path, folder: Path, frames: int, version: str = "v1") -> Path:
    """A new folder ``folder`` of links to the first ``frames`` colour frames of ``drive``'s
    ``version`` and to its intrinsics (a short drive to ingest); its path."""
    folder.mkdir(parents=True)
    for name in sorted(p.name for p in (drive / version).glob("frame-*.color.png"))[:frames]:
        (folder / name).symlink_to(drive / version / name)
    (folder / "camera-intrinsics.txt").symlink_to(drive / version / "camera-intrinsics.txt")
    return folder
