"""Synthetic sites: a :class:`SiteLayout` (floors, walls, obstacles per version) and its meshes.

The fixed demo site (:data:`DEMO_LAYOUT`) is an L/T-shaped corridor opening into a hall;
:mod:`data.layout` draws random ones. World frame: Z up, metres, floor at z = 0. Every object
is a triangle mesh in world coordinates with one :class:`~perception.labels.Label` and one
material name (see :mod:`data.textures`). Version ``v2`` is a remodel of ``v1``: some obstacles
moved, some removed, some added; :func:`site_changes` lists the differences.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

import numpy as np
import trimesh

from perception.labels import Label

CEILING_Z = 2.8
WALL_THICKNESS = 0.1

#: Free space as the union of axis-aligned rectangles (x0, y0, x1, y1), with its floor material.
ROOMS: dict[str, tuple[tuple[float, float, float, float], str]] = {
    "corridor": ((0.0, -1.0, 6.0, 1.0), "tiles"),
    "junction": ((6.0, -4.0, 8.0, 5.0), "tiles_diagonal"),
    "hall": ((3.0, 5.0, 12.0, 13.0), "stripes"),
}

#: The boundary of the union of ROOMS, counter-clockwise (free space on the left of each wall).
WALL_OUTLINE: list[tuple[float, float]] = [
    (0, -1), (6, -1), (6, -4), (8, -4), (8, 5), (12, 5), (12, 13),
    (3, 13), (3, 5), (6, 5), (6, 1), (0, 1),
]

ObjectKind = Literal["structure", "solid", "sparse", "picture"]


@dataclass(frozen=True)
class Placement:
    """Where an obstacle stands: centre of its footprint on the floor (m) and yaw (rad)."""

    x: float
    y: float
    yaw: float = 0.0


@dataclass
class SceneObject:
    """One labelled, textured mesh of the site, in world coordinates (metres, Z up)."""

    name: str
    label: Label
    kind: ObjectKind
    material: str
    mesh: trimesh.Trimesh
    placement: Placement | None = None
    #: Free-form parameters of the object's type (sizes in metres), for the site description.
    params: dict = field(default_factory=dict)

    @property
    def sparse(self) -> bool:
        return self.kind == "sparse"


def _box(extents: tuple[float, float, float], center: tuple[float, float, float]) -> trimesh.Trimesh:
    return trimesh.creation.box(extents=extents, transform=trimesh.transformations.translation_matrix(center))


def _bar(p0: tuple[float, float, float], p1: tuple[float, float, float], radius: float) -> trimesh.Trimesh:
    """A thin square-section bar from p0 to p1 (m): legs, tubes, frame members."""
    p0a, p1a = np.asarray(p0, float), np.asarray(p1, float)
    length = float(np.linalg.norm(p1a - p0a))
    bar = trimesh.creation.box(extents=(2 * radius, 2 * radius, length))
    direction = (p1a - p0a) / length
    align = trimesh.geometry.align_vectors([0, 0, 1], direction)
    bar.apply_transform(align)
    bar.apply_translation((p0a + p1a) / 2)
    return bar


def _place(parts: list[trimesh.Trimesh], placement: Placement) -> trimesh.Trimesh:
    """Concatenate parts built around the origin and move them to the placement."""
    mesh = trimesh.util.concatenate(parts)
    transform = trimesh.transformations.rotation_matrix(placement.yaw, [0, 0, 1])
    transform[:2, 3] = (placement.x, placement.y)
    mesh.apply_transform(transform)
    return mesh


def box_obstacle(size: tuple[float, float, float]) -> list[trimesh.Trimesh]:
    """A closed box (carton, crate): size (dx, dy, height) in metres."""
    return [_box(size, (0, 0, size[2] / 2))]


def bin_obstacle(radius: float, height: float) -> list[trimesh.Trimesh]:
    """A closed cylinder (waste bin)."""
    cyl = trimesh.creation.cylinder(radius=radius, height=height, sections=24)
    cyl.apply_translation((0, 0, height / 2))
    return [cyl]


def chair(seat: float = 0.45, seat_h: float = 0.46, back_h: float = 0.85, leg: float = 0.015) -> list[trimesh.Trimesh]:
    """A chair of four thin legs, a thin seat and a slatted back (a sparse obstacle)."""
    h = seat / 2 - leg
    parts = [_bar((sx * h, sy * h, 0), (sx * h, sy * h, seat_h), leg) for sx in (-1, 1) for sy in (-1, 1)]
    parts.append(_box((seat, seat, 0.03), (0, 0, seat_h + 0.015)))
    parts += [_bar((-h, sy * h, seat_h), (-h, sy * h, back_h), leg) for sy in (-1, 1)]
    parts += [_bar((-h, -h, z), (-h, h, z), leg) for z in (back_h - 0.02, back_h - 0.15)]
    return parts


def desk(width: float = 1.2, depth: float = 0.6, height: float = 0.72, leg: float = 0.02) -> list[trimesh.Trimesh]:
    """A desk: a top on four thin legs, open underneath (a sparse obstacle)."""
    hx, hy = width / 2 - leg, depth / 2 - leg
    parts = [_bar((sx * hx, sy * hy, 0), (sx * hx, sy * hy, height - 0.03), leg) for sx in (-1, 1) for sy in (-1, 1)]
    parts.append(_box((width, depth, 0.03), (0, 0, height - 0.015)))
    parts += [_bar((-hx, sy * hy, 0.12), (hx, sy * hy, 0.12), leg) for sy in (-1, 1)]
    return parts


def steel_frame(width: float = 0.9, height: float = 1.8, tube: float = 0.02) -> list[trimesh.Trimesh]:
    """A scaffold-like steel frame in the x-z plane: posts, rails and a diagonal brace."""
    hw = width / 2
    parts = [_bar((sx * hw, 0, 0), (sx * hw, 0, height), tube) for sx in (-1, 1)]
    parts += [_bar((-hw, 0, z), (hw, 0, z), tube) for z in (0.15, height * 0.55, height - tube)]
    parts.append(_bar((-hw, 0, 0.15), (hw, 0, height * 0.55), tube * 0.8))
    parts += [_bar((sx * hw, -0.25, 0.0), (sx * hw, 0.25, 0.0), tube) for sx in (-1, 1)]
    return parts


def open_shelf(width: float = 1.2, depth: float = 0.4, height: float = 1.6, levels: int = 4) -> list[trimesh.Trimesh]:
    """An open shelf: four thin uprights and thin boards, see-through (a sparse obstacle)."""
    hx, hy, post = width / 2, depth / 2, 0.02
    parts = [_bar((sx * (hx - post), sy * (hy - post), 0), (sx * (hx - post), sy * (hy - post), height), post)
             for sx in (-1, 1) for sy in (-1, 1)]
    for i in range(levels):
        z = 0.12 + i * (height - 0.15) / (levels - 1)
        parts.append(_box((width, depth, 0.02), (0, 0, z)))
    return parts


#: One obstacle: (kind, material, (builder name, *builder args), placement).
ObstacleSpec = tuple[ObjectKind, str, tuple, Placement]
Rect = tuple[float, float, float, float]
Segment = tuple[tuple[float, float], tuple[float, float]]

#: Obstacles of each version: name -> (kind, material, builder args, placement).
_OBSTACLES: dict[str, dict[str, ObstacleSpec]] = {
    "v1": {
        "box_1": ("solid", "cardboard", ("box", (0.5, 0.5, 0.6)), Placement(2.8, 0.72, 0.1)),
        "bin_1": ("solid", "plastic", ("bin", 0.18, 0.55), Placement(1.8, -0.74)),
        "chair_1": ("sparse", "metal", ("chair",), Placement(7.45, -0.35, np.pi)),
        "shelf_1": ("sparse", "wood", ("shelf",), Placement(7.75, 2.6, np.pi / 2)),
        "frame_1": ("sparse", "metal", ("frame",), Placement(6.2, 4.2)),
        "desk_1": ("sparse", "wood", ("desk",), Placement(7.0, 10.9)),
        "box_2": ("solid", "cardboard", ("box", (0.8, 0.6, 0.9)), Placement(9.6, 8.0, 0.3)),
        "bin_2": ("solid", "plastic", ("bin", 0.25, 0.7), Placement(4.6, 9.6)),
    },
}
# The remodel: box_1 moved, bin_2 removed, chair_1 moved, box_3 and chair_2 added. Every change
# stands where both drives look (bin_1, right beside the start, is never in view: it stays).
_OBSTACLES["v2"] = {
    **{k: v for k, v in _OBSTACLES["v1"].items() if k not in ("bin_2",)},
    "box_1": ("solid", "cardboard", ("box", (0.5, 0.5, 0.6)), Placement(4.3, -0.72, -0.2)),
    "chair_1": ("sparse", "metal", ("chair",), Placement(7.6, 1.6, np.pi / 2)),
    "box_3": ("solid", "cardboard", ("box", (0.4, 0.4, 0.5)), Placement(6.55, 3.2, 0.0)),
    "chair_2": ("sparse", "metal", ("chair",), Placement(7.9 - 0.3, 7.2, np.pi)),
}

_BUILDERS = {
    "box": box_obstacle, "bin": bin_obstacle, "chair": chair, "desk": desk,
    "frame": steel_frame, "shelf": open_shelf,
}

#: Pictures on walls (flat, 2 cm thick): name -> (x0, y0, x1, y1) footprint on the wall, z range.
_PICTURES = {
    "picture_1": ((7.98, -0.6, 8.0, 0.6), (0.9, 1.7)),
    "picture_2": ((5.5, 12.98, 8.5, 13.0), (1.0, 2.0)),
}

VERSIONS = ("v1", "v2")


@dataclass(frozen=True)
class SiteLayout:
    """The plan of a synthetic site: what stands where in each version (metres, world frame)."""

    name: str
    #: Floor regions: name -> (the rectangles (x0, y0, x1, y1) it is made of, its material).
    floors: dict[str, tuple[list[Rect], str]]
    #: Wall segments ((x0, y0), (x1, y1)) on the boundary of the free space, which lies on the
    #: left of each (counter-clockwise around the free space).
    walls: list[Segment]
    #: version -> obstacle name -> its spec.
    obstacles: dict[str, dict[str, ObstacleSpec]]
    #: Pictures on walls: name -> ((x0, y0, x1, y1) footprint, (z0, z1)).
    pictures: dict[str, tuple[Rect, tuple[float, float]]] = field(default_factory=dict)

    @property
    def versions(self) -> tuple[str, ...]:
        return tuple(self.obstacles)


DEMO_LAYOUT = SiteLayout(
    name="demo",
    floors={room: ([rect], material) for room, (rect, material) in ROOMS.items()},
    walls=[(WALL_OUTLINE[i], WALL_OUTLINE[(i + 1) % len(WALL_OUTLINE)]) for i in range(len(WALL_OUTLINE))],
    obstacles=_OBSTACLES,
    pictures=_PICTURES,
)


def _structure(layout: SiteLayout) -> list[SceneObject]:
    objects: list[SceneObject] = []
    for region, (rects, material) in layout.floors.items():
        quads = [trimesh.Trimesh(vertices=[(x0, y0, 0), (x1, y0, 0), (x1, y1, 0), (x0, y1, 0)],
                                 faces=[(0, 1, 2), (0, 2, 3)], process=False) for x0, y0, x1, y1 in rects]
        floor = quads[0] if len(quads) == 1 else trimesh.util.concatenate(quads)
        objects.append(SceneObject(f"floor_{region}", Label.FLOOR, "structure", material, floor,
                                   params={"rects": [list(r) for r in rects]}))
    ends = np.array([p for seg in layout.walls for p in seg], float)
    (x_lo, y_lo), (x_hi, y_hi) = ends.min(axis=0), ends.max(axis=0)
    ceiling = _box((x_hi - x_lo + 1, y_hi - y_lo + 1, 0.05), ((x_hi + x_lo) / 2, (y_hi + y_lo) / 2, CEILING_Z + 0.025))
    objects.append(SceneObject("ceiling", Label.CEILING, "structure", "ceiling", ceiling))
    for i, ((ax, ay), (bx, by)) in enumerate(layout.walls):
        d = np.array([bx - ax, by - ay], float)
        length = float(np.linalg.norm(d))
        d /= length
        outward = np.array([d[1], -d[0]])  # free space is on the left (counter-clockwise outline)
        t = WALL_THICKNESS
        center = np.array([(ax + bx) / 2, (ay + by) / 2]) + outward * t / 2
        extents = (length + 2 * t, t, CEILING_Z) if abs(d[0]) > 0.5 else (t, length + 2 * t, CEILING_Z)
        wall = _box(extents, (center[0], center[1], CEILING_Z / 2))
        objects.append(SceneObject(f"wall_{i:02d}", Label.WALL, "structure", "plaster", wall))
    for name, ((x0, y0, x1, y1), (z0, z1)) in layout.pictures.items():
        pic = _box((x1 - x0, y1 - y0, z1 - z0), ((x0 + x1) / 2, (y0 + y1) / 2, (z0 + z1) / 2))
        objects.append(SceneObject(name, Label.PICTURE, "picture", "painting", pic))
    return objects


def build_site(version: str, layout: SiteLayout = DEMO_LAYOUT) -> list[SceneObject]:
    """All objects of one version of a site (structure, pictures, obstacles).

    Args:
        version: ``"v1"`` or ``"v2"``.
    Returns:
        Objects in a fixed order; the list index is the object id used in renders.
    """
    if version not in layout.obstacles:
        raise ValueError(f"unknown version {version!r} of site {layout.name}; expected one of {layout.versions}")
    objects = _structure(layout)
    for name, (kind, material, (builder, *args), placement) in layout.obstacles[version].items():
        mesh = _place(_BUILDERS[builder](*args), placement)
        objects.append(SceneObject(name, Label.OBSTACLE, kind, material, mesh, placement,
                                   {"type": builder, "args": [list(a) if isinstance(a, tuple) else a for a in args]}))
    return objects


def site_changes(before: str = "v1", after: str = "v2", layout: SiteLayout = DEMO_LAYOUT) -> list[dict]:
    """Obstacle changes between two versions: ``added``, ``removed`` or ``moved`` (with poses).

    Returns:
        One dict per changed obstacle: ``object``, ``change``, ``from`` / ``to`` as
        ``[x, y, yaw]`` (m, m, rad) where they apply, and ``distance_m`` for moves.
    """
    a, b = layout.obstacles[before], layout.obstacles[after]
    changes = []
    for name in sorted(set(a) | set(b)):
        pa = a[name][3] if name in a else None
        pb = b[name][3] if name in b else None
        if pa is None:
            changes.append({"object": name, "change": "added", "to": [pb.x, pb.y, pb.yaw]})
        elif pb is None:
            changes.append({"object": name, "change": "removed", "from": [pa.x, pa.y, pa.yaw]})
        elif pa != pb:
            changes.append({"object": name, "change": "moved", "from": [pa.x, pa.y, pa.yaw],
                            "to": [pb.x, pb.y, pb.yaw], "distance_m": float(np.hypot(pb.x - pa.x, pb.y - pa.y))})
    return changes
