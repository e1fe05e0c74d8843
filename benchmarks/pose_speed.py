"""Speed and accuracy of the pose stage against pycolmap's own settings, same machine, same run.

    .venv/bin/python benchmarks/pose_speed.py SEQUENCE_DIR... [--frames 50 200] [--first]
        [--against exhaustive|colmap-ba] [--self-calibrate] [--json PATH]

For each sequence and frame count N, the sequence is subsampled to N frames spread over it
(stride = len // N; ``--first``: its first N frames) and posed twice (its known intrinsics,
incremental mapping, scale from the demo drive's camera height where it has one): with the pose
stage's settings and with ``--against`` (``--self-calibrate``: intrinsics estimated, as ``process``
does for a camera of unknown intrinsics):

- ``exhaustive`` (default): pycolmap's exhaustive matching instead of ours (sequential +
  loop-closure pairs);
- ``colmap-ba``: global bundle adjustment as COLMAP runs it (every point, whenever the model
  grew by 10 %) instead of ours (``SfmConfig.ba_global_skip_redundant``, ``ba_global_growth``).

Prints seconds per frame (whole stage: features, matching, mapping, alignment) with the
extract / match / map split, frames registered and ATE after Sim(3). pycolmap runs
multi-threaded, as by default, so each run is one sample of its timing and RANSAC.
"""

from __future__ import annotations

import argparse
import json
import os
import re
from dataclasses import replace
from pathlib import Path

from backend.evaluate import eval_poses
from backend.pose import PoseConfig


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("sequences", type=Path, nargs="+")
    parser.add_argument("--frames", type=int, nargs="+", default=[50, 200])
    parser.add_argument("--first", action="store_true", help="the first N frames, not N spread over the sequence")
    parser.add_argument("--against", choices=("exhaustive", "colmap-ba"), default="exhaustive")
    parser.add_argument("--self-calibrate", action="store_true", help="estimate the intrinsics, as process does")
    parser.add_argument("--json", type=Path)
    args = parser.parse_args()
    ours = PoseConfig()
    ours = replace(ours, align=replace(ours.align, camera_height_m=None))
    if args.against == "exhaustive":
        other = ("pycolmap exhaustive", replace(ours, sfm=replace(ours.sfm, matcher="exhaustive", loop_candidates=0)))
    else:
        other = ("COLMAP's global BA", replace(ours, sfm=replace(ours.sfm, ba_global_skip_redundant=False,
                                                                  ba_global_growth=1.1)))
    rows = []
    print(f"machine: {os.cpu_count()} cores")
    for seq in args.sequences:
        total = len([p for p in seq.iterdir() if re.match(r"frame-\d+\.color\.", p.name)])
        for n in args.frames:
            stride = 1 if args.first else max(1, total // n)
            for name, cfg in (other, ("mapreview", ours)):
                r = eval_poses(seq, cfg, stride=stride, limit=n, self_calibrate=args.self_calibrate)
                rows.append({"sequence": str(seq), "frames": r["frames"], "setting": name, "self_calibrated": args.self_calibrate,
                             "seconds_per_frame": r["seconds_per_frame"],
                             "registered_fraction": r["registered_fraction"], "ate_rmse_m": r["ate_rmse_m"],
                             "timings": r["timings"], "pairs": r["pairs"]})
                split = " ".join(f"{k.removesuffix('_s')} {v:.1f}" for k, v in r["timings"].items() if k.endswith("_s"))
                print(f"{seq.name:<24} {r['frames']:>4} frames  {name:<20} {r['seconds_per_frame']:6.3f} s/frame "
                      f"({split} s)  registered {r['registered_fraction']:.0%}  ATE {r['ate_rmse_m'] * 100:.2f} cm",
                      flush=True)
    if args.json:
        args.json.write_text(json.dumps(rows, indent=1))


if __name__ == "__main__":
    main()
