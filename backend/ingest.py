"""The ``ingest`` stage: frames of a drive (video or image folder) into a version of a site.

Frames are written into a new folder ``frames-XXXXXXXX`` of the version, then the frame rows,
the version row and the run record are committed in one transaction, and only after that are
older frame folders removed. A failure or a kill at any point leaves the previous state of the
version intact (a leftover folder that no row points to is removed by the next ingest).
Re-running with the same source (same files, sizes and modification times) and settings does
nothing.
"""

from __future__ import annotations

import hashlib
import shutil
import uuid
from dataclasses import asdict, dataclass
from pathlib import Path

import cv2
import duckdb

from backend.depth import DEPTH_DIR
from backend.errors import MapreviewError
from backend.fuse import map_dirs
from backend.perceive import PERCEPTION_DIR
from backend.pose import POSE_TABLES
from backend.stage import Stage, StageContext, config_dict
from reconstruction.frames import (
    IMAGE_SUFFIXES,
    Candidate,
    FrameSourceError,
    Skipped,
    reject_blurred,
    reject_duplicates,
    scan_image_folder,
    scan_video,
    subsample_by_time,
    video_frame_count,
)

_FRAMES_PREFIX = "frames-"
#: Tables of results computed from a version's frames: replaced frames invalidate them.
DERIVED_TABLES = ("detections", "depth_maps", "maps", *POSE_TABLES)


@dataclass(frozen=True)
class IngestConfig:
    """Settings of the ingest stage."""

    #: The drive: a video file (any format OpenCV decodes) or a folder of images.
    source: str
    #: Target frame rate (frames per second of drive time) for videos and for image folders with a
    #: ``timestamps.txt``: the sharpest frame of each 1/fps window is kept. 0 keeps every frame.
    fps: float = 2.0
    #: Blur rejection: drop a frame whose sharpness is below this fraction of the median of its
    #: neighbours. 0 keeps all.
    blur_ratio: float = 0.35
    #: Keep at most this many frames (the first ones), None for all.
    max_frames: int | None = None


def source_kind(source: Path) -> str:
    """``images`` for a folder, ``video`` for a file; a clear error for anything else."""
    if not source.exists():
        raise MapreviewError(f"{source}: no such file or folder")
    if source.is_dir():
        return "images"
    if source.suffix.lower() in IMAGE_SUFFIXES:
        raise MapreviewError(f"{source}: a single image is not a drive; give the folder that holds the frames")
    return "video"  # any other file: OpenCV may decode it, and scan_video says clearly if not


def _source_files(source: Path) -> list[Path]:
    """The file itself, or a folder's files (not its subfolders) by name."""
    return [source] if source.is_file() else sorted(p for p in source.iterdir() if p.is_file())


def fingerprint(source: Path) -> str:
    """A hash of the names and sizes of the source's files and of 4 KiB at the start, middle and
    end of each: a copied or touched source (new modification times) is the same source, an
    edited or replaced file is not, and a video of gigabytes is not read whole."""
    h = hashlib.sha1()
    for p in _source_files(source):
        size = p.stat().st_size
        h.update(f"{p.name}\0{size}\n".encode())
        with p.open("rb") as f:
            for at in sorted({0, max(size // 2 - 2048, 0), max(size - 4096, 0)}):
                f.seek(at)
                h.update(f.read(4096))
    return h.hexdigest()


def _old_fingerprint(source: Path) -> str:
    """The fingerprint of versions ingested before 2026-12-16 (names, sizes, modification times)."""
    h = hashlib.sha1()
    for p in _source_files(source):
        st = p.stat()
        h.update(f"{p.name}\0{st.st_size}\0{st.st_mtime_ns}\n".encode())
    return h.hexdigest()


def _stored_frame_folders(con: duckdb.DuckDBPyConnection, vid: int | None) -> set[str]:
    if vid is None:
        return set()
    rows = con.execute("SELECT DISTINCT split_part(image_path, '/', 1) FROM frames WHERE version_id = ?",
                       [vid]).fetchall()
    return {r[0] for r in rows}


def _remove_unreferenced(version_dir: Path, keep: set[str]) -> None:
    """Delete frame folders of this version that no stored row points to."""
    if not version_dir.exists():
        return
    for p in version_dir.iterdir():
        if p.is_dir() and p.name.startswith(_FRAMES_PREFIX) and p.name not in keep:
            shutil.rmtree(p, ignore_errors=True)


def is_done(ctx: StageContext) -> bool:
    cfg: IngestConfig = ctx.config
    source = Path(cfg.source)
    with ctx.store.reader() as con:
        last = ctx.store.last_run(con, ctx.site, ctx.version, "ingest")
    if last is None or not source.exists():
        return False
    summary = last["summary"]
    same = summary.get("content_fingerprint") == fingerprint(source) if "content_fingerprint" in summary else \
        summary.get("fingerprint") == _old_fingerprint(source)
    return last["config"] == config_dict(cfg) and same


def run(ctx: StageContext) -> dict:
    cfg: IngestConfig = ctx.config
    source = Path(cfg.source)
    kind = source_kind(source)
    store = ctx.store
    with store.reader() as con:
        vid = store.version_id(con, ctx.site, ctx.version)
        n_old = con.execute("SELECT count(*) FROM frames WHERE version_id = ?", [vid]).fetchone()[0] if vid else 0
        old_source = con.execute("SELECT source FROM versions WHERE version_id = ?", [vid]).fetchone()[0] if vid else None
        referenced = _stored_frame_folders(con, vid)
    if n_old and not ctx.force:
        raise MapreviewError(
            f"{ctx.site}/{ctx.version} already holds {n_old} frames ingested from {old_source} with other files or "
            f"settings; pass --force to replace them (and everything computed from them)")
    version_dir = ctx.version_dir
    _remove_unreferenced(version_dir, referenced)  # leftovers of a killed ingest
    folder = f"{_FRAMES_PREFIX}{uuid.uuid4().hex[:8]}"
    staging = version_dir / folder
    staging.mkdir(parents=True)
    try:
        kept, skipped, extra = _extract(ctx, source, kind, staging)
        rows = [(i, c.time_s, f"{folder}/{_frame_file(i, c)}", c.name, c.width, c.height, c.sharpness)
                for i, c in enumerate(kept)]

        def write(con: duckdb.DuckDBPyConnection, run_id: int) -> None:
            vid = store.ensure_version(con, ctx.site, ctx.version, source=str(source), source_kind=kind)
            for table in DERIVED_TABLES:
                con.execute(f"DELETE FROM {table} WHERE version_id = ?", [vid])
            con.execute("DELETE FROM frames WHERE version_id = ?", [vid])
            con.executemany(
                "INSERT INTO frames (version_id, idx, timestamp_s, image_path, source_name, width, height, sharpness) "
                "VALUES (?, ?, ?, ?, ?, ?, ?, ?)", [(vid, *r) for r in rows])

        summary = {"frames": len(kept), "source_kind": kind, "content_fingerprint": fingerprint(source),
                   "skipped": [asdict(s) for s in skipped], "folder": folder, **extra}
        ctx.commit(write, summary, files=staging)
    except BaseException:
        shutil.rmtree(staging, ignore_errors=True)
        raise
    _remove_unreferenced(version_dir, {folder})
    # Depth, perception and map files belonged to the frames just replaced (their rows are gone).
    for derived in (version_dir / DEPTH_DIR, version_dir / PERCEPTION_DIR, *map_dirs(version_dir)):
        shutil.rmtree(derived, ignore_errors=True)
    return summary


def _frame_file(i: int, c: Candidate) -> str:
    suffix = c.path.suffix.lower() if c.path is not None else ".png"
    return f"{i:06d}{suffix}"


def _extract(ctx: StageContext, source: Path, kind: str, staging: Path) -> tuple[list[Candidate], list[Skipped], dict]:
    """Select the drive's frames and write them into ``staging`` as NNNNNN.ext."""
    cfg: IngestConfig = ctx.config
    try:
        if kind == "images":
            n_files = sum(1 for p in source.iterdir() if p.is_file())
            with ctx.progress(n_files, "reading images", unit="file") as bar:
                candidates, skipped = scan_image_folder(source, bar.update)
            candidates = subsample_by_time(candidates, cfg.fps)
            extra: dict = {}
        else:
            skipped = []
            candidates = []
            with ctx.progress(video_frame_count(source), "decoding video") as bar:
                for c in scan_video(source, cfg.fps, skipped, bar.update):
                    name = f"w{len(candidates):06d}.png"
                    if not cv2.imwrite(str(staging / name), c.pixels):
                        raise MapreviewError(f"{staging / name}: cannot write frame (disk full?)")
                    c.pixels, c.path = None, staging / name
                    candidates.append(c)
            extra = {"decoded_windows": len(candidates)}
    except FrameSourceError as exc:
        raise MapreviewError(str(exc)) from None
    candidates, duplicates = reject_duplicates(candidates)
    kept, blurred = reject_blurred(candidates, cfg.blur_ratio)
    if cfg.max_frames is not None:
        kept = kept[: cfg.max_frames]
    skipped += duplicates + blurred
    if not kept:
        raise MapreviewError(f"{source}: no frames left after blur rejection (blur_ratio={cfg.blur_ratio})")
    with ctx.progress(len(kept), "copying frames") as bar:
        for i, c in enumerate(kept):
            target = staging / _frame_file(i, c)
            if kind == "images":
                shutil.copyfile(c.path, target)
            else:
                c.path.rename(target)
            bar.update(1)
    for leftover in staging.glob("w*.png"):
        leftover.unlink()
    for s in skipped:
        if kind == "video" and s.name == source.name:  # of the video itself (no frame rate, ends early)
            ctx.note(f"{source.name}: {s.reason}")
        else:
            ctx.note(f"{source.name if kind == 'video' else source}: skipped {s.name}: {s.reason}")
    return kept, skipped, extra


INGEST = Stage("ingest", IngestConfig, run, is_done)
