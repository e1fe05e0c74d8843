"""Building elements in a fused map, as BIM tools model them: floor slabs, walls, and the
objects standing on the floor.

- **Slab**: the floor-labelled vertices rasterised on a grid seen from above, gaps closed, and
  each connected region's outline (holes filled: the floor under an object standing on it was
  not seen, but it is there). Its top is the floor, z = 0; its thickness is nominal.
- **Wall**: each straight stretch of the wall-labelled surface
  (:func:`perception.walls.wall_stretches`): its two ends, the side it was seen from, and the
  height it was seen to (a low camera rarely sees a wall's top); its thickness is nominal,
  behind the face that was seen.
- **Surface**: each connected piece of the obstacle-labelled mesh that stands on the floor,
  with its own triangles, and the rest of the map ("other": ceiling, clutter, obstacle-labelled
  pieces that float or hardly rise) as one surface.

Every element has a ``key`` ("slab-0", "wall-3", "obstacle-12", "other-0") that is the same for
the same map: the elements are found seeded and in an order fixed by the map itself. World
frame: Z up, floor at z = 0, metres.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from backend.plyio import PlyMap
from perception.labels import Label
from perception.walls import WallConfig, wall_stretches


@dataclass(frozen=True)
class ElementConfig:
    """Settings of :func:`map_elements`. Lengths in metres."""

    grid_m: float = 0.05  #: the floor's raster, seen from above
    close_m: float = 0.2  #: gaps in the seen floor narrower than this are closed
    min_slab_area_m2: float = 0.5  #: smaller floor regions make no slab
    outline_tolerance_m: float = 0.05  #: a slab's outline follows the floor to within this
    slab_thickness_m: float = 0.2  #: nominal (a scan sees a slab's top only)
    #: Walls: planes of the wall-labelled surface, straight runs 0.5 m long without a gap of 0.3 m
    #: (a door splits a wall in two), within 4 cm of the plane, standing at least 0.3 m high.
    walls: WallConfig = WallConfig(min_length_m=0.5, max_gap_m=0.3, tolerance_m=0.04, min_height_m=0.02,
                                   max_height_m=100.0, min_span_m=0.3, lines=32, hypotheses=1000, min_points=100)
    wall_thickness_m: float = 0.1  #: nominal, behind the face that was seen
    #: A wall's seen face (its length by its seen height, in cells of ``face_cell_m``) has a
    #: vertex in at least this share of its cells: points of other things that happen to lie on
    #: one line for metres are not a wall.
    min_face_cover: float = 0.3
    face_cell_m: float = 0.1
    #: A stretch within this of a larger wall's plane, at most ``merge_deg`` off it and lying
    #: mostly beside it, is another layer of the same wall (a fused surface is a few cm thick).
    merge_m: float = 0.25
    merge_deg: float = 10.0
    #: Cameras do not see through walls: a stretch with more than ``max_behind`` as many map
    #: vertices (``behind_heights_m`` high) as its own in the band ``behind_m`` behind it is a surface in front
    #: of another (an object's side, stereo's smear between an object and the wall behind it).
    #: The band starts past a partition's thickness, so a wall seen from both sides stays two walls.
    behind_m: tuple[float, float] = (0.25, 0.75)
    max_behind: float = 0.2
    behind_heights_m: tuple[float, float] = (0.3, 2.0)
    #: A stretch shorter than ``short_m`` is a wall only when seen to ``tall_m``: shorter, lower
    #: planes are furniture's (desks and open shelves 1.2 m wide, steel frames 0.9 m, up to 1.8 m high).
    short_m: float = 1.3
    tall_m: float = 2.0
    #: Two walls at least 45 degrees apart whose ends lie this near where their planes cross meet
    #: there (a corner: the RANSAC gives the corner's points to one of them).
    join_m: float = 0.3
    min_surface_faces: int = 100  #: an obstacle has at least this many triangles ...
    min_surface_size_m: float = 0.1  #: ... and is at least this large across ...
    #: ... and stands on the floor, its lowest point at most this high; a piece that floats (a
    #: patch of a wall that the label rules left "obstacle", a shelf on a wall) is "other" ...
    max_base_m: float = 0.3
    #: ... as is one that rises no higher than this (the smear of a wall's foot, where stereo
    #: blurs the corner between the floor and the wall).
    min_top_m: float = 0.2
    join_gap_m: float = 0.05  #: parts of an object this near each other are one object
    #: Walls this close (degrees) to square with the site's main direction (the length-weighted
    #: direction, modulo 90 degrees, of the walls square with the longest) are turned square about
    #: their middles: buildings are mostly built square, and a short wall's fit is uncertain.
    square_deg: float = 3.0


@dataclass
class Element:
    """What every element has. ``outline`` (K, 2) is its footprint seen from above (world x, y)."""

    key: str
    label: Label
    confidence: float  #: the mean label confidence of its vertices, 0..1
    vertices: int  #: map vertices it was made from
    outline: np.ndarray
    z_min: float
    z_max: float


@dataclass
class Slab(Element):
    """A floor region: ``outline`` its boundary (counter-clockwise), top at z = 0."""

    thickness: float = 0.2
    area: float = 0.0  #: m², the outline's


@dataclass
class Wall(Element):
    """A straight wall from ``start`` to ``end`` (2,) on the face that was seen; ``inward`` (2,)
    the unit direction from that face into the wall; it stands from z_min (the floor) to z_max."""

    start: np.ndarray = field(default_factory=lambda: np.zeros(2))
    end: np.ndarray = field(default_factory=lambda: np.zeros(2))
    inward: np.ndarray = field(default_factory=lambda: np.zeros(2))
    thickness: float = 0.1

    @property
    def length(self) -> float:
        return float(np.linalg.norm(self.end - self.start))


@dataclass
class Surface(Element):
    """A piece of the map's own surface: ``xyz`` (V, 3), ``rgb`` (V, 3) uint8, ``faces`` (F, 3)
    indices into them."""

    xyz: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    rgb: np.ndarray = field(default_factory=lambda: np.zeros((0, 3), np.uint8))
    faces: np.ndarray = field(default_factory=lambda: np.zeros((0, 3), np.int64))


@dataclass
class MapElements:
    """A map's elements, and what of its surface none of them carries."""

    slabs: list[Slab]
    walls: list[Wall]
    obstacles: list[Surface]
    other: list[Surface]
    wall_vertices_unplaced: int  #: wall-labelled vertices on no wall's plane
    obstacle_faces_dropped: int  #: obstacle triangles in pieces too small to be an element

    def all(self) -> list[Element]:
        return [*self.slabs, *self.walls, *self.obstacles, *self.other]


def face_labels(mesh: PlyMap) -> np.ndarray:
    """(F,) a face's label: its vertices' majority (else its first vertex's)."""
    lab = mesh.labels[mesh.faces]
    return np.where(lab[:, 1] == lab[:, 2], lab[:, 1], lab[:, 0])


def map_elements(mesh: PlyMap, cfg: ElementConfig = ElementConfig()) -> MapElements:
    """The slabs, walls and surfaces of a fused map ``mesh`` (world frame, with faces)."""
    faces = mesh.faces if mesh.faces is not None else np.zeros((0, 3), np.int64)
    flab = face_labels(mesh) if len(faces) else np.zeros(0, np.int64)
    slabs = _slabs(mesh, cfg)
    walls, unplaced = _walls(mesh, cfg)
    obstacles, dropped, floating = _surfaces(mesh, faces[flab == Label.OBSTACLE], "obstacle", Label.OBSTACLE, cfg)
    rest = np.vstack([faces[(flab != Label.OBSTACLE) & (flab != Label.FLOOR) & (flab != Label.WALL)], floating])
    other = [_surface(mesh, rest, "other-0", Label.OTHER)] if len(rest) else []
    return MapElements(slabs, walls, obstacles, other, unplaced, dropped)


def _slabs(mesh: PlyMap, cfg: ElementConfig) -> list[Slab]:
    import cv2

    floor = mesh.labels == Label.FLOOR
    if not floor.any():
        return []
    xy = mesh.xyz[floor, :2]
    origin = xy.min(axis=0) - 2 * cfg.close_m
    cell = np.floor((xy - origin) / cfg.grid_m).astype(np.int64)
    size = cell.max(axis=0) + int(np.ceil(2 * cfg.close_m / cfg.grid_m)) + 2
    grid = np.zeros((size[1], size[0]), np.uint8)  # rows: y, columns: x
    grid[cell[:, 1], cell[:, 0]] = 255
    k = max(int(round(cfg.close_m / cfg.grid_m)) | 1, 3)
    grid = cv2.morphologyEx(grid, cv2.MORPH_CLOSE, cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (k, k)))
    contours, _ = cv2.findContours(grid, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
    found = []
    for contour in contours:
        poly = cv2.approxPolyDP(contour, cfg.outline_tolerance_m / cfg.grid_m, True)[:, 0, :].astype(np.float64)
        # the contour runs through cells; cell (i, j) is centred at origin + (i + 0.5, j + 0.5) grid
        outline = origin + (poly + 0.5) * cfg.grid_m
        area = _area(outline)
        if abs(area) < cfg.min_slab_area_m2 or len(outline) < 3:
            continue
        if area < 0:
            outline = outline[::-1]
        mask = np.zeros_like(grid)
        cv2.drawContours(mask, [contour], 0, 255, -1)
        members = mask[cell[:, 1], cell[:, 0]] > 0  # the floor's vertices in this region
        conf = mesh.confidence[floor][members]
        found.append((abs(area), outline, int(members.sum()), float(conf.mean()) if len(conf) else 0.0))
    found.sort(key=lambda f: (-f[0], tuple(f[1].min(axis=0))))
    return [Slab(f"slab-{i}", Label.FLOOR, conf, n, outline, -cfg.slab_thickness_m, 0.0,
                 thickness=cfg.slab_thickness_m, area=area)
            for i, (area, outline, n, conf) in enumerate(found)]


def _area(poly: np.ndarray) -> float:
    """Signed area of a (K, 2) polygon (positive: counter-clockwise)."""
    x, y = poly[:, 0], poly[:, 1]
    return float(0.5 * (x @ np.roll(y, -1) - y @ np.roll(x, -1)))


def _walls(mesh: PlyMap, cfg: ElementConfig) -> tuple[list[Wall], int]:
    wall = np.flatnonzero(mesh.labels == Label.WALL)
    if not len(wall):
        return [], 0
    pts, normals = mesh.xyz[wall].astype(np.float64), mesh.normals[wall].astype(np.float64)
    stretches = wall_stretches(pts, cfg.walls, normals=normals)
    stride = 4  # every 4th vertex tells what lies behind a wall
    z_all = mesh.xyz[::stride, 2]
    low, high = cfg.behind_heights_m
    behind_xy = mesh.xyz[::stride, :2][(z_all > low) & (z_all < high)].astype(np.float64)
    placed = np.zeros(len(wall), bool)
    walls = []
    for s in stretches:
        z = pts[s.points, 2]
        top = float(np.percentile(z, 99.5))  # the height it was seen to (not an outlier's)
        if s.end - s.start < cfg.short_m and top < cfg.tall_m:
            continue
        along = np.floor((pts[s.points, :2] @ s.direction - s.start) / cfg.face_cell_m).astype(np.int64)
        up = np.floor(np.clip(z, 0, top) / cfg.face_cell_m).astype(np.int64)
        cells = (int(along.max()) + 1) * (int(up.max()) + 1)
        if len(np.unique(along * (up.max() + 1) + up)) < cfg.min_face_cover * cells:
            continue
        facing = float(np.mean(normals[s.points, :2] @ s.normal))  # the seen face points to the cameras
        inward = -s.normal if facing >= 0 else s.normal
        depth_behind = behind_xy @ inward - (s.normal * s.offset) @ inward
        along_behind = behind_xy @ s.direction
        hidden = ((depth_behind > cfg.behind_m[0]) & (depth_behind < cfg.behind_m[1]) &
                  (along_behind > s.start) & (along_behind < s.end)).sum() * stride
        if hidden > cfg.max_behind * len(s.points):
            continue
        placed[s.points] = True
        start, end = s.endpoints()
        conf = float(mesh.confidence[wall[s.points]].mean())
        walls.append(Wall("", Label.WALL, conf, len(s.points), np.zeros((0, 2)), 0.0, top, start=start, end=end, inward=inward,
                          thickness=cfg.wall_thickness_m))
    walls = _joined(_squared(_distinct(walls, cfg), cfg), cfg)
    walls.sort(key=lambda w: (-w.length, tuple(np.round(w.start, 3))))
    for i, w in enumerate(walls):
        w.key = f"wall-{i}"
    return walls, int((~placed).sum())


def _distinct(walls: list[Wall], cfg: ElementConfig) -> list[Wall]:
    """The walls without the layers of larger ones (see ``merge_m``), the most seen first."""
    kept: list[Wall] = []
    for w in sorted(walls, key=lambda w: (-w.vertices, tuple(np.round(w.start, 3)))):
        d = (w.end - w.start) / max(w.length, 1e-9)
        layer = False
        for k in kept:
            kd = (k.end - k.start) / max(k.length, 1e-9)
            if abs(float(d @ kd)) < np.cos(np.radians(cfg.merge_deg)):
                continue
            normal = np.array([-kd[1], kd[0]])
            off = np.abs((np.stack([w.start, w.end]) - k.start) @ normal)
            t = np.sort((np.stack([w.start, w.end]) - k.start) @ kd)
            beside = max(0.0, min(t[1], k.length) - max(t[0], 0.0)) / max(w.length, 1e-9)
            if off.max() <= cfg.merge_m and beside >= 0.5:
                layer = True
                break
        if not layer:
            kept.append(w)
    return kept


def _squared(walls: list[Wall], cfg: ElementConfig) -> list[Wall]:
    """The walls within ``square_deg`` of square with the site's main direction turned square
    about their middles (the seen face's side kept); the others as they are."""
    if not walls:
        return walls
    theta = np.array([np.arctan2(*(w.end - w.start)[::-1]) for w in walls])
    weight = np.array([w.length for w in walls])

    def off(main: float) -> np.ndarray:  # each wall's angle to the nearest square direction
        return (theta - main + np.pi / 4) % (np.pi / 2) - np.pi / 4

    # The main direction: from the longest wall's, the length-weighted mean of the walls near
    # square with it (walls at other angles do not pull it).
    main = float(theta[np.argmax(weight)])
    for _ in range(2):
        near = np.abs(off(main)) <= np.radians(cfg.square_deg)
        main += float(np.sum(weight[near] * off(main)[near]) / np.sum(weight[near]))
    for w, o in zip(walls, off(main)):
        if 0 < abs(o) <= np.radians(cfg.square_deg):
            c, s_ = np.cos(-o), np.sin(-o)
            R = np.array([[c, -s_], [s_, c]])
            mid = (w.start + w.end) / 2
            w.start, w.end = mid + R @ (w.start - mid), mid + R @ (w.end - mid)
            w.inward = R @ w.inward
    return walls


def _joined(walls: list[Wall], cfg: ElementConfig) -> list[Wall]:
    """The walls with each end moved to the corner it makes with another wall (see ``join_m``)."""
    for i, a in enumerate(walls):
        for b in walls[i + 1:]:
            da, db = (a.end - a.start) / max(a.length, 1e-9), (b.end - b.start) / max(b.length, 1e-9)
            cross = da[0] * db[1] - da[1] * db[0]
            if abs(cross) < np.sin(np.radians(45)):
                continue
            # a.start + s da = b.start + t db
            s = ((b.start - a.start)[0] * db[1] - (b.start - a.start)[1] * db[0]) / cross
            corner = a.start + s * da
            ea = 0 if np.linalg.norm(a.start - corner) <= np.linalg.norm(a.end - corner) else 1
            eb = 0 if np.linalg.norm(b.start - corner) <= np.linalg.norm(b.end - corner) else 1
            ends_a, ends_b = [a.start, a.end], [b.start, b.end]
            if np.linalg.norm(ends_a[ea] - corner) <= cfg.join_m and np.linalg.norm(ends_b[eb] - corner) <= cfg.join_m:
                for w, e in ((a, ea), (b, eb)):
                    if e == 0:
                        w.start = corner.copy()
                    else:
                        w.end = corner.copy()
    for w in walls:
        w.outline = np.array([w.start, w.end, w.end + w.inward * w.thickness, w.start + w.inward * w.thickness])
    return walls


def _surfaces(mesh: PlyMap, faces: np.ndarray, kind: str, label: Label, cfg: ElementConfig
              ) -> tuple[list[Surface], int, np.ndarray]:
    """The pieces of ``faces`` large enough to be elements and standing on the floor; the number
    of faces in pieces too small; the (K, 3) faces of the pieces that float or lie flat on the
    floor (``max_base_m``, ``min_top_m``).
    Triangles whose vertices lie within ``join_gap_m`` of each other (26-connected cells of that
    size) are one piece, so a chair's seat and its legs, which a fused mesh leaves apart, are one
    object."""
    if not len(faces):
        return [], 0, np.zeros((0, 3), np.int64)
    from scipy import ndimage

    used, inverse = np.unique(faces, return_inverse=True)
    local = inverse.reshape(-1, 3)
    cell = np.floor(mesh.xyz[used] / cfg.join_gap_m).astype(np.int64)
    cell -= cell.min(axis=0)
    grid = np.zeros(cell.max(axis=0) + 1, bool)
    grid[tuple(cell.T)] = True
    pieces_grid, _ = ndimage.label(grid, structure=np.ones((3, 3, 3), bool))
    comp = pieces_grid[tuple(cell.T)]
    face_comp = comp[local[:, 0]]
    order = np.argsort(face_comp, kind="stable")
    bounds = np.flatnonzero(np.diff(face_comp[order])) + 1
    pieces, dropped, floating = [], 0, [np.zeros((0, 3), np.int64)]
    for group in np.split(order, bounds):
        piece = faces[group]
        xyz = mesh.xyz[np.unique(piece)]
        if len(piece) < cfg.min_surface_faces or np.ptp(xyz, axis=0).max() < cfg.min_surface_size_m:
            dropped += len(piece)
        elif xyz[:, 2].min() > cfg.max_base_m or xyz[:, 2].max() < cfg.min_top_m:
            floating.append(piece)
        else:
            pieces.append(piece)
    # the largest first; ties by position: the same map gives the same keys
    pieces.sort(key=lambda p: (-len(p), tuple(np.round(mesh.xyz[p[:, 0]].min(axis=0), 3))))
    return [_surface(mesh, p, f"{kind}-{i}", label) for i, p in enumerate(pieces)], dropped, np.vstack(floating)


def _surface(mesh: PlyMap, faces: np.ndarray, key: str, label: Label) -> Surface:
    import cv2

    used, inverse = np.unique(faces, return_inverse=True)
    xyz = mesh.xyz[used].astype(np.float64)
    hull = cv2.convexHull(xyz[:, :2].astype(np.float32))[:, 0, :].astype(np.float64)
    return Surface(key, label, float(mesh.confidence[used].mean()), len(used), hull, float(xyz[:, 2].min()),
                   float(xyz[:, 2].max()), xyz=xyz, rgb=mesh.rgb[used], faces=inverse.reshape(-1, 3))


def touched(elements: list[Element], points: np.ndarray, near_m: float = 0.05) -> list[Element]:
    """The elements a drawing touches: the (N, 3) ``points`` (a polygon when N >= 3, else a line
    or a point; world frame) come within ``near_m`` of an element's outline seen from above,
    and their heights (within ``near_m``) overlap its own."""
    from shapely.geometry import LineString, Point, Polygon

    pts = np.asarray(points, float).reshape(-1, 3)
    if not len(pts):
        return []
    xy = [tuple(p) for p in pts[:, :2]]
    shape = Polygon(xy) if len(xy) >= 3 else LineString(xy) if len(xy) == 2 else Point(xy[0])
    if not shape.is_valid:
        shape = shape.buffer(0)  # a polygon drawn crossing itself
    shape = shape.buffer(near_m)
    lo, hi = pts[:, 2].min() - near_m, pts[:, 2].max() + near_m
    return [e for e in elements if e.z_max >= lo and e.z_min <= hi and len(e.outline) >= 3
            and shape.intersects(Polygon([tuple(p) for p in e.outline]).buffer(0))]
