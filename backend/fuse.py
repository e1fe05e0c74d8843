"""The ``fuse`` stage: a version's depth maps, colours and perception labels into its map.

Writes ``VERSION/map-XXXXXXXX/`` (a new folder per run, the old one removed after the commit):
``mesh.ply`` and ``points.ply`` (:mod:`backend.plyio`: colour, normal, ``label`` and
``confidence`` per vertex; the cloud is the mesh's vertices, row for row) and ``seen.npz``
(which frames saw each vertex / point, CSR: ``frames[ptr[i]:ptr[i + 1]]``), and one ``maps`` row.
Labels: perception's label maps (``perceive``) vote, weighted by the depth's confidence, and
the map's geometry decides walls, ceiling and what stands on the floor
(:func:`reconstruction.fusion.refine_labels`).
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass, field, replace
from pathlib import Path

import cv2
import duckdb
import numpy as np

from backend.depth import read_depth_png, read_filled
from backend.errors import MapreviewError
from backend.plyio import write_ply
from backend.stage import Stage, StageContext, is_current, run_folder
from perception.labels import Label
from reconstruction.align import Alignment
from reconstruction.frames import FrameSourceError, decode_image
from reconstruction.fusion import (
    FusionConfig,
    FusionFrame,
    StructureConfig,
    fuse_labels,
    in_units,
    integrate,
    refine_labels,
    voxel_size,
)
from reconstruction.lens import Lens, to_pinhole

MAP_PREFIX = "map-"


@dataclass(frozen=True)
class FuseConfig:
    """Settings of the fuse stage."""

    fusion: FusionConfig = field(default_factory=FusionConfig)
    structure: StructureConfig = field(default_factory=StructureConfig)


#: An unscaled map (a hand-held camera's) measures its structure rules against a nominal camera
#: height over the floor, or without a floor a nominal median depth: rough, but of the right
#: order, where the rules' metre lengths in SfM units would mean nothing.
NOMINAL_CAMERA_HEIGHT_M = 1.4
NOMINAL_MEDIAN_DEPTH_M = 2.5
_NOMINAL = (f"the cameras' median height over the floor as {NOMINAL_CAMERA_HEIGHT_M} m, or without a floor their "
            f"median depth as {NOMINAL_MEDIAN_DEPTH_M} m")


def _nominal_units_per_m(alignment: Alignment | None, median_depth: float) -> float:
    """Map units per nominal metre of an unscaled map (see :data:`NOMINAL_CAMERA_HEIGHT_M`)."""
    if alignment is not None and alignment.camera_height_sfm:
        return alignment.camera_height_sfm * alignment.scale / NOMINAL_CAMERA_HEIGHT_M
    return median_depth / NOMINAL_MEDIAN_DEPTH_M


def map_dirs(version_dir: Path) -> list[Path]:
    """The version's map folders (one after a clean run)."""
    return sorted(version_dir.glob(f"{MAP_PREFIX}*")) if version_dir.exists() else []


def load_frames(ctx_dir: Path, rows: list[tuple], with_labels: bool) -> tuple[list[FusionFrame], list[str]]:
    """FusionFrames of the stored depth maps, the images and labels resampled to the depth maps'
    pinhole images (:mod:`reconstruction.lens`); problems (unreadable files) as notes.

    Args:
        rows: per frame (idx, image path, cam_from_world, depth path, depth unit, confidence path,
            depth width, depth height, depth K, labels path or None, camera model, camera params,
            image width, image height).
    """
    frames, notes = [], []
    for idx, image_path, pose, depth_path, unit, conf_path, w, h, K, labels_path, *camera in rows:
        lens = Lens(*camera)
        try:
            depth = read_depth_png(ctx_dir / depth_path, unit)
            color = cv2.cvtColor(cv2.resize(to_pinhole(decode_image(ctx_dir / image_path), lens), (w, h),
                                            interpolation=cv2.INTER_AREA), cv2.COLOR_BGR2RGB)
        except (MapreviewError, FrameSourceError) as exc:
            notes.append(f"frame {idx} left out of the map: {exc}")
            continue
        conf = cv2.imread(str(ctx_dir / conf_path), cv2.IMREAD_UNCHANGED)
        conf = conf.astype(np.float32) / 255.0 if conf is not None and conf.shape == depth.shape else None
        labels = None
        if with_labels and labels_path:
            lab = cv2.imread(str(ctx_dir / labels_path), cv2.IMREAD_UNCHANGED)
            if lab is not None and lab.ndim == 2:
                labels = cv2.resize(to_pinhole(lab, lens, cv2.INTER_NEAREST), (w, h), interpolation=cv2.INTER_NEAREST)
        filled = read_filled(ctx_dir / depth_path)
        frames.append(FusionFrame(idx, depth, color, np.asarray(K, float).reshape(3, 3),
                                  np.asarray(pose, float).reshape(3, 4), labels, conf,
                                  filled if filled is not None and filled.shape == depth.shape else None))
    return frames, notes


def is_done(ctx: StageContext) -> bool:
    return is_current(ctx, ("depth", "perceive"))


def run(ctx: StageContext) -> dict:
    cfg: FuseConfig = ctx.config
    store = ctx.store
    with store.reader() as con:
        vid = store.require_version(con, ctx.site, ctx.version)
        alignment = store.alignment(con, vid)
        metric = alignment is not None and alignment.metric
        rows = con.execute(
            "SELECT f.idx, f.image_path, f.cam_from_world, d.depth_path, d.depth_unit, d.confidence_path, d.width, "
            "d.height, d.K, det.artifact, f.camera_model, f.camera_params, f.width, f.height "
            "FROM frames f JOIN depth_maps d ON d.version_id = f.version_id AND d.frame_idx = f.idx "
            "LEFT JOIN detections det ON det.version_id = f.version_id AND det.frame_idx = f.idx "
            "AND det.module = 'floor' WHERE f.version_id = ? AND f.registered ORDER BY f.idx", [vid]).fetchall()
    if not rows:
        raise MapreviewError(f"{ctx.site}/{ctx.version} has no depth maps; run the depth stage first")
    frames, notes = load_frames(ctx.version_dir, rows, with_labels=True)
    for n in notes:
        ctx.note(n)
    if not frames:
        raise MapreviewError(f"{ctx.site}/{ctx.version}: no depth map could be read")
    labelled = sum(f.labels is not None for f in frames)
    if labelled < len(frames):
        ctx.note(f"{len(frames) - labelled} of {len(frames)} frames have no perception labels (run perceive)")
    median = float(np.nanmedian(np.concatenate([f.depth[np.isfinite(f.depth)] for f in frames])))
    fusion, structure, units_per_m = cfg.fusion, cfg.structure, None
    if not metric:  # depths in SfM units: the depth limit follows the scene's own scale, no metre bounds
        fusion = replace(fusion, depth_max_m=fusion.depth_max_median * median, min_voxel_m=0.0,
                         max_voxel_m=float("inf"))
        units_per_m = _nominal_units_per_m(alignment, median)
        structure = in_units(structure, units_per_m)
        ctx.note(f"the map is unscaled: its floor, wall and ceiling rules take {units_per_m:.3g} map units for a "
                 f"metre ({_NOMINAL})")
    voxel = voxel_size(median, fusion)
    bar = ctx.progress(2, "fuse")
    try:
        bar.set_description(f"{ctx.site}/{ctx.version} fuse: TSDF")
        try:
            fused = integrate(frames, voxel, fusion)
        except ValueError as exc:
            raise MapreviewError(f"{ctx.site}/{ctx.version}: {exc}") from None
        bar.update()
        bar.set_description(f"{ctx.site}/{ctx.version} fuse: labels")
        t0 = time.perf_counter()
        labels = refine_labels(fused.vertices, fused.vertex_normals, fuse_labels(fused.vertices, frames, fusion),
                               structure)
        bar.update()
        label_seconds = time.perf_counter() - t0
    finally:
        bar.close()

    counts = {Label(int(k)).name.lower(): int(v) for k, v in zip(*np.unique(labels.labels, return_counts=True))}
    n = len(frames)
    summary = {"frames": n, "voxel_m": voxel, "trunc_m": fused.trunc_m, "median_depth_m": median, "metric": metric,
               "structure_units_per_m": units_per_m,
               "depth_max_m": fusion.depth_max_m,
               "vertices": len(fused.vertices), "faces": len(fused.faces), "points": len(fused.vertices),
               "labels": counts, "ms_per_frame_integrate": 1000 * fused.seconds["integrate"] / n,
               "seconds_extract": fused.seconds["extract"], "seconds_labels": label_seconds,
               "labelled_frames": labelled}
    with run_folder(ctx.version_dir, MAP_PREFIX, stale=lambda p: p.name.startswith(MAP_PREFIX)) as out:
        attributes = (fused.vertices, fused.vertex_colors, fused.vertex_normals, labels.labels, labels.confidence)
        write_ply(out / "mesh.ply", *attributes, fused.faces)
        write_ply(out / "points.ply", *attributes)
        np.savez_compressed(out / "seen.npz", ptr=labels.frame_ptr, frames=labels.frame_idx)
        folder = out.name

        def write(con: duckdb.DuckDBPyConnection, run_id: int) -> None:
            con.execute("DELETE FROM maps WHERE version_id = ?", [vid])
            con.execute("INSERT INTO maps VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?)",
                        [vid, run_id, voxel, fused.trunc_m, n, len(fused.vertices), len(fused.faces),
                         len(fused.vertices), f"{folder}/mesh.ply", f"{folder}/points.ply", f"{folder}/seen.npz",
                         json.dumps(counts), json.dumps(summary)])

        ctx.commit(write, summary, files=out)
    return summary


FUSE = Stage("fuse", FuseConfig, run, is_done)
