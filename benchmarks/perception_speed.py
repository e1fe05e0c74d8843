"""Seconds per frame of the classical perception pipeline, per module, at 640×480, one process.

    .venv/bin/python benchmarks/perception_speed.py IMAGE_OR_FOLDER... [--frames 40] [--json PATH]

Images are resized to 640 px wide (aspect kept) before timing, so only perception is timed
(not decoding). OpenCV uses its default threads; the stage runs two such processes.
"""

from __future__ import annotations

import argparse
import json
import os
import time
from pathlib import Path

import cv2
import numpy as np

from perception.pipeline import Perceiver


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("inputs", type=Path, nargs="+")
    parser.add_argument("--frames", type=int, default=40)
    parser.add_argument("--json", type=Path)
    args = parser.parse_args()
    files = []
    for p in args.inputs:
        if not p.is_dir():
            files.append(p)
            continue
        folder = p / "images" if (p / "images").is_dir() else p
        found = sorted(q for q in folder.iterdir() if q.suffix.lower() in (".jpg", ".jpeg", ".png"))
        colour = [q for q in found if ".color." in q.name]  # sequence folders: colour frames only
        files += colour or found
    step = max(1, len(files) // args.frames)
    files = files[::step][: args.frames]
    images = []
    for f in files:
        img = cv2.cvtColor(cv2.imread(str(f)), cv2.COLOR_BGR2RGB)
        images.append(cv2.resize(img, (640, round(img.shape[0] * 640 / img.shape[1])), interpolation=cv2.INTER_AREA))
    p = Perceiver()
    p(images[0])  # warm-up: imports, LSD and scikit-image initialisation
    per_module: dict[str, list[float]] = {}
    totals = []
    for img in images:
        t0 = time.perf_counter()
        r = p(img)
        totals.append(time.perf_counter() - t0)
        for k, v in r.timings.items():
            per_module.setdefault(k, []).append(v)
    result = {"machine": f"{os.cpu_count()} cores", "frames": len(images), "size": "640 wide",
              "seconds_per_frame": float(np.mean(totals)), "p95_seconds": float(np.percentile(totals, 95)),
              "modules_ms": {k: 1000 * float(np.mean(v)) for k, v in per_module.items()}}
    print(f"{len(images)} frames, 640 px wide, {os.cpu_count()} cores: {result['seconds_per_frame']:.3f} s/frame "
          f"(p95 {result['p95_seconds']:.3f})")
    for k, v in result["modules_ms"].items():
        print(f"  {k:<14} {v:7.1f} ms")
    if args.json:
        args.json.write_text(json.dumps(result, indent=1))


if __name__ == "__main__":
    main()
