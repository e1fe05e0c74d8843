"""The synthetic demo drive: a low robot camera through the demo site, with exact ground truth.

A phone on a small robot (default 0.3 m above the floor, pitched 4 degrees down, with a little
seeded wobble) drives at constant speed along a fixed path: down the corridor, a left turn at
the T-junction, then along the junction into the hall. Both versions of the site are driven on
the same path (a remodel, then a second drive).

Each version is written as a *sequence folder*, the layout of ``../shared/data`` (7-Scenes /
SUN3D style) plus the extra ground truth only a synthetic scene has::

    OUT/site.json                 site description, object list per version, changes v1 -> v2
    OUT/VERSION/frame-NNNNNN.color.png   RGB
    OUT/VERSION/frame-NNNNNN.depth.png   uint16 millimetres along the optical axis, 0 = none
    OUT/VERSION/frame-NNNNNN.pose.txt    4x4 camera-to-world (OpenCV camera axes, metres)
    OUT/VERSION/frame-NNNNNN.label.png   uint8 perception.labels.Label per pixel
    OUT/VERSION/frame-NNNNNN.floor.png   255 = floor
    OUT/VERSION/camera-intrinsics.txt    3x3 K (COLMAP pixel convention: centres at +0.5)
    OUT/VERSION/gravity-direction.txt    gravity in the world frame: 0 0 -1
    OUT/VERSION/timestamps.txt           "NAME SECONDS" per colour frame
    OUT/VERSION/drive.json               per frame: pose, forward VP, obstacle-in-path truth
    OUT/VERSION/labels.csv               image,obstacle,sparse (the labelled-image-folder form)
    OUT/VERSION/meshes/NAME.ply          every object's mesh (world frame)

**Obstacle in the driving path** follows the rule used for the real labels in
``../shared/data/floorseg``: an obstacle is in the path when its visible pixels in the central
third of the image width lie within ``lookahead_m`` (default 3 m) ahead of the robot, measured
along its heading; at least ``min_fraction`` of the image must be such pixels. ``sparse`` is 1
when every obstacle in the path is a sparse one (legs, frames, open shelves). Pictures on walls
have their own label and never count.
"""

from __future__ import annotations

import json
import math
import os
import time
from concurrent.futures import ProcessPoolExecutor
from dataclasses import asdict, dataclass
from pathlib import Path

import cv2
import numpy as np
from threadpoolctl import threadpool_limits

from data.layout import SyntheticSite, make_site, observe_changes, seen_grid
from data.paths import RoundedPath
from data.render import SiteRenderer
from data.scene import DEMO_LAYOUT, VERSIONS, SceneObject, build_site, site_changes
from perception.labels import Label

SITE_NAME = "demo"


@dataclass(frozen=True)
class DriveConfig:
    """Settings of the synthetic drive. Lengths in metres, angles in degrees."""

    seed: int = 7
    #: Frames per version, spread evenly along the driven part of the path (constant speed).
    frames: int = 48
    #: How much of the path is driven, from its start (0..1]: a shorter drive, same frame spacing
    #: when ``frames`` is scaled alike.
    path_fraction: float = 1.0
    width: int = 640
    height: int = 480
    #: Focal length in pixels at 640 px width (scaled with ``width``): about 65 degrees across.
    focal_px: float = 500.0
    camera_height_m: float = 0.3
    pitch_down_deg: float = 4.0
    #: Amplitude of the seeded pitch / roll wobble of the robot.
    wobble_deg: float = 0.4
    #: A hand-held camera instead of a robot's: its height sways by up to this much (m) around
    #: ``camera_height_m`` and its pitch by up to ``pitch_sway_deg`` around ``pitch_down_deg``
    #: (a walker's gait and glances); 0 for a robot.
    height_sway_m: float = 0.0
    pitch_sway_deg: float = 0.0
    speed_m_s: float = 0.5
    lookahead_m: float = 3.0
    min_fraction: float = 0.0005
    noise_sigma: float = 1.5
    #: Worker processes for rendering (0 = one per core).
    workers: int = 0
    #: ``"demo"``: the fixed demo site; ``"random"``: a floor plan, obstacles and remodel drawn
    #: from ``seed`` (:mod:`data.layout`), driven with the demo's frame spacing.
    layout: str = "demo"


#: The demo's path: down the corridor, a left turn at the T-junction, along the junction into the hall.
DEMO_PATH = RoundedPath(((1.0, 0.0), (7.0, 0.0), (7.0, 8.5)), radius=1.5)
PATH_LENGTH_M = DEMO_PATH.length


def path_pose(s: float) -> tuple[np.ndarray, float]:
    """Robot position (x, y) in metres and heading (rad, from +x) at arc length ``s`` (m) of the
    demo's path."""
    return DEMO_PATH.pose(s)


def camera_pose(position_xy: np.ndarray, heading: float, height: float, pitch_deg: float,
                roll_deg: float) -> np.ndarray:
    """4x4 cam_from_world for a camera on the robot (OpenCV axes), pitched down by pitch_deg."""
    f = np.array([math.cos(heading), math.sin(heading), 0.0])
    left = np.array([-math.sin(heading), math.cos(heading), 0.0])
    up = np.array([0.0, 0.0, 1.0])
    x, y, z = -left, -up, f
    th, ph = math.radians(pitch_deg), math.radians(roll_deg)
    z, y = math.cos(th) * z + math.sin(th) * y, math.cos(th) * y - math.sin(th) * z
    x, y = math.cos(ph) * x + math.sin(ph) * y, -math.sin(ph) * x + math.cos(ph) * y
    world_from_cam = np.eye(4)
    world_from_cam[:3, :3] = np.stack([x, y, z], axis=1)
    world_from_cam[:3, 3] = (position_xy[0], position_xy[1], height)
    return np.linalg.inv(world_from_cam)


def intrinsics(cfg: DriveConfig) -> np.ndarray:
    """3x3 K of the drive's camera (square pixels, principal point at the image centre)."""
    f = cfg.focal_px * cfg.width / 640.0
    return np.array([[f, 0, cfg.width / 2], [0, f, cfg.height / 2], [0, 0, 1]])


def frame_poses(cfg: DriveConfig, path: RoundedPath = DEMO_PATH, frames: int | None = None) -> list[dict]:
    """Per frame: ``timestamp`` (s), ``cam_from_world`` (4x4), ``heading`` (rad), ``position``;
    ``frames`` (default ``cfg.frames``) spread evenly along the driven part of ``path``."""
    rng = np.random.default_rng(cfg.seed)
    phases = rng.uniform(0, 2 * math.pi, 4)
    sway = rng.uniform(0, 2 * math.pi, 2)
    out = []
    frames = cfg.frames if frames is None else frames
    for i in range(frames):
        s = cfg.path_fraction * path.length * i / max(1, frames - 1)
        pos, heading = path.pose(s)
        pitch = cfg.pitch_down_deg + cfg.wobble_deg * math.sin(1.3 * s + phases[0]) * math.cos(0.7 * s + phases[1])
        roll = cfg.wobble_deg * math.sin(1.1 * s + phases[2]) * math.cos(0.5 * s + phases[3])
        height = cfg.camera_height_m + cfg.height_sway_m * math.sin(2.3 * s + sway[0])
        pitch += cfg.pitch_sway_deg * math.sin(1.7 * s + sway[1])
        out.append({"timestamp": s / cfg.speed_m_s, "position": pos, "heading": heading,
                    "cam_from_world": camera_pose(pos, heading, height, pitch, roll)})
    return out


def forward_vp(K: np.ndarray, cam_from_world: np.ndarray, heading: float) -> list[float] | None:
    """Pixel (u, v) of the vanishing point of the driving direction, None if behind the camera."""
    d_cam = cam_from_world[:3, :3] @ np.array([math.cos(heading), math.sin(heading), 0.0])
    if d_cam[2] <= 1e-9:
        return None
    p = K @ d_cam
    return [float(p[0] / p[2]), float(p[1] / p[2])]


def obstacles_in_path(object_id: np.ndarray, points_world: np.ndarray, objects: list[SceneObject],
                      position_xy: np.ndarray, heading: float, cfg: DriveConfig) -> dict:
    """Ground truth "obstacle in the driving path" for one rendered frame (rule in module doc).

    Returns:
        ``obstacle`` (bool), ``sparse`` (bool), ``objects`` (names in the path, nearest first)
        and ``nearest_m`` (forward distance of the nearest in-path obstacle pixel, or None).
    """
    h, w = object_id.shape
    band = np.zeros_like(object_id, bool)
    band[:, w // 3: (2 * w) // 3] = True
    obstacle_ids = [i for i, o in enumerate(objects) if o.label == Label.OBSTACLE]
    f = np.array([math.cos(heading), math.sin(heading)])
    forward = (points_world[..., :2] - position_xy) @ f
    min_pixels = cfg.min_fraction * h * w
    found = []
    for i in obstacle_ids:
        sel = band & (object_id == i) & (forward > 0) & (forward <= cfg.lookahead_m)
        if sel.sum() >= min_pixels:
            found.append((float(forward[sel].min()), objects[i]))
    found.sort(key=lambda x: x[0])
    return {
        "obstacle": bool(found),
        "sparse": bool(found) and all(o.sparse for _, o in found),
        "objects": [o.name for _, o in found],
        "nearest_m": found[0][0] if found else None,
    }


def _label_image(object_id: np.ndarray, objects: list[SceneObject]) -> np.ndarray:
    lut = np.array([int(o.label) for o in objects] + [int(Label.OTHER)], np.uint8)
    return lut[np.where(object_id >= 0, object_id, len(objects))]


def _render_frames(args: tuple[DriveConfig, str, list[int], str]) -> list[dict]:
    """Worker: render and write the given frames of one version (returns their records)."""
    cfg, version, indices, out_dir = args
    with threadpool_limits(1):  # one worker per core: BLAS threads of its own would only compete
        return _render(cfg, version, indices, Path(out_dir))


def version_frames(cfg: DriveConfig, site: SyntheticSite, version: str) -> int:
    """Frames of one version's drive: ``cfg.frames`` on the demo's path, the same spacing on others."""
    if site.layout is DEMO_LAYOUT:
        return cfg.frames
    return max(2, round(cfg.frames * site.paths[version].length / PATH_LENGTH_M))


def _render(cfg: DriveConfig, version: str, indices: list[int], out: Path) -> list[dict]:
    """Render and write the frames ``indices`` of one version into ``out``; their records."""
    site = make_site(cfg)
    objects = build_site(version, site.layout)
    renderer = SiteRenderer(objects, cfg.seed)
    K = intrinsics(cfg)
    poses = frame_poses(cfg, site.paths[version], version_frames(cfg, site, version))
    records = []
    for i in indices:
        pose = poses[i]
        rng = np.random.default_rng([cfg.seed, VERSIONS.index(version), i])
        r = renderer.render(K, pose["cam_from_world"], cfg.width, cfg.height, cfg.noise_sigma, rng)
        stem = f"frame-{i:06d}"
        labels = _label_image(r.object_id, objects)
        cv2.imwrite(str(out / f"{stem}.color.png"), r.rgb[..., ::-1])
        cv2.imwrite(str(out / f"{stem}.depth.png"), np.round(r.depth * 1000).clip(0, 65535).astype(np.uint16))
        cv2.imwrite(str(out / f"{stem}.label.png"), labels)
        cv2.imwrite(str(out / f"{stem}.floor.png"), np.where(labels == Label.FLOOR, 255, 0).astype(np.uint8))
        np.savetxt(out / f"{stem}.pose.txt", np.linalg.inv(pose["cam_from_world"]), fmt="%.9f")
        path = obstacles_in_path(r.object_id, r.points_world, objects, pose["position"], pose["heading"], cfg)
        records.append({
            "index": i, "color": f"{stem}.color.png", "timestamp": pose["timestamp"],
            "cam_from_world": pose["cam_from_world"][:3].tolist(),
            "vp_forward_px": forward_vp(K, pose["cam_from_world"], pose["heading"]),
            "obstacle_in_path": path["obstacle"], "sparse": path["sparse"],
            "in_path_objects": path["objects"], "nearest_obstacle_m": path["nearest_m"],
        })
    return records


def generate_version(cfg: DriveConfig, version: str, out_dir: Path) -> dict:
    """Render one version of the drive into ``out_dir`` (created); returns its drive.json dict."""
    out_dir.mkdir(parents=True, exist_ok=True)
    site = make_site(cfg)
    objects = build_site(version, site.layout)
    K = intrinsics(cfg)
    frames = version_frames(cfg, site, version)
    workers = cfg.workers or min(frames, max(1, len(os.sched_getaffinity(0))))
    chunks = [list(range(k, frames, workers)) for k in range(workers)]
    jobs = [(cfg, version, c, str(out_dir)) for c in chunks if c]
    if len(jobs) == 1:
        results = [_render_frames(jobs[0])]
    else:
        with ProcessPoolExecutor(len(jobs)) as pool:
            results = list(pool.map(_render_frames, jobs))
    records = sorted((r for chunk in results for r in chunk), key=lambda r: r["index"])
    np.savetxt(out_dir / "camera-intrinsics.txt", K, fmt="%.6f")
    np.savetxt(out_dir / "gravity-direction.txt", np.array([[0.0, 0.0, -1.0]]), fmt="%.1f")
    (out_dir / "timestamps.txt").write_text("".join(f"{r['color']} {r['timestamp']:.6f}\n" for r in records))
    (out_dir / "labels.csv").write_text("image,obstacle,sparse\n" + "".join(
        f"{r['color']},{int(r['obstacle_in_path'])},{int(r['sparse'])}\n" for r in records))
    meshes = out_dir / "meshes"
    meshes.mkdir(exist_ok=True)
    for obj in objects:
        obj.mesh.export(meshes / f"{obj.name}.ply")
    drive = {
        "site": site.name, "version": version, "config": asdict(cfg), "K": K.tolist(),
        "path_length_m": cfg.path_fraction * site.paths[version].length, "gravity_world": [0.0, 0.0, -1.0],
        "objects": [{"name": o.name, "label": o.label.name.lower(), "kind": o.kind, "material": o.material,
                     "placement": asdict(o.placement) if o.placement else None, "params": o.params,
                     "mesh": f"meshes/{o.name}.ply"} for o in objects],
        "frames": records,
    }
    (out_dir / "drive.json").write_text(json.dumps(drive, indent=1))
    return drive


def generate_site(out_dir: Path, cfg: DriveConfig = DriveConfig(), versions: tuple[str, ...] = VERSIONS) -> dict:
    """Render every version of the drive's site into ``out_dir``/VERSION and write site.json:
    the changes between the first and the last version, each with what the drives saw of it
    (:func:`data.layout.observe_changes`), and per version ``seen-grid.npz``, the floor cells
    its frames saw.

    Returns:
        The site.json dict, with ``render_seconds`` per version.
    """
    out_dir.mkdir(parents=True, exist_ok=True)
    synthetic = make_site(cfg)
    seconds = {}
    for version in versions:
        t0 = time.perf_counter()
        generate_version(cfg, version, out_dir / version)
        seen_grid(out_dir / version).save(out_dir / version / "seen-grid.npz")
        seconds[version] = time.perf_counter() - t0
    changes = []
    if len(versions) > 1:
        changes = observe_changes(site_changes(versions[0], versions[-1], synthetic.layout), synthetic.layout,
                                  out_dir / versions[0], out_dir / versions[-1])
    site = {"site": synthetic.name, "layout": cfg.layout, "versions": list(versions), "config": asdict(cfg),
            "changes": changes, "render_seconds": seconds,
            "path_length_m": {v: cfg.path_fraction * synthetic.paths[v].length for v in versions}}
    (out_dir / "site.json").write_text(json.dumps(site, indent=1))
    return site
