"""The focal length from the scene's edges (`reconstruction.focal`) against known intrinsics.

    .venv/bin/python benchmarks/edge_focal.py [--data ../shared/data] [--json PATH]

York Urban (its 51 images, K from ground_truth.json), the SUN3D office fragment (every 2nd
frame) and the 7-Scenes kitchen (every 7th frame; its K is the one 7-Scenes gives for both
cameras). Prints, per set: images, informative ones (whose edges fix a focal length), the median
of their focal lengths and its error, the median per-image error, seconds per image.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import cv2
import numpy as np

from reconstruction.focal import frame_focal


def _sets(data: Path) -> list[tuple[str, float, list[Path]]]:
    york = json.loads((data / "york-urban" / "ground_truth.json").read_text())
    sun3d = data / "sun3d-office" / "fragment-1-rgbd-frames"
    kitchen = data / "7scenes-redkitchen"

    def focal(folder: Path) -> float:
        return float(np.loadtxt(folder / "camera-intrinsics.txt")[0, 0])

    return [("york-urban", float(york["K"][0][0]), sorted((data / "york-urban" / "images").iterdir())),
            ("sun3d-office fragment-1", focal(sun3d), sorted(sun3d.glob("frame-*.color.png"))[::2]),
            ("7scenes-redkitchen", focal(kitchen), sorted(kitchen.glob("frame-*.color.jpg"))[::7])]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--data", type=Path, default=Path(__file__).resolve().parents[1].parent / "shared" / "data")
    ap.add_argument("--json", type=Path)
    args = ap.parse_args()
    rows = []
    for name, truth, files in _sets(args.data):
        t0 = time.perf_counter()
        found = [frame_focal(cv2.imread(str(f), cv2.IMREAD_GRAYSCALE)) for f in files]
        seconds = (time.perf_counter() - t0) / len(files)
        vals = np.array([f for f in found if f is not None])
        row = {"set": name, "images": len(files), "informative": len(vals), "true_focal_px": truth,
               "median_focal_px": float(np.median(vals)) if len(vals) else None,
               "median_error": float(np.median(vals) / truth - 1) if len(vals) else None,
               "median_image_error": float(np.median(np.abs(vals / truth - 1))) if len(vals) else None,
               "seconds_per_image": seconds}
        rows.append(row)
        print(f"{name:<26} {len(files):>3} images, {len(vals):>3} informative: median {row['median_focal_px'] or 0:7.1f} px "
              f"for {truth:.1f} ({(row['median_error'] or 0):+.1%}), per image {(row['median_image_error'] or 0):.1%}; "
              f"{seconds:.3f} s per image")
    if args.json:
        args.json.write_text(json.dumps(rows, indent=1))


if __name__ == "__main__":
    main()
