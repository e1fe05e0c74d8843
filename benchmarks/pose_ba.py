"""The pose stage's global bundle adjustment: COLMAP's settings against ours, same machine, same run.

    .venv/bin/python benchmarks/pose_ba.py ../shared/data/7scenes-redkitchen \\
        ../shared/data/sun3d-office/fragment-1-rgbd-frames mapreview-workspace/sources/demo/v1 [--limit 100]

For each sequence (its own intrinsics; the demo drive's camera height for scale, else none),
poses the first ``--limit`` frames with global BA as COLMAP runs it (every point, whenever the
model grew by 10 %) and as the pose stage runs it (``SfmConfig.ba_global_skip_redundant``,
``ba_global_growth``), and prints seconds per frame (whole stage), the extract / match / map
split, frames registered and ATE after Sim(3). pycolmap runs multi-threaded, as by default, so
each run is one sample of its timing and RANSAC.
"""

from __future__ import annotations

import argparse
import json
from dataclasses import replace
from pathlib import Path

from backend.evaluate import eval_poses
from backend.pose import PoseConfig


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("sequences", type=Path, nargs="+")
    parser.add_argument("--limit", type=int, default=100)
    parser.add_argument("--json", type=Path)
    args = parser.parse_args()
    ours = PoseConfig()
    ours = replace(ours, align=replace(ours.align, camera_height_m=None))
    colmap = replace(ours, sfm=replace(ours.sfm, ba_global_skip_redundant=False, ba_global_growth=1.1))
    rows = []
    for seq in args.sequences:
        for name, cfg in (("COLMAP's global BA", colmap), ("mapreview", ours)):
            r = eval_poses(seq, cfg, limit=args.limit)
            row = {"sequence": str(seq), "setting": name, "frames": r["frames"],
                   "seconds_per_frame": r["seconds_per_frame"], "registered_fraction": r["registered_fraction"],
                   "ate_rmse_m": r["ate_rmse_m"], "timings": r["timings"]}
            rows.append(row)
            split = " ".join(f"{k.removesuffix('_s')} {v:.1f}" for k, v in r["timings"].items() if k.endswith("_s"))
            print(f"{seq.name:<28} {name:<19} {r['frames']:>4} frames {r['seconds_per_frame']:6.3f} s/frame "
                  f"({split} s)  registered {r['registered_fraction']:.0%}  ATE {r['ate_rmse_m'] * 100:.2f} cm",
                  flush=True)
    if args.json:
        args.json.write_text(json.dumps(rows, indent=1))


if __name__ == "__main__":
    main()
