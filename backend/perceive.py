"""The ``perceive`` stage: the paper's perception on every frame of a version, into the store.

Per frame, the store gets one ``detections`` row per module (floor, vp, gap, dispersion, depth,
fused) with its verdict, feature and every intermediate value, and two files in
``VERSION/perception/frames-XXXXXXXX/`` (a new folder per run, the old one removed after the
commit): ``frame-N.labels.png`` (the label map, :class:`perception.labels.Label`
values, at the analysis size) and ``frame-N.overlay.jpg`` (what the viewer's inspector shows).

Inside a posed drive the geometry replaces guesses: each registered frame's horizon comes from
its pose (the world is Z up after the pose stage), its focal length from the intrinsics, its
camera height from its height above the floor (z = 0) when the scale is metric, floor
evidence from a posed neighbour frame warped onto it by the floor's homography and, where the
depth stage's metric depth is known, from that depth against the floor plane's
(:mod:`reconstruction.floor_homography`; on the demo drive they lift floor F1 from 0.50 to 0.80
and then to 0.98), each pixel's 3D point (from that depth and the pose), which decides the depth
module (what stands in the path, walls excepted), and the SfM points it saw, which decide it
where the depth stage gave no depth.

Resumable: each frame's result is kept in ``VERSION/perception/cache-KEY/`` (KEY: the config)
as it is computed, so a killed run continues where it stopped; the store is written once, with
the run record, at the end. Frames are perceived by ``workers`` processes (default: 2;
:mod:`backend.perception_pool`).
"""

from __future__ import annotations

import hashlib
import json
import shutil
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import duckdb
import numpy as np

from backend.artifacts import read_cached, write_atomic
from backend.depth import read_depth_png
from backend.errors import MapreviewError
from backend.perception_pool import perceiver, perception_map
from backend.stage import Stage, StageContext, config_dict, is_current, run_folder
from perception.depth import SceneHint
from perception.image import PerceptionError
from perception.overlay import draw_overlay
from perception.pipeline import PerceptionConfig
from reconstruction.floor_homography import (
    floor_depth_evidence,
    floor_evidence,
    floor_frame_points,
    floor_homography,
)
from reconstruction.frames import FrameSourceError, decode_image
from reconstruction.lens import Lens, to_camera
from reconstruction.sfm import camera_matrix

#: The version's folder of this stage's files (and its cache).
PERCEPTION_DIR = "perception"


@dataclass(frozen=True)
class PerceiveConfig:
    """Settings of the perceive stage."""

    perception: PerceptionConfig = field(default_factory=PerceptionConfig)
    #: Use the drive's poses for horizon, focal length and camera height (registered frames).
    use_poses: bool = True
    #: Worker processes (0: one per core, at most 2).
    workers: int = 0


def horizon_row(cam_from_world: np.ndarray, fy: float, cy: float) -> float | None:
    """Row (pixels) of the horizon of a camera in a Z-up world: where the horizontal direction
    straight ahead of it projects. None when the camera looks (almost) straight up or down."""
    R = cam_from_world[:3, :3]
    ahead = R.T @ np.array([0.0, 0.0, 1.0])
    ahead[2] = 0.0
    n = np.linalg.norm(ahead)
    if n < 0.05:
        return None
    c = R @ (ahead / n)
    return float(fy * c[1] / c[2] + cy) if c[2] > 1e-6 else None


def _drive_geometry(idx: int, poses: dict[int, np.ndarray], model: str, params: list[float], seen: dict,
                    metric: bool, image_of: dict[int, Path]) -> dict:
    """What the drive knows of frame ``idx`` (registered): the perception hint (horizon, focal
    length, camera height, the SfM points it saw) and the neighbour frame for floor evidence.

    Args:
        seen: every observation of the version (columns frame_idx, u, v, x, y, z), ordered by frame.
    """
    K = camera_matrix(model, params)
    fy, cy = K[1, 1], K[1, 2]
    T = poses[idx]
    hint: dict = {"horizon_v": horizon_row(T, fy, cy), "focal_px": float(fy)}
    centre_z = float(-(T[:, :3].T @ T[:, 3])[2])  # the camera's height above the floor (z = 0)
    if metric and centre_z > 0.02:
        hint["camera_height_m"] = centre_z
    # ``seen`` is ordered by frame: this frame's observations are one slice of it.
    sel = slice(*np.searchsorted(seen["frame_idx"], [idx, idx + 1]))
    if sel.stop > sel.start and centre_z > 0:
        # The points this frame saw: pixel, depth and height above the floor, in camera heights.
        world = np.c_[seen["x"][sel], seen["y"][sel], seen["z"][sel]]
        depth = (world @ T[2, :3] + T[2, 3]) / centre_z
        hint["points"] = np.c_[seen["u"][sel], seen["v"][sel], depth, world[:, 2] / centre_z]
    out: dict = {"hint": hint, "K": K.tolist(), "pose": T.tolist()}
    nb = _floor_neighbour(idx, poses, centre_z)
    if nb is not None:
        out["neighbour"] = {"path": str(image_of[nb]), "pose": poses[nb].tolist()}
    return out


def _floor_neighbour(idx: int, poses: dict[int, np.ndarray], height: float) -> int | None:
    """The posed frame to check frame ``idx``'s floor against: the previous one (it saw the
    floor this one sees, from farther back), else the next, whose camera moved between 0.1 and
    3 camera heights (too little motion: everything lines up; too much: too little overlap)."""
    if idx not in poses or height <= 0:
        return None
    centre = -(poses[idx][:, :3].T @ poses[idx][:, 3])
    for j in (idx - 1, idx + 1, idx - 2, idx + 2):
        if j in poses:
            step = float(np.linalg.norm(-(poses[j][:, :3].T @ poses[j][:, 3]) - centre))
            if 0.1 * height <= step <= 3 * height:
                return j
    return None


def _key(cfg: PerceiveConfig, depth_run: int | None) -> str:
    text = json.dumps({"perception": config_dict(cfg.perception), "depth_run": depth_run}, sort_keys=True)
    return hashlib.sha1(text.encode()).hexdigest()[:12]


def is_done(ctx: StageContext) -> bool:
    return is_current(ctx, ("ingest", "pose", "depth"))


def _perceive_frame(job: dict) -> dict:
    """Perceive one frame, write its files, and return its detections (JSON types)."""
    path, out_dir, idx = Path(job["path"]), Path(job["out_dir"]), job["idx"]
    cached = out_dir / f"frame-{idx}.json"
    kept = read_cached(cached)
    if kept is not None:
        return kept
    try:
        img = decode_image(path)
    except FrameSourceError as exc:
        result = {"idx": idx, "error": str(exc)}
    else:
        rgb = cv2.cvtColor(img, cv2.COLOR_BGR2RGB)
        hint = SceneHint(**job["hint"])
        depth = None  # the drive's depth map, of the frame's pinhole image
        if job.get("depth_path"):
            try:
                depth = read_depth_png(Path(job["depth_path"]), job["depth_unit"])
            except MapreviewError:
                pass  # the drive's depth is a help, not a need: the backend's depth stands in
            else:
                lens = Lens(*job["lens"])
                hint.depth_m = to_camera(depth, lens)
        nb = job.get("neighbour")
        other = cv2.imread(nb["path"], cv2.IMREAD_GRAYSCALE) if nb else None  # evidence only: may fail
        if other is not None and other.shape == img.shape[:2]:
            K = np.asarray(job["K"], float)
            H = floor_homography(K, np.asarray(job["pose"], float), K, np.asarray(nb["pose"], float))
            if H is not None:
                hint.floor_evidence = floor_evidence(cv2.cvtColor(img, cv2.COLOR_BGR2GRAY), other, H, hint.horizon_v)
        if depth is not None:  # metric depth: the floor plane's depth says more, where it is known
            geometric = floor_depth_evidence(depth, np.asarray(job["depth_K"], float).reshape(3, 3),
                                             np.asarray(job["pose"], float))
            geometric = np.nan_to_num(to_camera(geometric, lens), nan=0.0)  # 0: no evidence
            geometric = cv2.resize(geometric, (img.shape[1], img.shape[0]), interpolation=cv2.INTER_NEAREST)
            hint.floor_evidence = geometric if hint.floor_evidence is None else \
                np.where(geometric != 0, geometric, hint.floor_evidence)
            points = floor_frame_points(depth, np.asarray(job["depth_K"], float).reshape(3, 3),
                                        np.asarray(job["pose"], float))
            hint.floor_points = to_camera(points, lens)
        try:
            p = perceiver()(rgb, hint, what=str(path))
        except PerceptionError as exc:
            result = {"idx": idx, "error": str(exc)}
        else:
            cv2.imwrite(str(out_dir / f"frame-{idx}.labels.png"), p.labels)
            overlay = cv2.cvtColor(draw_overlay(rgb, p), cv2.COLOR_RGB2BGR)
            cv2.imwrite(str(out_dir / f"frame-{idx}.overlay.jpg"), overlay, [cv2.IMWRITE_JPEG_QUALITY, 88])
            result = {"idx": idx, **detections(p)}
    if "error" not in result:  # an error is not kept: a resumed run tries the frame again (as depth does)
        write_atomic(cached, json.dumps(result))
    return result


def _pt(p) -> list[float] | None:
    return None if p is None else [float(p[0]), float(p[1])]


def _likelihood(p) -> dict | None:
    """The floor likelihood's mean on the floor mask and on the rest below the horizon (how well
    the image's own floor and not-floor told each other apart), or None when not learnt."""
    like = p.floor.likelihood
    if like is None:
        return None
    below = np.arange(like.shape[0])[:, None] >= p.horizon_v
    rest = below & ~p.floor.mask
    return {"floor": float(like[p.floor.mask].mean()) if p.floor.mask.any() else None,
            "rest": float(like[rest].mean()) if rest.any() else None}


def detections(p) -> dict:
    """One frame's :class:`perception.pipeline.Perception` as module -> (verdict, feature, values)."""
    v = p.verdicts
    oc = p.floor
    return {"analysis_shape": list(p.shape), "scale": p.scale, "timings": p.timings, "modules": {
        "floor": (None, float(oc.mask.mean()), {"roi": list(oc.roi), "seeds": len(oc.seeds),
                                                  "merged": len(oc.merged), "likelihood": _likelihood(p)}),
        "vp": (None, None, {"edge": _pt(p.edge_vp), "depth": _pt(p.depth_vp), "fused": _pt(p.fused_vp),
                            "region": p.vp_region, "pyramid": p.pyramid_vps.tolist(), "horizon_v": p.horizon_v,
                            "horizon_source": p.horizon_source}),
        "gap": (v.gap, v.gap_x, {} if v.gap_threshold is None else {"threshold": v.gap_threshold}),
        "dispersion": (v.dispersion, v.dispersion_x, {}),
        "depth": (v.depth, None, {"candidates": v.candidates, "median_depth": v.median_depth, "rule": v.depth_rule,
                                  "obstacles": v.obstacles, "depth_source": p.depth.source,
                                  "metric": p.depth.metric}),
        "fused": (v.fused, None, {"modules": [v.gap, v.dispersion, v.depth]}),
    }}


def run(ctx: StageContext) -> dict:
    cfg: PerceiveConfig = ctx.config
    store = ctx.store
    with store.reader() as con:
        vid = store.require_version(con, ctx.site, ctx.version)
        rows = con.execute("SELECT idx, image_path, registered, cam_from_world, camera_model, camera_params, "
                           "width, height FROM frames WHERE version_id = ? ORDER BY idx", [vid]).fetchall()
        metric = store.is_metric(con, vid)
        depth_run = ctx.store.last_run(con, ctx.site, ctx.version, "depth")
        depth_of = {i: (p, u, k) for i, p, u, k in con.execute(
            "SELECT frame_idx, depth_path, depth_unit, K FROM depth_maps WHERE version_id = ?", [vid]).fetchall()
        } if cfg.use_poses else {}
        seen = con.execute("SELECT t.frame_idx, t.u, t.v, p.x, p.y, p.z FROM point_tracks t JOIN sparse_points p "
                           "USING (version_id, point_id) WHERE t.version_id = ? ORDER BY t.frame_idx",
                           [vid]).fetchnumpy()
    if not rows:
        raise MapreviewError(f"{ctx.site}/{ctx.version} has no frames; ingest a drive first")
    out_root = ctx.version_dir / PERCEPTION_DIR
    out_dir = out_root / f"cache-{_key(cfg, depth_run['run_id'] if depth_run and depth_of else None)}"
    out_dir.mkdir(parents=True, exist_ok=True)
    poses = {idx: np.asarray(pose, float).reshape(3, 4) for idx, _, reg, pose, *_ in rows if reg and pose}
    image_of = {idx: ctx.version_dir / image_path for idx, image_path, *_ in rows}
    jobs = []
    for idx, image_path, registered, pose, model, params, width, height in rows:
        job = {"idx": idx, "path": str(ctx.version_dir / image_path), "out_dir": str(out_dir), "hint": {}}
        if cfg.use_poses and registered and pose is not None and params:
            job.update(_drive_geometry(idx, poses, model, params, seen, metric, image_of))
            if idx in depth_of and metric:
                job["depth_path"] = str(ctx.version_dir / depth_of[idx][0])
                job["depth_unit"], job["depth_K"] = depth_of[idx][1], list(depth_of[idx][2])
                job["lens"] = [model, list(params), width, height]
        jobs.append(job)
    results: dict[int, dict] = {}
    bar = ctx.progress(len(jobs), "perceive")
    try:
        for r in perception_map(_perceive_frame, jobs, cfg.perception, cfg.workers, lambda done, total: bar.update()):
            results[r["idx"]] = r
    finally:
        bar.close()
    failed = {i: r["error"] for i, r in results.items() if "error" in r}
    for i, err in sorted(failed.items()):
        ctx.note(f"frame {i} not perceived: {err}")
    if len(failed) == len(results):
        raise MapreviewError(f"{ctx.site}/{ctx.version}: no frame could be perceived (first: {failed[min(failed)]})")
    ok = [r for r in results.values() if "error" not in r]
    verdicts = {m: sum(bool(r["modules"][m][0]) for r in ok) for m in ("gap", "dispersion", "depth", "fused")}
    seconds = [sum(r["timings"].values()) for r in ok]
    summary = {"frames": len(results), "perceived": len(ok), "failed": len(failed), "obstacle_frames": verdicts,
               "seconds_per_frame": float(np.mean(seconds)), "posed_hints": sum(
                   bool(j["hint"]) for j in jobs)}
    # This run's files go to a new folder the store rows point to; older ones go after the commit.
    with run_folder(out_root, "frames-") as folder:
        for i, r in results.items():
            if "error" not in r:
                for kind in ("labels.png", "overlay.jpg"):
                    shutil.copy2(out_dir / f"frame-{i}.{kind}", folder / f"frame-{i}.{kind}")
        files = f"{PERCEPTION_DIR}/{folder.name}"

        def write(con: duckdb.DuckDBPyConnection, run_id: int) -> None:
            con.execute("DELETE FROM detections WHERE version_id = ?", [vid])
            values = []
            for i, r in sorted(results.items()):
                if "error" in r:
                    values.append((vid, i, "fused", run_id, None, None, json.dumps({"error": r["error"]}), None))
                    continue
                for module, (verdict, feature, extra) in r["modules"].items():
                    artifact = {"floor": f"{files}/frame-{i}.labels.png",
                                "fused": f"{files}/frame-{i}.overlay.jpg"}.get(module)
                    extra = extra | ({"timings": r["timings"], "analysis_shape": r["analysis_shape"],
                                      "scale": r["scale"]} if module == "fused" else {})
                    values.append((vid, i, module, run_id, verdict, feature, json.dumps(extra), artifact))
            con.executemany("INSERT INTO detections VALUES (?, ?, ?, ?, ?, ?, ?, ?)", values)

        ctx.commit(write, summary, files=folder)
    return summary


PERCEIVE = Stage("perceive", PerceiveConfig, run, is_done)

