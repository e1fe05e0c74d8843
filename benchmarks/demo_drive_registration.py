"""Check that the demo drive's textures carry SfM: pycolmap (SIFT, sequential matching,
incremental mapping, known intrinsics) on every frame of each version, on the CPU.

    .venv/bin/python benchmarks/demo_drive_registration.py DRIVE_DIR [--versions v1 v2]

DRIVE_DIR is the output of ``mapreview generate-demo`` (or WORKSPACE/sources/demo). Prints,
per version, the frames registered in the largest model, the number of models and points, and
the seconds of each step. This checks the generator, not the pose stage (``mapreview eval
poses`` measures that once it exists).
"""

from __future__ import annotations

import argparse
import json
import os
import tempfile
import time
from pathlib import Path

import numpy as np
import pycolmap


def register(folder: Path) -> dict:
    with tempfile.TemporaryDirectory() as tmp:
        work = Path(tmp)
        images = work / "images"
        images.mkdir()
        for p in sorted(folder.glob("*.color.png")):
            (images / p.name).symlink_to(p.resolve())
        K = np.loadtxt(folder / "camera-intrinsics.txt")
        reader = pycolmap.ImageReaderOptions()
        reader.camera_model = "PINHOLE"
        reader.camera_params = f"{K[0, 0]},{K[1, 1]},{K[0, 2]},{K[1, 2]}"
        t0 = time.perf_counter()
        pycolmap.extract_features(work / "db.db", images, camera_mode=pycolmap.CameraMode.SINGLE,
                                  reader_options=reader, device=pycolmap.Device.cpu)
        t1 = time.perf_counter()
        pycolmap.match_sequential(work / "db.db", device=pycolmap.Device.cpu)
        t2 = time.perf_counter()
        models = pycolmap.incremental_mapping(work / "db.db", images, work / "sparse")
        t3 = time.perf_counter()
        best = max(models.values(), key=lambda m: m.num_reg_images()) if models else None
        n = len(list(images.iterdir()))
        return {"frames": n, "registered": best.num_reg_images() if best else 0, "models": len(models),
                "points": best.num_points3D() if best else 0, "extract_s": t1 - t0, "match_s": t2 - t1,
                "map_s": t3 - t2, "seconds_per_frame": (t3 - t0) / n}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("drive", type=Path)
    parser.add_argument("--versions", nargs="+", default=["v1", "v2"])
    args = parser.parse_args()
    print(f"machine: {os.cpu_count()} cores, pycolmap {pycolmap.__version__}")
    for v in args.versions:
        print(v, json.dumps({k: round(x, 2) if isinstance(x, float) else x for k, x in register(args.drive / v).items()}))


if __name__ == "__main__":
    main()
