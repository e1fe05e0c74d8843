"""Milliseconds per frame of dense depth and of TSDF integration, 640×480 frames, one process.

    .venv/bin/python benchmarks/fusion_speed.py SEQUENCE_DIR [--frames 30] [--json PATH]

The sequence's ground-truth poses stand in for the pose stage's (posing is timed by
pose_speed.py); everything else is what the depth and fuse stages run: plane sweep against the
four nearest neighbours at 320 px, its refinement at 640 px, the neighbour consistency check, the segment-plane hole
filling, then TSDF integration of the resulting depth maps, mesh and cloud extraction, and
label fusion. Depth for a drive runs in two such processes (the stage's workers); fusion in one.
"""

from __future__ import annotations

import argparse
import json
import os
import time
from pathlib import Path

import cv2
import numpy as np

from backend.evaluate import read_sequence
from reconstruction.depth import (
    StereoConfig,
    consistency,
    fill_planar,
    plane_sweep,
    refine_depth,
    scale_intrinsics,
    select_neighbours,
)
from reconstruction.fusion import (
    FusionConfig,
    FusionFrame,
    fuse_labels,
    integrate,
    voxel_size,
)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("sequence", type=Path)
    parser.add_argument("--frames", type=int, default=30)
    parser.add_argument("--json", type=Path)
    args = parser.parse_args()
    seq = read_sequence(args.sequence, limit=args.frames)
    cfg = StereoConfig()
    fx, fy, cx, cy = seq.intrinsics
    grey, rgb, full = {}, {}, {}
    for i, name in enumerate(seq.names):
        img = cv2.imread(str(seq.folder / name))
        if img.shape[:2] != (480, 640):
            img = cv2.resize(img, (640, 480), interpolation=cv2.INTER_AREA)
        full[i] = cv2.cvtColor(img, cv2.COLOR_BGR2GRAY).astype(np.float32)
        small = cv2.resize(img, (cfg.width, cfg.width * 3 // 4), interpolation=cv2.INTER_AREA)
        grey[i] = cv2.cvtColor(small, cv2.COLOR_BGR2GRAY).astype(np.float32)
        rgb[i] = cv2.cvtColor(small, cv2.COLOR_BGR2RGB)
    K_full = np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1.0]])
    K = scale_intrinsics(K_full, cfg.width / 640)
    poses = {i: np.linalg.inv(seq.world_from_cam[i])[:3] for i in range(len(seq.names))}
    t: dict[str, list[float]] = {"sweep": [], "refine": [], "consistency": [], "fill": []}
    near, far = 0.3, 10.0
    raw, score, nbs = {}, {}, {}
    for i in poses:
        nbs[i] = select_neighbours(i, poses, 2.0, cfg)
        c = time.perf_counter()
        raw[i], score[i] = plane_sweep(grey[i], K, poses[i], [grey[j] for j in nbs[i]], [poses[j] for j in nbs[i]],
                                       near, far, cfg)
        t["sweep"].append(time.perf_counter() - c)
        c = time.perf_counter()
        raw[i] = refine_depth(raw[i], K, full[i], K_full, poses[i], [full[j] for j in nbs[i]],
                              [poses[j] for j in nbs[i]], (1 / near - 1 / far) / (cfg.planes - 1), cfg)
        t["refine"].append(time.perf_counter() - c)
    frames = []
    for i in poses:
        c = time.perf_counter()
        agree, _ = consistency(raw[i], K, poses[i], [raw[j] for j in nbs[i]], [poses[j] for j in nbs[i]],
                               cfg.agree_rel)
        depth = np.where(agree >= 1, raw[i], np.nan).astype(np.float32)
        t["consistency"].append(time.perf_counter() - c)
        c = time.perf_counter()
        depth, conf = fill_planar(depth, np.where(np.isfinite(depth), score[i], 0), rgb[i], K, cfg, poses[i])
        t["fill"].append(time.perf_counter() - c)
        frames.append(FusionFrame(i, depth, rgb[i], K, poses[i], np.zeros(depth.shape, np.uint8), conf))
    fcfg = FusionConfig()
    voxel = voxel_size(float(np.nanmedian(np.concatenate([f.depth.ravel() for f in frames]))), fcfg)
    fused = integrate(frames, voxel, fcfg)
    c = time.perf_counter()
    fuse_labels(fused.vertices, frames, fcfg)
    labels_s = time.perf_counter() - c
    n = len(frames)
    result = {
        "machine": f"{os.cpu_count()} cores", "frames": n, "input": "640x480", "depth_width": cfg.width,
        "depth_ms_per_frame": {k: 1000 * float(np.mean(v)) for k, v in t.items()},
        "depth_ms_per_frame_total": 1000 * float(sum(np.mean(v) for v in t.values())),
        "integrate_ms_per_frame": 1000 * fused.seconds["integrate"] / n, "voxel_m": voxel,
        "extract_s": fused.seconds["extract"], "label_fusion_ms_per_frame": 1000 * labels_s / n,
        "vertices": len(fused.vertices),
    }
    for k, v in result.items():
        print(f"{k:28s} {v}")
    if args.json:
        args.json.write_text(json.dumps(result, indent=1))


if __name__ == "__main__":
    main()
