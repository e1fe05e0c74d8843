"""A real hand-held sequence processed as a new user would (default settings): its up, its scale
and its floor labels against the sequence's ground truth.

Ingests SEQUENCE_DIR (every frame) as SITE/VERSION of the workspace and runs ``process`` with
no options, unless the version is processed already. Then, with the sequence's poses,
``gravity-direction.txt`` and depth:

- ``up_error_deg``: per frame, the angle between our up and the true one in the camera's axes
  (median, max), as ``mapreview eval poses`` measures it;
- ``scale``: the alignment's scale source, whether the map is metric, and the warnings
  ``process`` printed;
- ``labels``: the map's label shares, and ``floor_above_10cm``: the share of the map's floor
  vertices that lie more than 10 cm above the true floor (a table, a cabinet top), our map put
  in the ground truth's frame by the cameras' Sim(3); the true floor is the densest 2 cm level
  of the lowest quarter of the sequence's depth points along gravity;
- ``floor_within_3cm``: the share of the floor vertices within 3 cm of the true floor, and
  ``wall_within_20deg``: the share of the wall vertices whose normal lies within 20 degrees of
  horizontal, by the mesh's own vertex normals (``mesh``) and by the surface around each vertex
  (``surface``: the normals the label rules read, :func:`reconstruction.fusion.surface_normals`),
  in metres of the ground truth (issue 24's map-label figures for 7-Scenes).

Prints one JSON object.

    .venv/bin/python benchmarks/real_up_scale.py ../shared/data/7scenes-redkitchen --workspace /tmp/wk
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from backend.evaluate import read_sequence  # noqa: E402
from backend.plyio import read_ply  # noqa: E402
from backend.workspace import Workspace  # noqa: E402
from perception.labels import Label  # noqa: E402
from reconstruction.fusion import StructureConfig, surface_normals  # noqa: E402
from reconstruction.pose_metrics import camera_alignment  # noqa: E402


def _true_floor(seq, step: int = 5) -> float:
    """Height of the true floor along -gravity (the ground truth's world frame, metres)."""
    fx, fy, cx, cy = seq.intrinsics
    up = -seq.gravity
    heights = []
    for i in range(0, len(seq.names), step):
        stem = seq.names[i].split(".color.")[0]
        d = cv2.imread(str(seq.folder / f"{stem}.depth.png"), cv2.IMREAD_UNCHANGED).astype(float) / 1000
        v, u = np.nonzero((d > 0) & (d < 6))
        z = d[v, u]
        xyz = np.c_[(u + 0.5 - cx) / fx * z, (v + 0.5 - cy) / fy * z, z]
        T = seq.world_from_cam[i]
        heights.append((xyz @ T[:3, :3].T + T[:3, 3]) @ up)
    h = np.concatenate(heights)
    counts, edges = np.histogram(h, bins=np.arange(h.min(), h.max() + 0.02, 0.02))
    return float(edges[int(np.argmax(counts[: max(len(counts) // 4, 1)]))] + 0.01)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("sequence", type=Path)
    ap.add_argument("--workspace", type=Path, required=True)
    ap.add_argument("--site", default="real")
    ap.add_argument("--version", default="v1")
    args = ap.parse_args()
    ws = Workspace(args.workspace)
    cli = [sys.executable, "-m", "backend.cli", "--workspace", str(args.workspace)]
    if not (ws.root / "maps.duckdb").exists() or args.version not in _versions(ws, args.site):
        subprocess.run([*cli, "ingest", args.site, args.version, str(args.sequence), "--fps", "0"], check=True)
    done = subprocess.run([*cli, "process", args.site, args.version], capture_output=True, text=True, cwd=REPO)
    if done.returncode != 0:
        sys.exit(done.stderr[-3000:])
    warnings = [line.split(": ", 2)[-1] for line in done.stderr.splitlines() if line.startswith("warning: ")]

    seq = read_sequence(args.sequence, 1, None)
    store = ws.store()
    with store.reader() as con:
        vid = store.require_version(con, args.site, args.version)
        frames = con.execute("SELECT source_name, cam_from_world FROM frames WHERE version_id = ? AND registered "
                             "ORDER BY idx", [vid]).fetchall()
        mesh_path = con.execute("SELECT mesh_path FROM maps WHERE version_id = ?", [vid]).fetchone()[0]
        alignment = store.alignment(con, vid)
    index = {name: i for i, name in enumerate(seq.names)}
    order = [index[Path(f[0]).name] for f in frames]  # ingest may have left blurred frames out
    cams = np.stack([np.asarray(f[1], float).reshape(3, 4) for f in frames])
    gt_cam_from_world = np.linalg.inv(seq.world_from_cam[order])
    up_est = cams[:, :3, :3] @ [0.0, 0.0, 1.0]
    up_gt = gt_cam_from_world[:, :3, :3] @ -seq.gravity
    err = np.degrees(np.arccos(np.clip(np.sum(up_est * up_gt, axis=1), -1, 1)))

    mesh = read_ply(ws.version_dir(args.site, args.version) / mesh_path)
    s, R, t = camera_alignment(cams, seq.world_from_cam[order])
    xyz_gt = s * mesh.xyz.astype(np.float64) @ R.T + t
    height = xyz_gt @ -seq.gravity - _true_floor(seq)
    floor = mesh.labels == Label.FLOOR
    wall = mesh.labels == Label.WALL
    structure = StructureConfig()
    mesh_normals = mesh.normals.astype(np.float64) @ R.T
    normals = {"mesh": mesh_normals,
               "surface": surface_normals(xyz_gt, mesh_normals, structure.normal_voxel_m, structure.normal_radius_m,
                                          structure.normal_neighbours)}
    horizontal = {k: np.degrees(np.arcsin(np.clip(np.abs(n[wall] @ seq.gravity), 0, 1))) <= 20 for k, n in normals.items()}
    shares = {Label(int(k)).name.lower(): round(float(n) / len(mesh.labels), 4)
              for k, n in zip(*np.unique(mesh.labels, return_counts=True))}
    print(json.dumps({
        "sequence": str(args.sequence), "frames": len(seq.names), "registered": len(order),
        "up_error_deg": {"median": float(np.median(err)), "max": float(err.max())},
        "up_source": alignment.up_source, "lines_up_deg": alignment.lines_up_deg,
        "camera_up_deg": alignment.camera_up_deg,
        "scale": {"source": alignment.scale_source, "metric": alignment.metric,
                  "height_spread": alignment.height_spread, "tilt_spread_deg": alignment.tilt_spread_deg,
                  "heading_spread_deg": alignment.heading_spread_deg},
        "warnings": warnings, "labels": shares,
        "floor_above_10cm": float(np.mean(height[floor] > 0.10)) if floor.any() else None,
        "true_above_10cm_labelled_floor": float(np.mean(floor[height > 0.10])) if (height > 0.10).any() else None,
        "floor_within_3cm": float(np.mean(np.abs(height[floor]) <= 0.03)) if floor.any() else None,
        "wall_within_20deg": {k: float(np.mean(v)) if wall.any() else None for k, v in horizontal.items()},
    }, indent=2))


def _versions(ws: Workspace, site: str) -> list[str]:
    from backend.mapview import list_versions

    return list_versions(ws).get(site, [])


if __name__ == "__main__":
    main()
