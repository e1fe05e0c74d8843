"""Seconds per frame of the perception pipeline (a preset's), per module, at 640×480, one process.

    .venv/bin/python benchmarks/perception_speed.py IMAGE_OR_FOLDER... [--frames 40] [--preset classical] [--json PATH]

Images are resized to 640 px wide (aspect kept) before timing, so only perception is timed
(not decoding). OpenCV uses its default threads; the stage runs two such processes. The frames
are timed twice: as the pipeline runs (the segmentation in a thread beside the edge VPs: the
figure), and with everything one after the other, which gives each module's own time.
"""

from __future__ import annotations

import argparse
import json
import os
import time
from dataclasses import replace
from pathlib import Path

import cv2
import numpy as np

from perception.pipeline import Perceiver
from perception.presets import PRESETS, preset


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("inputs", type=Path, nargs="+")
    parser.add_argument("--frames", type=int, default=40)
    parser.add_argument("--preset", choices=PRESETS, default="classical")
    parser.add_argument("--json", type=Path)
    args = parser.parse_args()
    cfg = preset(args.preset)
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
    totals, _ = _time(Perceiver(cfg), images)
    sequential, per_module = _time(Perceiver(replace(cfg, overlap=False)), images)
    result = {"machine": f"{os.cpu_count()} cores", "preset": args.preset, "frames": len(images), "size": "640 wide",
              "seconds_per_frame": float(np.mean(totals)), "p95_seconds": float(np.percentile(totals, 95)),
              "sequential_seconds_per_frame": float(np.mean(sequential)),
              "modules_ms": {k: 1000 * float(np.mean(v)) for k, v in per_module.items()}}
    print(f"{args.preset}: {len(images)} frames, 640 px wide, {os.cpu_count()} cores: {result['seconds_per_frame']:.3f} s/frame "
          f"(p95 {result['p95_seconds']:.3f}); one module after the other "
          f"{result['sequential_seconds_per_frame']:.3f} s/frame:")
    for k, v in result["modules_ms"].items():
        print(f"  {k:<14} {v:7.1f} ms")
    if args.json:
        args.json.write_text(json.dumps(result, indent=1))


def _time(p: Perceiver, images: list[np.ndarray]) -> tuple[list[float], dict[str, list[float]]]:
    """Seconds per image, and each module's seconds per image, after a warm-up call (imports,
    LSD and scikit-image initialisation)."""
    p(images[0])
    totals, per_module = [], {}
    for img in images:
        t0 = time.perf_counter()
        r = p(img)
        totals.append(time.perf_counter() - t0)
        for k, v in r.timings.items():
            per_module.setdefault(k, []).append(v)
    return totals, per_module


if __name__ == "__main__":
    main()
