"""The ``pose`` stage: SfM on a version's frames, aligned to metres and Z up, into the store.

Work files live in ``VERSION/colmap/`` (``database.db``, ``sparse/``, ``pycolmap.log``);
features and matches are reused when the stage is re-run with the same settings. Known
intrinsics come from the config or, when it has none, from ``camera-intrinsics.txt`` (3x3 K)
in the drive's source folder (7-Scenes, SUN3D and the demo drive have one).
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass, field, replace
from pathlib import Path

import duckdb
import numpy as np

from backend.errors import MapreviewError
from backend.stage import Stage, StageContext, config_dict
from backend.workers import current_executor, run_task
from reconstruction.align import AlignConfig
from reconstruction.posing import PosedDrive, pose_drive
from reconstruction.sfm import SfmConfig, SfmError, configure_logging, with_intrinsics

#: The tables this stage fills for a version (besides the pose columns of ``frames``).
POSE_TABLES = ("reconstructions", "sparse_points", "point_tracks")


@dataclass(frozen=True)
class PoseConfig:
    """Settings of the pose stage: SfM and alignment."""

    sfm: SfmConfig = field(default_factory=SfmConfig)
    align: AlignConfig = field(default_factory=AlignConfig)


def intrinsics_file(source: Path) -> Path | None:
    """``camera-intrinsics.txt`` beside the drive's frames, if there is one."""
    folder = source if source.is_dir() else source.parent
    path = folder / "camera-intrinsics.txt"
    return path if path.exists() else None


def read_intrinsics(path: Path) -> tuple[float, float, float, float]:
    """(fx, fy, cx, cy) from a 3x3 K text file, with a clear error when it is not one."""
    try:
        K = np.loadtxt(path)
    except ValueError as exc:
        raise MapreviewError(f"{path}: not a 3x3 intrinsics matrix: {exc}") from None
    if K.shape != (3, 3) or K[0, 0] <= 0 or K[1, 1] <= 0:
        raise MapreviewError(f"{path}: expected a 3x3 K with positive focal lengths, got shape {K.shape}")
    return float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2])


def _resolved(ctx: StageContext) -> PoseConfig:
    """The config with the drive's known intrinsics filled in (what the run records)."""
    cfg: PoseConfig = ctx.config
    if cfg.sfm.intrinsics is not None:
        return cfg
    with ctx.store.reader() as con:
        vid = ctx.store.require_version(con, ctx.site, ctx.version)
        source = con.execute("SELECT source FROM versions WHERE version_id = ?", [vid]).fetchone()[0]
    path = intrinsics_file(Path(source))
    if path is None:
        return cfg
    return replace(cfg, sfm=with_intrinsics(cfg.sfm, read_intrinsics(path)))


def is_done(ctx: StageContext) -> bool:
    with ctx.store.reader() as con:
        pose = ctx.store.last_run(con, ctx.site, ctx.version, "pose")
        ingest = ctx.store.last_run(con, ctx.site, ctx.version, "ingest")
    if pose is None or ingest is None or pose["run_id"] < ingest["run_id"]:
        return False
    return pose["config"] == config_dict(_resolved(ctx))


def run(ctx: StageContext) -> dict:
    cfg = _resolved(ctx)
    ctx.config = cfg
    store = ctx.store
    with store.reader() as con:
        vid = store.require_version(con, ctx.site, ctx.version)
        rows = con.execute("SELECT idx, image_path, timestamp_s FROM frames WHERE version_id = ? ORDER BY idx",
                           [vid]).fetchall()
    if not rows:
        raise MapreviewError(f"{ctx.site}/{ctx.version} has no frames; ingest a drive first")
    folders = {Path(r[1]).parent for r in rows}
    if len(folders) != 1:
        raise MapreviewError(f"{ctx.site}/{ctx.version}: frames span several folders {sorted(map(str, folders))}")
    image_dir = ctx.version_dir / folders.pop()
    names = [Path(r[1]).name for r in rows]
    work = ctx.version_dir / "colmap"
    configure_logging(work / "pycolmap.log.")
    t0 = time.perf_counter()
    bar = ctx.progress(len(names), "pose")
    state = {"step": None}

    def progress(step: str, done: int, total: int) -> None:
        if step != state["step"]:
            state["step"] = step
            bar.set_description(f"{ctx.site}/{ctx.version} pose: {step}")
        bar.n = min(done, total)
        bar.refresh()

    try:
        if current_executor().kind == "local":
            posed = pose_drive(image_dir, names, work, cfg.sfm, cfg.align, [r[2] for r in rows], progress)
        else:  # the whole drive as one task, on a node of the cluster
            bar.set_description(f"{ctx.site}/{ctx.version} pose: SfM on {current_executor().kind}")
            posed = run_task(_pose_task, image_dir, names, work, cfg, [r[2] for r in rows])
    except SfmError as exc:
        raise MapreviewError(f"{ctx.site}/{ctx.version}: {exc} (pycolmap log: {work}/pycolmap.log.*)") from None
    finally:
        bar.close()
    model, alignment, order, points = posed.model, posed.alignment, posed.registered, posed.points
    seconds = time.perf_counter() - t0
    if model.mapped_again is False:
        ctx.note(f"self-calibrated ({model.camera_model} {', '.join(f'{p:.4g}' for p in model.camera_params)}): "
                 f"mapping again from that calibration posed fewer frames, so the first mapping is kept; known "
                 f"intrinsics (camera-intrinsics.txt or --intrinsics) would help")
    for m in model.other_models:
        ctx.note(f"the mapper also built a separate model of {m['frames']} frames; kept the largest")
    for i, reason in model.unregistered.items():
        ctx.note(f"frame {i} ({names[i]}) not registered: {reason}")
    if posed.registered_again:
        ctx.note(f"{len(posed.registered_again)} frame(s) first posed off the drive's path were registered again: "
                 f"{_ranges(posed.registered_again)}")
    for warning in alignment.warnings():
        ctx.note(warning)
    per_frame = dict(zip(order, posed.cam_from_world))
    n_points = np.bincount(model.track_frame, minlength=len(names)) if len(model.track_frame) else np.zeros(len(names))
    track_length = np.bincount(model.track_point, minlength=len(points))

    def write(con: duckdb.DuckDBPyConnection, run_id: int) -> None:
        for table in POSE_TABLES:
            con.execute(f"DELETE FROM {table} WHERE version_id = ?", [vid])
        updates = []
        for i in range(len(names)):
            pose = per_frame.get(i)
            updates.append((pose is not None, model.unregistered.get(i),
                            pose.reshape(-1).tolist() if pose is not None else None, model.camera_model,
                            model.camera_params, model.frame_error.get(i), int(n_points[i]), vid, i))
        con.executemany("UPDATE frames SET registered = ?, unregistered_reason = ?, cam_from_world = ?, "
                        "camera_model = ?, camera_params = ?, reproj_error_px = ?, num_points = ? "
                        "WHERE version_id = ? AND idx = ?", updates)
        # duckdb scans these dicts of numpy columns by their variable names.
        pts = {  # noqa: F841 (read by duckdb)
            "version_id": np.full(len(points), vid, np.int32), "point_id": np.arange(len(points), dtype=np.int32),
            "x": points[:, 0], "y": points[:, 1], "z": points[:, 2],
            "r": model.colors[:, 0], "g": model.colors[:, 1], "b": model.colors[:, 2],
            "error_px": model.point_error, "track_length": track_length.astype(np.int32)}
        con.execute("INSERT INTO sparse_points SELECT * FROM pts")
        tracks = {  # noqa: F841 (read by duckdb)
            "version_id": np.full(len(model.track_point), vid, np.int32),
            "point_id": model.track_point.astype(np.int32), "frame_idx": model.track_frame.astype(np.int32),
            "u": model.track_uv[:, 0], "v": model.track_uv[:, 1]}
        con.execute("INSERT INTO point_tracks SELECT * FROM tracks")
        con.execute("INSERT INTO reconstructions VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?)",
                    [vid, run_id, model.camera_model, model.camera_params, model.width, model.height, len(names),
                     len(order), len(points), float(np.mean(model.point_error)) if len(points) else None,
                     alignment.world_from_sfm.reshape(-1).tolist(), json.dumps(alignment.to_dict()),
                     json.dumps(model.other_models)])

    summary = {"frames": len(names), "registered": len(order), "points": len(points),
               "other_models": model.other_models, "scale": alignment.scale, "scale_source": alignment.scale_source,
               "scale_uncertainty": alignment.scale_uncertainty, "up_source": alignment.up_source,
               "up_agreement_deg": alignment.up_agreement_deg, "lines_up_deg": alignment.lines_up_deg,
               "warnings": alignment.warnings(), "pairs": model.pairs,
               "registered_again": posed.registered_again, "mapped_again": model.mapped_again,
               "timings": model.timings | {"total_s": seconds}, "seconds_per_frame": seconds / len(names)}
    ctx.commit(write, summary)
    return summary


def _pose_task(image_dir: Path, names: list[str], work: Path, cfg: PoseConfig,
               timestamps: list[float | None]) -> PosedDrive:
    """:func:`pose_drive` in a worker of another executor, pycolmap's log in ``work`` as here."""
    configure_logging(work / "pycolmap.log.")
    return pose_drive(image_dir, names, work, cfg.sfm, cfg.align, timestamps)


def _ranges(frames: list[int]) -> str:
    """Sorted frame indices as runs: [0, 1, 2, 3, 7, 9, 10] -> "0-3, 7, 9-10"."""
    runs: list[list[int]] = []
    for i in frames:
        if runs and i == runs[-1][1] + 1:
            runs[-1][1] = i
        else:
            runs.append([i, i])
    return ", ".join(str(a) if a == b else f"{a}-{b}" for a, b in runs)


POSE = Stage("pose", PoseConfig, run, is_done)
