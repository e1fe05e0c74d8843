"""The IFC export's building elements against a synthetic site's truth: walls where the true
walls are, and how much of the true walls they cover.

    .venv/bin/python benchmarks/ifc_elements.py WORKSPACE [--site demo]

For every version of a synthetic site (``mapreview demo``, or ``demo --layout random --seed S``)
the map's elements (:func:`reconstruction.elements.map_elements`, as ``export --format ifc``
writes them) are put in the truth's frame by the Sim(3) of the cameras. Per wall: its length, the
mean distance of its two ends from the nearest true wall's line and its angle to it. Per version:
the share of the true walls' length that lies within 10 cm of a found wall (all of it, and of
the part the map has surface at, 0.3-2 m high, within 10 cm: a drive does not see every wall),
the slab's area, the objects found and the true obstacles. Prints one
JSON object.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from backend.evaluate_changes import _gt_from_map, _site_versions  # noqa: E402
from backend.mapview import load_map_view  # noqa: E402
from backend.workspace import Workspace  # noqa: E402
from data.demo_drive import DriveConfig  # noqa: E402
from data.layout import make_site  # noqa: E402
from reconstruction.elements import map_elements  # noqa: E402


def _score_walls(walls: list[np.ndarray], true: np.ndarray, surface_xy: np.ndarray) -> tuple[list[dict], float, float]:
    rows = []
    for a, b in walls:
        d = (b - a) / np.linalg.norm(b - a)
        best = None
        for p, q in true:
            e = (q - p) / np.linalg.norm(q - p)
            n = np.array([-e[1], e[0]])
            offset = (abs((a - p) @ n) + abs((b - p) @ n)) / 2
            t = np.sort([(a - p) @ e, (b - p) @ e])
            beside = max(0.0, min(t[1], np.linalg.norm(q - p)) - max(t[0], 0.0)) / np.linalg.norm(b - a)
            key = (beside < 0.5, offset)  # the true wall it lies along, then the nearest
            if best is None or key < best[0]:
                best = key, offset, float(np.degrees(np.arccos(min(1.0, abs(float(d @ e))))))
        rows.append({"length_m": round(float(np.linalg.norm(b - a)), 3), "offset_m": round(best[1], 4),
                     "angle_deg": round(best[2], 3)})
    from scipy.spatial import cKDTree

    tree = cKDTree(surface_xy)
    covered = total = seen_covered = seen = 0.0
    for p, q in true:
        length = float(np.linalg.norm(q - p))
        s = np.linspace(0, 1, max(int(length / 0.02), 2))
        pts = p + s[:, None] * (q - p)
        near = np.zeros(len(pts), bool)
        for a, b in walls:
            ab = b - a
            t = np.clip(((pts - a) @ ab) / (ab @ ab), 0, 1)
            near |= np.linalg.norm(pts - (a + t[:, None] * ab), axis=1) <= 0.1
        step = length / len(pts)
        looked = tree.query(pts, distance_upper_bound=0.1)[0] <= 0.1  # the map has surface there
        covered += near.sum() * step
        total += length
        seen_covered += (near & looked).sum() * step
        seen += looked.sum() * step
    return rows, covered / total, seen_covered / max(seen, 1e-9)


def _inside(objects: list, obstacles: dict, gt_from_map: tuple) -> int:
    """How many true obstacles' footprint centres lie in an object's outline (within 5 cm)."""
    from shapely.geometry import Point, Polygon

    s, R, t = gt_from_map
    outlines = [Polygon([((s * R @ np.r_[xy, 0.0]) + t)[:2] for xy in o.outline]).buffer(0.05) for o in objects]
    return sum(any(poly.contains(Point(spec[3].x, spec[3].y)) for poly in outlines) for spec in obstacles.values())


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("workspace", type=Path)
    ap.add_argument("--site", default="demo")
    args = ap.parse_args()
    ws = Workspace(args.workspace)
    out = {"site": args.site, "versions": {}}
    for version, source in _site_versions(ws, args.site):
        site = json.loads((source.parent / "site.json").read_text())
        layout = make_site(DriveConfig(**site["config"])).layout
        true = np.array(layout.walls, float)
        s, R, t = _gt_from_map(ws, args.site, version, source)
        mesh = load_map_view(ws, args.site, version).mesh
        found = map_elements(mesh)
        def to_gt(xy, s=s, R=R, t=t):
            return ((s * R @ np.r_[xy, 0.0]) + t)[:2]
        gt = mesh.xyz[::4] @ (s * R).T + t
        standing = gt[(gt[:, 2] > 0.3) & (gt[:, 2] < 2.0), :2]
        rows, cover, seen_cover = _score_walls([(to_gt(w.start), to_gt(w.end)) for w in found.walls], true, standing)
        out["versions"][version] = {
            "walls": rows, "true_walls": len(true), "true_wall_length_m": round(float(np.linalg.norm(
                true[:, 1] - true[:, 0], axis=1).sum()), 2), "true_wall_length_covered": round(cover, 3),
            "seen_wall_length_covered": round(seen_cover, 3),
            "max_offset_m": max((r["offset_m"] for r in rows), default=None),
            "max_angle_deg": max((r["angle_deg"] for r in rows), default=None),
            "slab_area_m2": [round(x.area * s * s, 2) for x in found.slabs],
            "objects": len(found.obstacles), "true_obstacles": len(layout.obstacles[version]),
            "true_obstacles_in_an_object": _inside(found.obstacles, layout.obstacles[version], (s, R, t)),
            "wall_vertices_on_no_wall": found.wall_vertices_unplaced}
    print(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
