"""The ``depth`` stage: dense metric depth for every registered frame (after ``pose``).

Backends (:mod:`reconstruction.depth`): ``plane-sweep`` (default, weight-free): stereo against
the neighbouring posed frames, checked for consistency between neighbours, holes filled with
image segments' planes; ``depth-anything-v2``: the ONNX model's relative inverse depth fitted
(scale and shift, robustly) to the SfM points each frame saw.

Files: ``VERSION/depth/maps-XXXXXXXX/frame-N.depth.png`` (uint16 millimetres, 0 = unknown; a map
without metric scale uses the steps of :func:`depth_unit`, stored with it) and
``frame-N.conf.png`` (uint8, confidence × 255), at the stage's width (320 px by default), of the
frame's pinhole image (:mod:`reconstruction.lens`: a camera with lens distortion has its images
undistorted before stereo); the ``depth_maps`` table lists them with their intrinsics.
Resumable like ``perceive``: each frame's intermediate results go to ``VERSION/depth/cache-KEY/``
(KEY: the config and the pose run) as they are computed.
"""

from __future__ import annotations

import functools
import hashlib
import io
import json
import shutil
import time
import zipfile
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from pathlib import Path

import cv2
import duckdb
import numpy as np

from backend.artifacts import read_cached, write_atomic
from backend.errors import MapreviewError
from backend.stage import Stage, StageContext, config_dict, is_current, run_folder
from backend.workers import process_map
from reconstruction.depth import (
    StereoConfig,
    Track,
    consistency,
    depth_range,
    fill_planar,
    fit_to_points,
    plane_sweep,
    refine_depth,
    scale_intrinsics,
    select_neighbours,
)
from reconstruction.frames import FrameSourceError, decode_image
from reconstruction.lens import Lens, to_pinhole
from reconstruction.sfm import camera_matrix

DEPTH_DIR = "depth"
BACKENDS = ("plane-sweep", "depth-anything-v2")


@dataclass(frozen=True)
class DepthConfig:
    """Settings of the depth stage."""

    backend: str = "plane-sweep"  #: one of :data:`BACKENDS`
    stereo: StereoConfig = field(default_factory=StereoConfig)
    #: Depth Anything V2 model: a path or a name of :data:`perception.models.MODELS`.
    model: str = "depth-anything-v2-small"
    workers: int = 0  #: 0: one per core (at most 2)

    def __post_init__(self) -> None:
        if self.backend not in BACKENDS:
            raise MapreviewError(f"unknown depth backend {self.backend!r}; choose one of {', '.join(BACKENDS)}")


#: PNG steps of a metric depth map: millimetres.
METRIC_UNIT = 0.001


def depth_unit(metric: bool, median_depth: float) -> float:
    """Scene units per PNG step: millimetres for a metric map; else a 10 000th of the median
    depth (a map in SfM units has any scale; 16 bits then reach 6.5 median depths)."""
    return METRIC_UNIT if metric else float(median_depth) / 10000.0


def write_depth_png(path: Path, depth: np.ndarray, unit: float = METRIC_UNIT) -> None:
    """(H, W) float32 depth (NaN unknown) as uint16 steps of ``unit`` (0 unknown)."""
    steps = np.where(np.isfinite(depth), np.clip(np.round(depth / unit), 0, 65535), 0).astype(np.uint16)
    cv2.imwrite(str(path), steps)


def read_filled(depth_path: Path) -> np.ndarray | None:
    """(H, W) bool: the pixels of the depth map at ``depth_path`` that hole filling gave a depth
    (not stereo), from its ``.filled.png`` beside it; None where there is none (older runs)."""
    mask = cv2.imread(str(depth_path).replace(".depth.png", ".filled.png"), cv2.IMREAD_GRAYSCALE)
    return None if mask is None else mask > 127


def read_depth_png(path: Path, unit: float = METRIC_UNIT) -> np.ndarray:
    """(H, W) float32 depth in scene units (metres for metric maps), NaN unknown."""
    steps = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if steps is None or steps.dtype != np.uint16 or steps.ndim != 2:
        raise MapreviewError(f"{path}: not a uint16 depth PNG")
    return np.where(steps > 0, steps.astype(np.float32) * np.float32(unit), np.nan).astype(np.float32)


def _key(cfg: DepthConfig, pose_run: int) -> str:
    # "images": the maps are of the pinhole images (caches from before lenses were honoured differ)
    # "filled": each map has its mask of hole-filled pixels (frame-IDX.filled.png)
    text = json.dumps({"config": config_dict(cfg) | {"workers": None}, "pose_run": pose_run, "images": "pinhole",
                       "filled": True}, sort_keys=True)
    return hashlib.sha1(text.encode()).hexdigest()[:12]


def _to_grey(bgr: np.ndarray) -> np.ndarray:
    return cv2.cvtColor(bgr, cv2.COLOR_BGR2GRAY).astype(np.float32)


def _pinhole(path: str, lens: Lens | None) -> np.ndarray:
    """The frame's BGR image at its own size, as its pinhole image when a lens is given."""
    bgr = decode_image(Path(path))
    return bgr if lens is None else to_pinhole(bgr, lens)


def _grey(path: str, size: tuple[int, int], lens: Lens | None = None) -> tuple[np.ndarray, np.ndarray]:
    """(grey float32, RGB uint8) of the image (its pinhole image when a lens is given) at ``size`` (w, h)."""
    bgr = cv2.resize(_pinhole(path, lens), size, interpolation=cv2.INTER_AREA)
    return _to_grey(bgr), cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)


def _sweep_frame(job: dict) -> dict:
    """Pass 1: the frame's raw stereo depth and score, kept in the cache."""
    out = Path(job["cache"]) / f"raw-{job['idx']}.npz"
    if _readable_npz(out):
        return {"idx": job["idx"]}
    t0 = time.perf_counter()
    size = tuple(job["size"])
    cfg = StereoConfig(**job["stereo"])
    lens = Lens(*job["lens"])
    try:
        full = [_pinhole(p, lens) for p in [job["path"], *job["neighbour_paths"]]]
    except FrameSourceError as exc:
        return {"idx": job["idx"], "error": str(exc)}
    ref, *others = [_to_grey(cv2.resize(b, size, interpolation=cv2.INTER_AREA)) for b in full]
    K, pose, poses = np.asarray(job["K"]), np.asarray(job["pose"]), [np.asarray(p) for p in job["neighbour_poses"]]
    depth, score = plane_sweep(ref, K, pose, others, poses, job["near"], job["far"], cfg)
    (H, W), (w, h) = full[0].shape[:2], size
    fine = (min(W, cfg.refine_width), round(H * min(W, cfg.refine_width) / W))
    if cfg.refine and fine[0] > w:  # the images have more pixels than the sweep used
        greys = [_to_grey(b if fine[0] == W else cv2.resize(b, fine, interpolation=cv2.INTER_AREA)) for b in full]
        step = (1.0 / job["near"] - 1.0 / job["far"]) / max(cfg.planes - 1, 1)
        depth = refine_depth(depth, K, greys[0], scale_intrinsics(K, fine[0] / w, fine[1] / h), pose, greys[1:],
                             poses, step, cfg)
    raw = io.BytesIO()
    np.savez_compressed(raw, depth=depth, score=score, seconds=time.perf_counter() - t0)
    write_atomic(out, raw.getvalue())  # whole or not there: a killed run leaves no half-written entry
    return {"idx": job["idx"]}


def _readable_npz(path: Path) -> bool:
    """Whether a cached raw depth is there and whole (one left damaged is computed again)."""
    try:
        with np.load(path) as z:
            return all(k in z.files for k in ("depth", "score", "seconds"))
    except (OSError, ValueError, EOFError, zipfile.BadZipFile):
        return False


def _resumable(work: Callable[[dict], dict]) -> Callable[[dict], dict]:
    """A frame job whose finished result is kept as ``cache/frame-IDX.json``: a resumed run reads it
    instead of working again (an error is not kept: it is tried again)."""
    @functools.wraps(work)
    def run(job: dict) -> dict:
        done = Path(job["cache"]) / f"frame-{job['idx']}.json"
        kept = read_cached(done)
        if kept is not None:
            return kept
        result = work(job)
        if "error" not in result:
            write_atomic(done, json.dumps(result))
        return result

    return run


@_resumable
def _finish_frame(job: dict) -> dict:
    """Pass 2: consistency with the neighbours' raw depths, hole filling; the final PNGs."""
    cache, idx = Path(job["cache"]), job["idx"]
    t0 = time.perf_counter()
    cfg = StereoConfig(**job["stereo"])
    raw = np.load(cache / f"raw-{idx}.npz")
    depth, score = raw["depth"], raw["score"]
    others = [np.load(cache / f"raw-{j}.npz")["depth"] for j in job["check"]]
    agree, looked = consistency(depth, np.asarray(job["K"]), np.asarray(job["pose"]), others,
                                [np.asarray(p) for p in job["check_poses"]], cfg.agree_rel)
    keep = np.isfinite(depth) & (agree >= np.clip(looked, 1, cfg.min_agree))
    depth = np.where(keep, depth, np.nan).astype(np.float32)
    conf = np.where(keep, score * np.clip(agree / max(len(others), 1) + 0.5, 0, 1), 0).astype(np.float32)
    stereo_valid = float(keep.mean())
    if cfg.fill:
        _, rgb = _grey(job["path"], tuple(job["size"]), Lens(*job["lens"]))
        depth, conf = fill_planar(depth, conf, rgb, np.asarray(job["K"]), cfg, np.asarray(job["pose"]))
    result = _write(cache, idx, depth, conf, float(raw["seconds"]) + time.perf_counter() - t0, job["unit"],
                    filled=np.isfinite(depth) & ~keep)
    result["stereo_valid"] = stereo_valid
    return result


_model = None


def _load_model(model: str) -> None:
    global _model
    from perception.onnx_backends import DepthAnythingV2

    _model = DepthAnythingV2(model)


@_resumable
def _model_frame(job: dict) -> dict:
    """Depth Anything V2 on one frame, fitted to its SfM points."""
    cache, idx = Path(job["cache"]), job["idx"]
    t0 = time.perf_counter()
    try:
        _, rgb = _grey(job["path"], tuple(job["size"]))
    except FrameSourceError as exc:
        return {"idx": idx, "error": str(exc)}
    pred = _model.inverse_depth(rgb)
    uvz = np.asarray(job["points"], float).reshape(-1, 3)
    depth = fit_to_points(pred, uvz[:, :2], uvz[:, 2], inverse=True)  # in the camera's own pixels
    if depth is None:
        return {"idx": idx, "error": f"too few SfM points ({len(uvz)}) to scale the model's depth"}
    depth = to_pinhole(depth, Lens(*job["lens"]), cv2.INTER_NEAREST)
    conf = np.where(np.isfinite(depth), 0.5, 0).astype(np.float32)
    return _write(cache, idx, depth, conf, time.perf_counter() - t0, job["unit"])


def _write(cache: Path, idx: int, depth: np.ndarray, conf: np.ndarray, seconds: float, unit: float,
           filled: np.ndarray | None = None) -> dict:
    """A frame's depth, confidence and filled-pixel mask (``filled``: (H, W) bool, None: none) PNGs."""
    write_depth_png(cache / f"frame-{idx}.depth.png", depth, unit)
    cv2.imwrite(str(cache / f"frame-{idx}.conf.png"), np.round(np.clip(conf, 0, 1) * 255).astype(np.uint8))
    mask = np.zeros(depth.shape, bool) if filled is None else filled
    cv2.imwrite(str(cache / f"frame-{idx}.filled.png"), np.where(mask, 255, 0).astype(np.uint8))
    valid = np.isfinite(depth)
    return {"idx": idx, "valid": float(valid.mean()), "seconds": seconds,
            "median_m": float(np.median(depth[valid])) if valid.any() else None}


def is_done(ctx: StageContext) -> bool:
    with ctx.store.reader() as con:
        posed = ctx.store.last_run(con, ctx.site, ctx.version, "pose") is not None
    return posed and is_current(ctx, ("pose",))


def run(ctx: StageContext) -> dict:
    cfg: DepthConfig = ctx.config
    store = ctx.store
    with store.reader() as con:
        vid = store.require_version(con, ctx.site, ctx.version)
        pose_run = store.last_run(con, ctx.site, ctx.version, "pose")
        metric = store.is_metric(con, vid)
        rows = con.execute("SELECT idx, image_path, cam_from_world, camera_model, camera_params, width, height "
                           "FROM frames WHERE version_id = ? AND registered ORDER BY idx", [vid]).fetchall()
        seen = con.execute("SELECT t.frame_idx, t.u, t.v, p.x, p.y, p.z, t.point_id FROM point_tracks t JOIN sparse_points p "
                           "USING (version_id, point_id) WHERE t.version_id = ? ORDER BY t.frame_idx",
                           [vid]).fetchnumpy()
    if pose_run is None or not rows:
        raise MapreviewError(f"{ctx.site}/{ctx.version} has no registered frames; run the pose stage first")
    width, height = rows[0][5], rows[0][6]
    w = min(cfg.stereo.width, width)
    size = (w, round(height * w / width))
    sx, sy = size[0] / width, size[1] / height
    poses = {r[0]: np.asarray(r[2], float).reshape(3, 4) for r in rows}
    paths = {r[0]: str(ctx.version_dir / r[1]) for r in rows}
    K_full = {r[0]: camera_matrix(r[3], r[4]) for r in rows}
    lens = {r[0]: [r[3], list(r[4]), r[5], r[6]] for r in rows}

    # Per frame: its SfM points' pixels (at the depth size) and depths.
    points: dict[int, np.ndarray] = {}
    tracks: dict[int, Track] | None = {} if cfg.stereo.by_tracks else None  # neighbours by shared points
    for idx, T in poses.items():
        sel = slice(*np.searchsorted(seen["frame_idx"], [idx, idx + 1]))
        world = np.c_[seen["x"][sel], seen["y"][sel], seen["z"][sel]]
        z = world @ T[2, :3] + T[2, 3]
        points[idx] = np.c_[seen["u"][sel] * sx, seen["v"][sel] * sy, z]
        if tracks is not None:
            ids, first = np.unique(np.asarray(seen["point_id"][sel], np.int64), return_index=True)
            tracks[idx] = Track(ids, world[first])
    ranges = {i: depth_range(p[:, 2], cfg.stereo) for i, p in points.items()}
    known = [r for r in ranges.values() if r is not None]
    if not known:
        raise MapreviewError(f"{ctx.site}/{ctx.version}: no frame saw enough SfM points to bound its depth")
    fallback = (float(np.median([r[0] for r in known])), float(np.median([r[1] for r in known])))
    all_z = np.concatenate([p[:, 2] for p in points.values()])
    unit = depth_unit(metric, float(np.median(all_z[all_z > 0])))

    root = ctx.version_dir / DEPTH_DIR
    cache = root / f"cache-{_key(cfg, pose_run['run_id'])}"
    cache.mkdir(parents=True, exist_ok=True)
    stereo = config_dict(cfg.stereo)
    base = {idx: {"idx": idx, "path": paths[idx], "size": list(size), "cache": str(cache), "stereo": stereo, "unit": unit,
                  "lens": lens[idx], "K": scale_intrinsics(K_full[idx], sx, sy).tolist(), "pose": poses[idx].tolist()}
            for idx in poses}
    bar = ctx.progress(None, "depth")

    def tick(done: int, total: int) -> None:
        bar.total = total
        bar.update()

    failed: dict[int, str] = {}
    try:
        if cfg.backend == "plane-sweep":
            neighbours = {}
            checking = replace(cfg.stereo, neighbours=cfg.stereo.check_views)
            for idx in poses:
                near, far = ranges[idx] or fallback
                scene = float(np.median(points[idx][:, 2])) if ranges[idx] else 0.5 * (near + far)
                neighbours[idx] = select_neighbours(idx, poses, scene, cfg.stereo, tracks)
                # The frames whose raw depth checks this one's: its stereo neighbours, then the next best.
                more = select_neighbours(idx, poses, scene, checking, tracks)
                base[idx]["check"] = neighbours[idx] + [j for j in more if j not in neighbours[idx]]
                base[idx].update(near=near, far=far, neighbours=neighbours[idx],
                                 neighbour_paths=[paths[j] for j in neighbours[idx]],
                                 neighbour_poses=[poses[j].tolist() for j in neighbours[idx]])
            no_pair = [i for i, n in neighbours.items() if not n]
            for i in no_pair:
                failed[i] = "no neighbour frame with a usable baseline for stereo"
            jobs = [base[i] for i in poses if i not in failed]
            bar.set_description(f"{ctx.site}/{ctx.version} depth: stereo")
            for r in process_map(_sweep_frame, jobs, cfg.workers, tick):
                if "error" in r:
                    failed[r["idx"]] = r["error"]
            for job in jobs:  # consistency needs the checking frames' raw depths
                job["check"] = [j for j in job["check"] if j not in failed]
                job["check_poses"] = [poses[j].tolist() for j in job["check"]]
            jobs = [j for j in jobs if j["idx"] not in failed]
            bar.reset()
            bar.set_description(f"{ctx.site}/{ctx.version} depth: consistency")
            results = list(process_map(_finish_frame, jobs, cfg.workers, tick))
        else:
            jobs = [base[i] | {"points": points[i].tolist()} for i in poses]
            results = list(process_map(_model_frame, jobs, cfg.workers, tick, _load_model, (cfg.model,)))
    finally:
        bar.close()
    for r in results:
        if "error" in r:
            failed[r["idx"]] = r["error"]
    ok = {r["idx"]: r for r in results if "error" not in r}
    for i, err in sorted(failed.items()):
        ctx.note(f"frame {i}: no depth: {err}")
    if not ok:
        raise MapreviewError(f"{ctx.site}/{ctx.version}: no frame got a depth map (first: {failed[min(failed)]})")

    summary = {"frames": len(poses), "with_depth": len(ok), "failed": len(failed), "backend": cfg.backend, "unit": unit,
               "size": list(size), "valid_fraction": float(np.mean([r["valid"] for r in ok.values()])),
               "seconds_per_frame": float(np.mean([r["seconds"] for r in ok.values()]))}
    if cfg.backend == "plane-sweep":
        summary["stereo_valid_fraction"] = float(np.mean([r["stereo_valid"] for r in ok.values()]))
    with run_folder(root, "maps-") as folder:
        for i in ok:
            for kind in ("depth.png", "conf.png", "filled.png"):
                shutil.copy2(cache / f"frame-{i}.{kind}", folder / f"frame-{i}.{kind}")
        files = f"{DEPTH_DIR}/{folder.name}"

        def write(con: duckdb.DuckDBPyConnection, run_id: int) -> None:
            con.execute("DELETE FROM depth_maps WHERE version_id = ?", [vid])
            con.executemany("INSERT INTO depth_maps VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?)", [
                (vid, i, run_id, f"{files}/frame-{i}.depth.png", unit, f"{files}/frame-{i}.conf.png",
                 size[0], size[1], np.asarray(base[i]["K"]).ravel().tolist(), r["valid"], r["median_m"])
                for i, r in sorted(ok.items())])

        ctx.commit(write, summary, files=folder)
    return summary


DEPTH = Stage("depth", DepthConfig, run, is_done)
