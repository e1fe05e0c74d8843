"""Speed and accuracy of the pose stage against pycolmap's defaults (exhaustive matching).

    .venv/bin/python benchmarks/pose_speed.py SEQUENCE_DIR [--frames 50 200] [--json PATH]

For each frame count N, the sequence is subsampled to N frames spread over it (stride =
len // N) and posed twice on the same machine: with the pose stage's settings (sequential
matching + loop-closure pairs) and with pycolmap's default exhaustive matching, both with the
sequence's known intrinsics and incremental mapping. Prints seconds per frame (whole stage:
features, matching, mapping, alignment) and ATE after Sim(3) for both.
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
    parser.add_argument("sequence", type=Path)
    parser.add_argument("--frames", type=int, nargs="+", default=[50, 200])
    parser.add_argument("--json", type=Path)
    args = parser.parse_args()
    total = len([p for p in args.sequence.iterdir() if re.match(r"frame-\d+\.color\.", p.name)])
    ours = PoseConfig()
    ours = replace(ours, align=replace(ours.align, camera_height_m=None))
    defaults = replace(ours, sfm=replace(ours.sfm, matcher="exhaustive", loop_candidates=0))
    rows = []
    print(f"machine: {os.cpu_count()} cores; {args.sequence}")
    for n in args.frames:
        stride = max(1, total // n)
        for name, cfg in (("mapreview", ours), ("pycolmap exhaustive", defaults)):
            r = eval_poses(args.sequence, cfg, stride=stride, limit=n)
            row = {"frames": r["frames"], "setting": name, "seconds_per_frame": r["seconds_per_frame"],
                   "registered_fraction": r["registered_fraction"], "ate_rmse_m": r["ate_rmse_m"],
                   "timings": r["timings"], "pairs": r["pairs"]}
            rows.append(row)
            print(f"{r['frames']:>4} frames  {name:<20} {r['seconds_per_frame']:6.2f} s/frame  "
                  f"registered {r['registered_fraction']:.0%}  ATE {r['ate_rmse_m'] * 100:.2f} cm  {r['timings']}",
                  flush=True)
    if args.json:
        args.json.write_text(json.dumps(rows, indent=1))


if __name__ == "__main__":
    main()
