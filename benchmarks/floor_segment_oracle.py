"""How good a floor the segmentation allows: the F1 of merging exactly the segments that are more
than half true floor (an oracle merge), against the floor module's own, per scene group.

    .venv/bin/python benchmarks/floor_segment_oracle.py ../shared/data/floorseg [--json PATH]

Each image of a floor dataset (``images/``, ``masks/``, optional ``ignore_masks/``) is perceived
as ``mapreview eval floor`` perceives it (one process); the segments are the segmentation
backend's, at the analysis size, before the floor module splits or merges any. Both floors are
scored as ``eval floor`` scores them: at the image's full size (nearest-neighbour upsampling),
ignore masks honoured, averaged per group (the name without its ``_fNNNNNN``) and overall.
"""

from __future__ import annotations

import argparse
import json
from collections import defaultdict
from pathlib import Path

import cv2
import numpy as np

from backend.evaluate_perception import read_floor_truth, scene_group, scores
from perception.backends import load_segmenter
from perception.pipeline import Perceiver, PerceptionConfig
from perception.segmentation import Segments
from reconstruction.frames import IMAGE_SUFFIXES


class _Recording:
    """The configured segmentation backend, keeping the last partition it gave."""

    def __init__(self, cfg: PerceptionConfig) -> None:
        self.inner = load_segmenter(cfg.backends)
        self.last: Segments | None = None

    def segment(self, rgb: np.ndarray) -> Segments:
        self.last = self.inner.segment(rgb)
        return self.last


def _upsample(mask: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    """The (h, w) bool ``mask`` at (H, W) ``shape``, nearest neighbour (as ``eval floor`` does)."""
    return cv2.resize(mask.astype(np.uint8), (shape[1], shape[0]), interpolation=cv2.INTER_NEAREST) > 0


def _f1(pred: np.ndarray, truth: np.ndarray, keep: np.ndarray) -> float:
    tp, fp, fn = (pred & truth & keep).sum(), (pred & ~truth & keep).sum(), (~pred & truth & keep).sum()
    return scores(float(tp), float(fp), float(fn), 0.0)["f1"]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("dataset", type=Path)
    parser.add_argument("--json", type=Path)
    args = parser.parse_args()
    cfg = PerceptionConfig()
    segmenter = _Recording(cfg)
    perceive = Perceiver(cfg, segmenter=segmenter)
    groups: dict[str, list[tuple[float, float]]] = defaultdict(list)
    for path in sorted(p for p in (args.dataset / "images").iterdir() if p.suffix.lower() in IMAGE_SUFFIXES):
        bgr = cv2.imread(str(path))
        r = perceive(cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB), what=str(path))
        h0, w0 = bgr.shape[:2]
        truth, ignore = read_floor_truth(args.dataset, path.stem, (h0, w0))
        keep = ~ignore
        labels = segmenter.last.labels
        h, w = labels.shape
        small_truth = cv2.resize(truth.astype(np.uint8), (w, h), interpolation=cv2.INTER_NEAREST) > 0
        n = int(labels.max()) + 1
        share = np.bincount(labels.ravel(), small_truth.ravel(), n) / np.maximum(np.bincount(labels.ravel(), None, n), 1)
        oracle = _upsample(share[labels] > 0.5, (h0, w0))
        groups[scene_group(path.stem)].append((_f1(oracle, truth, keep),
                                                     _f1(_upsample(r.floor.mask, (h0, w0)), truth, keep)))
    every = [x for v in groups.values() for x in v]
    result = {"images": len(every), "oracle_f1": float(np.mean([o for o, _ in every])),
              "floor_f1": float(np.mean([f for _, f in every])),
              "per_group": {g: {"images": len(v), "oracle_f1": float(np.mean([o for o, _ in v])),
                                "floor_f1": float(np.mean([f for _, f in v]))} for g, v in sorted(groups.items())}}
    print(f"{'group':32s} {'images':>6} {'oracle F1':>9} {'floor F1':>9}")
    for g, x in result["per_group"].items():
        print(f"{g:32s} {x['images']:6d} {x['oracle_f1']:9.3f} {x['floor_f1']:9.3f}")
    print(f"{'all (mean of images)':32s} {result['images']:6d} {result['oracle_f1']:9.3f} {result['floor_f1']:9.3f}")
    if args.json:
        args.json.write_text(json.dumps(result, indent=1))


if __name__ == "__main__":
    main()
