"""How well the floor likelihood tells floor from not-floor below the horizon, per scene group.

    .venv/bin/python benchmarks/floor_likelihood.py ../shared/data/floorseg [--json PATH]

For each image of a floor dataset (``images/``, ``masks/``, optional ``ignore_masks/``) the
pipeline runs as ``mapreview eval floor`` runs it; the per-pixel ROC AUC of its
``Floor.likelihood`` against the true floor is taken over the pixels below the horizon, at the
analysis size (masks resized by nearest neighbour), and averaged per scene group and overall.
Images without a likelihood (no horizon, too few seed pixels) or whose scored pixels are all one
class are left out and counted.
"""

from __future__ import annotations

import argparse
import json
from collections import defaultdict
from pathlib import Path

import cv2
import numpy as np
from sklearn.metrics import roc_auc_score

from backend.evaluate_perception import perceive_all, scene_group
from perception.pipeline import PerceptionConfig
from reconstruction.frames import IMAGE_SUFFIXES


def _mask(path: Path, shape: tuple[int, int]) -> np.ndarray | None:
    m = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
    return None if m is None else cv2.resize(m, (shape[1], shape[0]), interpolation=cv2.INTER_NEAREST) > 127


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("dataset", type=Path)
    parser.add_argument("--json", type=Path)
    args = parser.parse_args()
    images = sorted(p for p in (args.dataset / "images").iterdir() if p.suffix.lower() in IMAGE_SUFFIXES)
    groups: dict[str, list[float]] = defaultdict(list)
    left_out = 0
    for path, _, p in perceive_all([(im, None) for im in images], PerceptionConfig()):
        truth = _mask(args.dataset / "masks" / f"{path.stem}.png", p.shape)
        like = p.floor.likelihood
        if truth is None or like is None:
            left_out += 1
            continue
        ignore = _mask(args.dataset / "ignore_masks" / f"{path.stem}.png", p.shape)
        scored = np.broadcast_to(np.arange(p.shape[0])[:, None] >= p.horizon_v, p.shape).copy()
        if ignore is not None:
            scored &= ~ignore
        t = truth[scored]
        if t.all() or not t.any():
            left_out += 1
            continue
        groups[scene_group(path.stem)].append(float(roc_auc_score(t, like[scored])))
    every = [a for v in groups.values() for a in v]
    result = {"images": len(every), "left_out": left_out, "auc": float(np.mean(every)),
              "per_group": {g: {"images": len(v), "auc": float(np.mean(v))} for g, v in sorted(groups.items())}}
    for g, r in result["per_group"].items():
        print(f"{g:32s} {r['images']:3d}  AUC {r['auc']:.3f}")
    print(f"{'all (mean of images)':32s} {result['images']:3d}  AUC {result['auc']:.3f}  ({left_out} left out)")
    if args.json:
        args.json.write_text(json.dumps(result, indent=1))


if __name__ == "__main__":
    main()
