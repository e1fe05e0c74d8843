"""Synthetic sites with known changes: the fixed demo, or a random floor plan and remodel.

:func:`random_site` draws, from a seed, corridors of random width and length with left and
right turns, a room at the end (and often a side room behind a door), pictures, obstacles of
every kind (boxes, bins, chairs, desks, open shelves, steel frames), and a remodel between
``v1`` and ``v2`` (obstacles removed, moved and added). The two drives differ: ``v2`` starts
further along (the start of the corridor is behind it) and turns to one side of the room at the
end, so some changes stand where one of the two drives never looked.

:func:`observe_changes` measures, from the rendered ground-truth depth of both drives, what each
drive saw of each change, and from that the change a perfect detector would report
(``expected``: the change, ``removed`` / ``added`` for half-seen moves, or ``unobserved``).
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import trimesh
from scipy import ndimage
from scipy.spatial import cKDTree

from data.paths import RoundedPath
from data.scene import DEMO_LAYOUT, Placement, SiteLayout, build_site

#: Grid of the random floor plans (m): widths, lengths and walls are multiples of it.
GRID_M = 0.25
#: Seen-grid cell (m) of :func:`seen_grid`.
SEEN_CELL_M = 0.1

_DIRS = ((1, 0), (0, 1), (-1, 0), (0, -1))


@dataclass(frozen=True)
class SyntheticSite:
    """A site layout and the path each version's drive follows."""

    layout: SiteLayout
    paths: dict[str, RoundedPath]

    @property
    def name(self) -> str:
        return self.layout.name


def make_site(cfg) -> SyntheticSite:
    """The site of a :class:`~data.demo_drive.DriveConfig`: the demo, or ``random_site(cfg.seed)``."""
    if cfg.layout == "demo":
        from data.demo_drive import DEMO_PATH

        return SyntheticSite(DEMO_LAYOUT, {v: DEMO_PATH for v in DEMO_LAYOUT.versions})
    if cfg.layout == "random":
        return random_site(cfg.seed)
    raise ValueError(f"unknown layout {cfg.layout!r}; expected 'demo' or 'random'")


class _Retry(Exception):
    """This draw does not fit (runs overlap, no room for an obstacle): draw again."""


def random_site(seed: int) -> SyntheticSite:
    """A random site drawn from ``seed`` (the same seed gives the same site); see module doc."""
    rng = np.random.default_rng([seed, 20261221])
    for _ in range(200):
        try:
            return _draw(rng, f"random-{seed}")
        except _Retry:
            continue
    raise RuntimeError(f"no random layout fits for seed {seed}")


def _snap(x: float) -> float:
    return round(x / GRID_M) * GRID_M


def _rect(p: np.ndarray, q: np.ndarray, half_width: float) -> tuple[float, float, float, float]:
    """Axis-aligned rectangle around the axis-aligned segment p-q, ``half_width`` to each side."""
    lo, hi = np.minimum(p, q), np.maximum(p, q)
    horizontal = abs(q[0] - p[0]) > abs(q[1] - p[1])
    if horizontal:
        return (lo[0], lo[1] - half_width, hi[0], hi[1] + half_width)
    return (lo[0] - half_width, lo[1], hi[0] + half_width, hi[1])


def _overlaps(a, b, margin: float) -> bool:
    return a[0] < b[2] + margin and b[0] < a[2] + margin and a[1] < b[3] + margin and b[1] < a[3] + margin


def _draw(rng: np.random.Generator, name: str) -> SyntheticSite:
    runs = int(rng.integers(2, 4))
    h = 0
    p = np.zeros(2)
    widths = [_snap(rng.uniform(1.5, 2.75)) for _ in range(runs)]
    lengths = [_snap(rng.uniform(3.5, 6.0)) for _ in range(runs)]
    rects: list[tuple[tuple, str, str]] = []  # (rect, region, material)
    corners = [p.copy()]
    for k in range(runs):
        d = np.array(_DIRS[h], float)
        start = p - d * (1.0 if k == 0 else widths[k - 1] / 2)
        end = p + d * lengths[k]
        ext = end + d * (widths[k + 1] / 2 if k + 1 < runs else 0.0)
        r = _rect(start, ext, widths[k] / 2)
        if any(_overlaps(r, old, 1.0) for old, *_ in rects[:-1]):
            raise _Retry
        rects.append((r, f"corridor_{k + 1}", ("tiles", "tiles_diagonal")[k % 2]))
        p = end
        corners.append(p.copy())
        if k + 1 < runs:
            h = (h + (1 if rng.random() < 0.5 else 3)) % 4
    d = np.array(_DIRS[h], float)
    perp = np.array([-d[1], d[0]])
    depth, width = _snap(rng.uniform(5.0, 8.0)), _snap(rng.uniform(4.5, 7.5))
    offset = _snap(rng.uniform(-(width - widths[-1]) / 2, (width - widths[-1]) / 2))
    room = _rect(p + offset * perp, p + offset * perp + depth * d, width / 2)
    if any(_overlaps(room, old, 1.0) for old, *_ in rects[:-1]):
        raise _Retry
    rects.append((room, "room", "stripes"))
    doors = []
    if rng.random() < 0.6:  # a side room behind a door off one of the corridors
        k = int(rng.integers(0, runs))
        a, b = corners[k], corners[k + 1]
        dk = (b - a) / np.linalg.norm(b - a)
        side = 1 if rng.random() < 0.5 else -1
        pk = np.array([-dk[1], dk[0]]) * side
        along = _snap(rng.uniform(2.5, max(2.5, min(4.5, float(np.linalg.norm(b - a)) - 1.0))))
        deep = _snap(rng.uniform(2.5, 3.5))
        mid = a + dk * float(np.linalg.norm(b - a)) / 2
        wall_line = mid + pk * (widths[k] / 2 + GRID_M)
        side_room = _rect(wall_line + pk * deep / 2 - dk * along / 2, wall_line + pk * deep / 2 + dk * along / 2,
                          deep / 2)
        if not any(_overlaps(side_room, old, 0.25) for i, (old, *_) in enumerate(rects) if i != k):
            rects.append((side_room, "side_room", "tiles"))
            doors.append((_rect(mid + pk * widths[k] / 2, wall_line, 0.5), rects[k][1]))
    free, region, origin = _rasterize(rects, doors)
    walls = _walls(free, origin)
    floors = _floors(free, region, origin, rects)
    # Paths: v1 from the start to the middle of the room; v2 from further along, then to one side.
    end1 = p + offset * perp * 0.5 + d * depth * 0.55
    path1 = RoundedPath(tuple(map(tuple, corners[:-1])) + (tuple(p), tuple(end1)), radius=1.0)
    start2, _ = path1.pose(2.5)
    side = 1 if rng.random() < 0.5 else -1
    room_entry = p + offset * perp * 0.5 + d * depth * 0.35
    lateral = side * offset / 2 + width / 2 - 1.0  # from the room's entry point to 1 m before its side wall
    if lateral < 1.2:
        side = -side
        lateral = side * offset / 2 + width / 2 - 1.0
    end2 = room_entry + side * perp * lateral
    path2 = RoundedPath((tuple(start2),) + tuple(map(tuple, corners[1:-1])) + (tuple(p), tuple(room_entry), tuple(end2)),
                        radius=1.0)
    obstacles = _obstacles(rng, free, origin, path1, path2)
    pictures = _pictures(rng, walls)
    layout = SiteLayout(name, floors, walls, obstacles, pictures)
    return SyntheticSite(layout, {"v1": path1, "v2": path2})


def _rasterize(rects, doors) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The free-space grid (ny, nx) bool, each cell's region index (-1 none), the grid origin."""
    allr = np.array([r for r, *_ in rects] + [r for r, _ in doors])
    origin = allr[:, :2].min(axis=0) - 2 * GRID_M
    top = allr[:, 2:].max(axis=0) + 2 * GRID_M
    nx, ny = (np.ceil((top - origin) / GRID_M)).astype(int)
    xs = origin[0] + (np.arange(nx) + 0.5) * GRID_M
    ys = origin[1] + (np.arange(ny) + 0.5) * GRID_M
    X, Y = np.meshgrid(xs, ys)
    region = np.full((ny, nx), -1, int)
    names = [n for _, n, _ in rects]
    for i, (r, *_rest) in reversed(list(enumerate(rects))):
        region[(X > r[0]) & (X < r[2]) & (Y > r[1]) & (Y < r[3])] = i
    for r, owner in doors:
        region[(X > r[0]) & (X < r[2]) & (Y > r[1]) & (Y < r[3])] = names.index(owner)
    return region >= 0, region, origin


def _walls(free: np.ndarray, origin: np.ndarray) -> list:
    """Maximal straight wall segments along the free grid's boundary, free space on their left."""
    pad = np.pad(free, 1)
    segs = []
    g = GRID_M
    # Horizontal edges between rows j-1 and j of pad (y = origin + (j - 1) g).
    for j in range(1, pad.shape[0]):
        below, above = pad[j - 1], pad[j]
        for want, forward in ((below & ~above, False), (~below & above, True)):  # free below: run -x
            cols = np.flatnonzero(want)
            for run in np.split(cols, np.flatnonzero(np.diff(cols) > 1) + 1) if len(cols) else []:
                x0, x1 = origin[0] + (run[0] - 1) * g, origin[0] + run[-1] * g
                y = origin[1] + (j - 1) * g
                segs.append(((x0, y), (x1, y)) if forward else ((x1, y), (x0, y)))
    for i in range(1, pad.shape[1]):
        left, right = pad[:, i - 1], pad[:, i]
        for want, forward in ((left & ~right, True), (~left & right, False)):  # free on the -x side: run +y
            rows = np.flatnonzero(want)
            for run in np.split(rows, np.flatnonzero(np.diff(rows) > 1) + 1) if len(rows) else []:
                y0, y1 = origin[1] + (run[0] - 1) * g, origin[1] + run[-1] * g
                x = origin[0] + (i - 1) * g
                segs.append(((x, y0), (x, y1)) if forward else ((x, y1), (x, y0)))
    return [((float(a[0]), float(a[1])), (float(b[0]), float(b[1]))) for a, b in segs]


def _floors(free, region, origin, rects) -> dict:
    """Each region's floor as rectangles (runs of cells merged along rows, then down columns)."""
    out: dict[str, tuple[list, str]] = {}
    g = GRID_M
    for i, (_, name, material) in enumerate(rects):
        cells = region == i
        boxes: dict[tuple[int, int], list[int]] = {}  # (col0, col1) -> [row0, row1] of the open box
        done = []
        for j in range(cells.shape[0]):
            cols = np.flatnonzero(cells[j])
            runs = {(int(r[0]), int(r[-1]) + 1) for r in np.split(cols, np.flatnonzero(np.diff(cols) > 1) + 1)} if len(cols) else set()
            for key in list(boxes):
                if key not in runs:
                    done.append((key, boxes.pop(key)))
            for key in runs:
                if key in boxes:
                    boxes[key][1] = j + 1
                else:
                    boxes[key] = [j, j + 1]
        done += list(boxes.items())
        out[name] = ([(float(origin[0] + c0 * g), float(origin[1] + r0 * g), float(origin[0] + c1 * g),
                       float(origin[1] + r1 * g)) for (c0, c1), (r0, r1) in done], material)
    return out


#: Obstacle types of random sites: builder -> (kind, material, footprint radius in m).
_TYPES = {
    "box": ("solid", "cardboard"), "bin": ("solid", "plastic"), "chair": ("sparse", "metal"),
    "desk": ("sparse", "wood"), "shelf": ("sparse", "wood"), "frame": ("sparse", "metal"),
}


def _random_obstacle(rng: np.random.Generator) -> tuple[tuple, float]:
    """(builder name, *args) and its footprint radius (m)."""
    builder = str(rng.choice(list(_TYPES)))
    if builder == "box":
        size = (round(rng.uniform(0.35, 0.8), 2), round(rng.uniform(0.35, 0.8), 2), round(rng.uniform(0.4, 1.0), 2))
        return ("box", size), math.hypot(size[0], size[1]) / 2
    if builder == "bin":
        r = round(rng.uniform(0.15, 0.28), 2)
        return ("bin", r, round(rng.uniform(0.5, 0.8), 2)), r
    return (builder,), {"chair": 0.33, "desk": 0.68, "shelf": 0.64, "frame": 0.52}[builder]


def _obstacles(rng, free, origin, path1: RoundedPath, path2: RoundedPath) -> dict:
    wall_dist = ndimage.distance_transform_edt(free) * GRID_M - GRID_M / 2
    cells = np.argwhere(free)
    line1, line2 = path1.polyline(0.1), path2.polyline(0.1)
    tree = cKDTree(np.vstack([line1, line2]))
    tree1 = cKDTree(line1)
    views = {}
    for key, path in (("v1", path1), ("v2", path2)):
        poses = [path.pose(s) for s in np.arange(0.0, path.length, 0.25)]
        views[key] = (np.array([q for q, _ in poses]), np.array([h for _, h in poses]))

    def in_view(xy: np.ndarray, key: str) -> int:
        """How many camera positions (every 0.25 m) have ``xy`` 0.8-4.5 m ahead within 27 degrees."""
        pos, heading = views[key]
        rel = xy - pos
        dist = np.linalg.norm(rel, axis=1)
        bearing = np.abs(np.remainder(np.arctan2(rel[:, 1], rel[:, 0]) - heading + np.pi, 2 * np.pi) - np.pi)
        return int(((dist > 0.8) & (dist < 4.5) & (bearing < np.radians(27))).sum())

    def place(radius: float, near: np.ndarray | None = None, within=(0.0, 1e9), start_zone: bool = False,
              taken=(), seen_by=("v1",)) -> Placement:
        for _ in range(600):
            if near is None:
                j, i = cells[rng.integers(len(cells))]
                xy = origin + (np.array([i, j]) + rng.uniform(0, 1, 2)) * GRID_M
            else:
                a, dist = rng.uniform(0, 2 * math.pi), rng.uniform(*within)
                xy = near + dist * np.array([math.cos(a), math.sin(a)])
            ci, cj = ((xy - origin) / GRID_M).astype(int)
            if not (0 <= cj < free.shape[0] and 0 <= ci < free.shape[1]) or not free[cj, ci]:
                continue
            if wall_dist[cj, ci] < radius + 0.1 or tree.query(xy)[0] < radius + 0.4:
                continue
            if tree.query(xy)[0] > 2.6:  # out of the drives' sight
                continue
            if start_zone and tree1.query(xy)[1] * 0.1 > 2.0:
                continue
            if any(math.hypot(xy[0] - q.x, xy[1] - q.y) < radius + r + 0.3 for q, r in taken):
                continue
            if any(in_view(xy, key) < 3 for key in seen_by):
                continue
            return Placement(round(float(xy[0]), 3), round(float(xy[1]), 3), round(float(rng.uniform(-math.pi, math.pi)), 3))
        raise _Retry

    v1: dict[str, tuple] = {}
    radius: dict[str, float] = {}
    taken: list[tuple[Placement, float]] = []
    counts: dict[str, int] = {}
    n1 = int(rng.integers(6, 9))
    for k in range(n1):
        spec, r = _random_obstacle(rng)
        counts[spec[0]] = counts.get(spec[0], 0) + 1
        name = f"{spec[0]}_{counts[spec[0]]}"
        pl = place(r, start_zone=k == 0, taken=taken)
        kind, material = _TYPES[spec[0]]
        v1[name] = (kind, material, spec, pl)
        radius[name] = r
        taken.append((pl, r))
    names = list(v1)
    order = [names[0]] + list(rng.permutation(names[1:]))
    n_removed, n_moved, n_added = int(rng.integers(1, 3)), int(rng.integers(1, 3)), int(rng.integers(1, 3))
    removed, moved = order[:n_removed], order[n_removed:n_removed + n_moved]
    v2 = {k: v for k, v in v1.items() if k not in removed}
    taken2 = [(v1[k][3], radius[k]) for k in v2 if k not in moved]
    for name in moved:
        kind, material, spec, pl = v1[name]
        new = place(radius[name], near=np.array([pl.x, pl.y]), within=(1.2, 4.0), taken=taken2, seen_by=("v1", "v2"))
        v2[name] = (kind, material, spec, new)
        taken2.append((new, radius[name]))
    for _ in range(n_added):
        spec, r = _random_obstacle(rng)
        counts[spec[0]] = counts.get(spec[0], 0) + 1
        name = f"{spec[0]}_{counts[spec[0]]}"
        pl = place(r, taken=taken2 + [(v1[k][3], radius[k]) for k in removed], seen_by=("v2",))
        kind, material = _TYPES[spec[0]]
        v2[name] = (kind, material, spec, pl)
        taken2.append((pl, r))
    return {"v1": v1, "v2": v2}


def _pictures(rng, walls) -> dict:
    long_walls = [w for w in walls if math.dist(*w) >= 2.5]
    out = {}
    for k in range(min(2, len(long_walls))):
        (ax, ay), (bx, by) = long_walls[int(rng.integers(len(long_walls)))]
        d = np.array([bx - ax, by - ay]) / math.dist((ax, ay), (bx, by))
        n = np.array([-d[1], d[0]])  # into the free space
        mid = np.array([(ax + bx) / 2, (ay + by) / 2])
        p, q = mid - d * 0.6, mid + d * 0.6 + n * 0.02
        lo, hi = np.minimum(p, q), np.maximum(p, q)
        z0 = round(float(rng.uniform(0.9, 1.2)), 2)
        out[f"picture_{k + 1}"] = ((float(lo[0]), float(lo[1]), float(hi[0]), float(hi[1])), (z0, z0 + 0.8))
    return out


# -- what the drives saw -----------------------------------------------------------------------------
@dataclass
class DriveDepth:
    """A rendered drive's ground truth: per frame K (3, 3), cam_from_world (4, 4), depth (H, W) m."""

    K: np.ndarray
    cam_from_world: list[np.ndarray]
    depth: list[np.ndarray]

    @classmethod
    def read(cls, folder: Path) -> DriveDepth:
        drive = json.loads((folder / "drive.json").read_text())
        poses, depths = [], []
        for rec in drive["frames"]:
            T = np.eye(4)
            T[:3] = np.asarray(rec["cam_from_world"], float)
            poses.append(T)
            stem = rec["color"].replace(".color.png", "")
            depths.append(cv2.imread(str(folder / f"{stem}.depth.png"), cv2.IMREAD_UNCHANGED).astype(np.float32) / 1000)
        return cls(np.asarray(drive["K"], float), poses, depths)

    def looks(self, points: np.ndarray, tol_m: float = 0.05) -> tuple[np.ndarray, np.ndarray]:
        """(N,) bool each: some frame saw the world point itself (its depth within ``tol_m``), and
        some frame saw beyond it (the point's place is free in this drive)."""
        seen = np.zeros(len(points), bool)
        through = np.zeros(len(points), bool)
        for T, depth in zip(self.cam_from_world, self.depth):
            pc = points @ T[:3, :3].T + T[:3, 3]
            z = pc[:, 2]
            ok = z > 0.05
            uv = (pc[ok] / z[ok, None]) @ self.K.T
            u, v = np.floor(uv[:, 0]).astype(int), np.floor(uv[:, 1]).astype(int)
            h, w = depth.shape
            inside = (u >= 0) & (u < w) & (v >= 0) & (v < h)
            idx = np.flatnonzero(ok)[inside]
            d = depth[v[inside], u[inside]]
            seen[idx] |= (d > 0) & (np.abs(d - z[idx]) <= tol_m)
            through[idx] |= d > z[idx] + tol_m
        return seen, through


def _footprint(mesh: trimesh.Trimesh) -> list[float]:
    lo, hi = mesh.bounds
    return [float(lo[0]), float(lo[1]), float(hi[0]), float(hi[1])]


def observe_changes(changes: list[dict], layout: SiteLayout, dir_a: Path, dir_b: Path, samples: int = 600,
                    min_seen: float = 0.1, min_looked: float = 0.2) -> list[dict]:
    """The changes with what the drives saw of them, from both drives' rendered depth.

    For the ``from`` side of a change (a removal, or where a moved object was): ``seen_a``, the
    share of the object's surface (``samples`` points) that drive A saw, and ``looked_b``, the
    share whose place drive B saw beyond (free); the ``to`` side the other way round. A side is
    observed when ``seen >= min_seen`` and ``looked >= min_looked``. ``expected`` is the change
    a detector can report from what was seen: the change itself, ``removed`` / ``added`` for a
    move seen on one side only, or ``unobserved``. Footprints are (x0, y0, x1, y1) in metres.
    """
    a_objs = {o.name: o for o in build_site("v1", layout)}
    b_objs = {o.name: o for o in build_site(layout.versions[-1], layout)}
    drive_a, drive_b = DriveDepth.read(dir_a), DriveDepth.read(dir_b)

    def side(mesh: trimesh.Trimesh, own: DriveDepth, other: DriveDepth, seed: int) -> tuple[float, float]:
        """Share of the object's surface its own drive saw, and share whose place the other saw beyond."""
        pts, _ = trimesh.sample.sample_surface(mesh, samples, seed=seed)
        seen, _ = own.looks(pts)
        _, through = other.looks(pts)
        return float(seen.mean()), float(through.mean())

    out = []
    for k, ch in enumerate(changes):
        ch = dict(ch)
        sides = {}
        if ch["change"] in ("removed", "moved"):
            mesh = a_objs[ch["object"]].mesh
            sides["from"] = side(mesh, drive_a, drive_b, k)
            ch["footprint_from"] = _footprint(mesh)
        if ch["change"] in ("added", "moved"):
            mesh = b_objs[ch["object"]].mesh
            sides["to"] = side(mesh, drive_b, drive_a, k)
            ch["footprint_to"] = _footprint(mesh)
        ok = {s: seen >= min_seen and looked >= min_looked for s, (seen, looked) in sides.items()}
        ch["observed"] = {s: {"seen": round(v[0], 3), "looked_other": round(v[1], 3), "observed": ok[s]}
                          for s, v in sides.items()}
        if ch["change"] == "moved":
            ch["expected"] = ("moved" if ok["from"] and ok["to"] else "removed" if ok["from"]
                              else "added" if ok["to"] else "unobserved")
        else:
            ch["expected"] = ch["change"] if all(ok.values()) else "unobserved"
        out.append(ch)
    return out


@dataclass
class SeenGrid:
    """The floor-plan cells a drive saw something in (below 2 m): (ny, nx) bool, cell ``cell_m``,
    cell (0, 0)'s corner at ``origin`` (x, y) metres."""

    origin: np.ndarray
    cell_m: float
    seen: np.ndarray

    def save(self, path: Path) -> None:
        np.savez_compressed(path, origin=self.origin, cell_m=self.cell_m, seen=self.seen)

    @classmethod
    def load(cls, path: Path) -> SeenGrid:
        with np.load(path) as z:
            return cls(z["origin"], float(z["cell_m"]), z["seen"])

    def share_seen(self, box: list[float] | np.ndarray) -> float:
        """Share of the cells of the footprint (x0, y0, x1, y1) that were seen (0 outside)."""
        x0, y0, x1, y1 = box
        i0, j0 = np.floor((np.array([x0, y0]) - self.origin) / self.cell_m).astype(int)
        i1, j1 = np.floor((np.array([x1, y1]) - self.origin) / self.cell_m).astype(int)
        ii, jj = np.meshgrid(np.arange(i0, i1 + 1), np.arange(j0, j1 + 1))
        inside = (ii >= 0) & (jj >= 0) & (ii < self.seen.shape[1]) & (jj < self.seen.shape[0])
        hits = np.zeros(ii.shape, bool)
        hits[inside] = self.seen[jj[inside], ii[inside]]
        return float(hits.mean())


def seen_grid(folder: Path, stride: int = 2) -> SeenGrid:
    """The :class:`SeenGrid` of a rendered drive (every ``stride``-th pixel of its depth)."""
    drive = DriveDepth.read(folder)
    pts = []
    for T, depth in zip(drive.cam_from_world, drive.depth):
        d = depth[::stride, ::stride]
        h, w = depth.shape
        vv, uu = np.mgrid[0:h:stride, 0:w:stride] + 0.5
        ok = d > 0
        rays = np.stack([uu[ok], vv[ok], np.ones(ok.sum())], axis=1) @ np.linalg.inv(drive.K).T
        pc = rays * d[ok, None]
        pw = (pc - T[:3, 3]) @ T[:3, :3]
        pts.append(pw[pw[:, 2] < 2.0, :2])
    xy = np.vstack(pts)
    origin = np.floor(xy.min(axis=0)) - 1.0
    idx = np.floor((xy - origin) / SEEN_CELL_M).astype(int)
    shape = idx.max(axis=0) + 2
    seen = np.zeros((shape[1], shape[0]), bool)
    seen[idx[:, 1], idx[:, 0]] = True
    return SeenGrid(origin, SEEN_CELL_M, seen)
