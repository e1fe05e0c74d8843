"""The fused map's labels against a synthetic site's truth, per version.

    .venv/bin/python benchmarks/map_labels.py WORKSPACE [--site demo] [--stride 2]

For each version of a processed synthetic site (``mapreview demo``, or with ``--preset learned``
processed again), the drive's true depth and label images (every ``stride``-th frame) are
back-projected into true surface points, one per 2 cm voxel, as ``eval fusion`` does; the map's
vertices are put in the truth's frame by the cameras' Sim(3). Per label, of the map vertices
within 5 cm of a true point with that label, the share the map labels alike (``eval fusion``'s
``label_accuracy``), and the whole confusion. Prints one JSON object.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from backend.evaluate import read_sequence  # noqa: E402
from backend.evaluate_changes import _gt_from_map, _site_versions  # noqa: E402
from backend.evaluate_fusion import REFERENCE_DEPTH_MAX_M, _backproject, _thin, truth_frames  # noqa: E402
from backend.mapview import load_map_view  # noqa: E402
from backend.workspace import Workspace  # noqa: E402
from perception.labels import Label  # noqa: E402
from reconstruction.fusion import _TO_MAP, MAP_LABELS  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("workspace", type=Path)
    ap.add_argument("--site", default="demo")
    ap.add_argument("--stride", type=int, default=2)
    args = ap.parse_args()
    ws = Workspace(args.workspace)
    out = {"site": args.site, "versions": {}}
    for version, source in _site_versions(ws, args.site):
        seq = read_sequence(source, args.stride)
        _, _, cx, cy = seq.intrinsics
        points, labels = _backproject(truth_frames(seq, (int(round(2 * cx)), int(round(2 * cy)))),
                                      REFERENCE_DEPTH_MAX_M)
        points, labels = _thin(points, labels, 0.02)
        folded = np.array([int(_TO_MAP.get(Label(v), Label.OTHER)) if v < len(Label) else 0 for v in range(256)],
                          np.uint8)[labels]
        s, R, t = _gt_from_map(ws, args.site, version, source)
        mesh = load_map_view(ws, args.site, version).mesh
        dist, nearest = cKDTree(points).query(mesh.xyz.astype(np.float64) @ (s * R).T + t, distance_upper_bound=0.05)
        near = np.isfinite(dist)
        truth, ours = folded[nearest[near]], mesh.labels[near]
        names = [lab.name.lower() for lab in MAP_LABELS]
        out["versions"][version] = {
            "vertices_scored": int(near.sum()), "vertices": len(mesh.xyz),
            "label_accuracy": {n: round(float(np.mean(ours[truth == lab] == lab)), 4) if np.any(truth == lab) else None
                               for n, lab in zip(names, MAP_LABELS)},
            "overall": round(float(np.mean(ours == truth)), 4),
            "confusion": {n: {m: int(np.sum((truth == a) & (ours == b))) for m, b in zip(names, MAP_LABELS)}
                          for n, a in zip(names, MAP_LABELS)}}
    print(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
