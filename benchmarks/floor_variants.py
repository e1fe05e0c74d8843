"""Floor F1 of the learned floor (``--segmentation ade20k``) and its variants on a floor dataset.

    .venv/bin/python benchmarks/floor_variants.py ../shared/data/floorseg [--json OUT]

Runs ``eval floor`` (per-image F1 with ignore masks, mean over images and per scene group, the
paper's fragmentation) for the classical preset and the learned floor with: its defaults (the
network's probabilities averaged with its mirror image's, the image's own colour model weighted
2), without the mirror image, and with the colour model weighted 1 and 1.5 (the weights the
default was chosen from). Prints one line per variant and, with ``--json``, writes them all.
"""

from __future__ import annotations

import argparse
import json
import sys
from dataclasses import replace
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from backend.evaluate_perception import eval_floor  # noqa: E402
from perception.backends import BackendConfig  # noqa: E402
from perception.pipeline import PerceptionConfig  # noqa: E402
from perception.semantic_floor import SemanticFloorConfig  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("dataset", type=Path)
    ap.add_argument("--json", type=Path)
    args = ap.parse_args()
    learned = PerceptionConfig(backends=BackendConfig(segmentation="ade20k"))
    variants = {
        "classical": PerceptionConfig(),
        "learned": learned,
        "learned, no mirror image": replace(learned, semantic_flip=False),
        "learned, colour weight 1": replace(learned, semantic_floor=SemanticFloorConfig(colour_weight=1.0)),
        "learned, colour weight 1.5": replace(learned, semantic_floor=SemanticFloorConfig(colour_weight=1.5)),
    }
    out = {}
    for name, cfg in variants.items():
        r = eval_floor(args.dataset, cfg)
        groups = {g: round(v["f1"], 3) for g, v in r["per_group"].items()}
        out[name] = {"f1": round(r["f1"], 4), "pooled_f1": round(r["pooled"]["f1"], 4),
                     "min_group_f1": min(groups.values()), "fragmentation": round(r["fragmentation"], 2),
                     "max_ratio": round(r["max_ratio"], 3), "mask_dispersion": round(r["mask_dispersion"], 5),
                     "seconds_per_image": round(r["seconds_per_image"], 3),
                     "wall_seconds_per_image": round(r["wall_seconds_per_image"], 3), "per_group": groups}
        print(name, json.dumps(out[name]), flush=True)
    if args.json:
        args.json.write_text(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
