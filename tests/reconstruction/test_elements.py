"""Building elements of a map (:mod:`reconstruction.elements`) on a room built by hand: a 4 m x
3 m floor, its four walls 2.5 m high, a 0.5 m box and a ceiling."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

from backend.plyio import PlyMap
from perception.labels import Label
from reconstruction.elements import ElementConfig, Slab, Wall, _squared, map_elements, touched

STEP = 0.03


def _grid(origin, u, v, nu: int, nv: int, normal, label: Label) -> tuple:
    """A regular grid of vertices (origin + i STEP u + j STEP v) and its triangles, normals, labels."""
    i, j = np.meshgrid(np.arange(nu), np.arange(nv), indexing="ij")
    xyz = np.asarray(origin, float) + STEP * (i.reshape(-1, 1) * np.asarray(u, float) + j.reshape(-1, 1) * np.asarray(v, float))
    idx = (i * nv + j)
    a, b, c, d = idx[:-1, :-1].ravel(), idx[1:, :-1].ravel(), idx[1:, 1:].ravel(), idx[:-1, 1:].ravel()
    faces = np.r_[np.c_[a, b, c], np.c_[a, c, d]]
    return xyz, faces, np.tile(np.asarray(normal, float), (len(xyz), 1)), np.full(len(xyz), int(label))


def _room() -> PlyMap:
    parts = [
        _grid((0, 0, 0), (1, 0, 0), (0, 1, 0), 134, 101, (0, 0, 1), Label.FLOOR),  # 4 m x 3 m
        _grid((0, 0, 0.05), (1, 0, 0), (0, 0, 1), 134, 82, (0, 1, 0), Label.WALL),  # y = 0, facing +y
        _grid((0, 3, 0.05), (1, 0, 0), (0, 0, 1), 134, 82, (0, -1, 0), Label.WALL),  # y = 3
        _grid((0, 0, 0.05), (0, 1, 0), (0, 0, 1), 101, 82, (1, 0, 0), Label.WALL),  # x = 0
        _grid((4, 0, 0.05), (0, 1, 0), (0, 0, 1), 101, 82, (-1, 0, 0), Label.WALL),  # x = 4
        _grid((0, 0, 2.5), (1, 0, 0), (0, 1, 0), 134, 101, (0, 0, -1), Label.OTHER),  # ceiling
    ]
    box = trimesh.creation.box((0.5, 0.5, 0.5))
    for _ in range(4):
        box = box.subdivide()
    parts.append((box.vertices + (2.0, 1.5, 0.25), box.faces, box.vertex_normals, np.full(len(box.vertices), int(Label.OBSTACLE))))
    xyz, faces, normals, labels, base = [], [], [], [], 0
    for p in parts:
        xyz.append(p[0]), faces.append(p[1] + base), normals.append(p[2]), labels.append(p[3])
        base += len(p[0])
    xyz = np.concatenate(xyz)
    rng = np.random.default_rng(0)
    xyz += rng.normal(0, 0.005, xyz.shape)  # a fused surface's noise
    return PlyMap(xyz.astype(np.float32), np.full((len(xyz), 3), 128, np.uint8), np.concatenate(normals).astype(np.float32),
                  np.concatenate(labels).astype(np.uint8), np.full(len(xyz), 0.8, np.float32),
                  np.concatenate(faces).astype(np.int32))


@pytest.fixture(scope="module")
def room() -> PlyMap:
    return _room()


def test_a_room_has_one_slab_four_walls_and_one_object(room):
    found = map_elements(room)
    assert len(found.slabs) == 1
    slab = found.slabs[0]
    assert slab.area == pytest.approx(4.0 * 3.0, rel=0.03)
    assert slab.outline[:, 0].min() == pytest.approx(0.0, abs=0.06)
    assert slab.outline[:, 1].max() == pytest.approx(3.0, abs=0.06)
    assert slab.z_max == 0.0 and slab.z_min == -ElementConfig().slab_thickness_m
    assert sorted(w.length for w in found.walls) == pytest.approx([3.0, 3.0, 4.0, 4.0], abs=0.02)  # they meet
    for w in found.walls:
        assert w.z_max == pytest.approx(0.05 + 81 * STEP, abs=0.02)  # the height it was seen to
        # the wall's body lies behind the seen face: out of the room
        middle = (w.start + w.end) / 2 + w.inward * 0.05
        assert not (0.01 < middle[0] < 3.99 and 0.01 < middle[1] < 2.99)
    walls = {tuple(np.round(np.sort([w.start, w.end], axis=0).ravel(), 1)) for w in found.walls}
    assert (0.0, 0.0, 4.0, 0.0) in walls and (4.0, 0.0, 4.0, 3.0) in walls
    # only the corners' few cm (two of the grid's columns, and noise): near another wall's plane but
    # facing across it
    assert 0 < found.wall_vertices_unplaced <= 4 * 3 * 82
    assert len(found.obstacles) == 1
    box = found.obstacles[0]
    assert box.key == "obstacle-0"
    assert box.outline.min(axis=0) == pytest.approx([1.75, 1.25], abs=0.02)
    assert box.outline.max(axis=0) == pytest.approx([2.25, 1.75], abs=0.02)
    assert box.z_max == pytest.approx(0.5, abs=0.02)
    assert len(box.faces) == 12 * 4 ** 4
    assert [o.key for o in found.other] == ["other-0"]
    assert all(e.confidence == pytest.approx(0.8) for e in found.all())


def test_elements_are_the_same_whatever_the_vertex_order(room):
    perm = np.random.default_rng(1).permutation(len(room.xyz))
    inverse = np.argsort(perm)
    shuffled = PlyMap(room.xyz[perm], room.rgb[perm], room.normals[perm], room.labels[perm], room.confidence[perm],
                      inverse[room.faces].astype(np.int32))
    a, b = map_elements(room), map_elements(shuffled)
    assert [e.key for e in a.all()] == [e.key for e in b.all()]
    for x, y in zip(a.walls, b.walls):
        assert np.allclose(np.sort([x.start, x.end], axis=0), np.sort([y.start, y.end], axis=0), atol=1e-6)


def test_a_drawing_touches_the_elements_under_it(room):
    found = map_elements(room).all()
    around_box = [[1.6, 1.1, 0.0], [2.4, 1.1, 0.0], [2.4, 1.9, 0.0], [1.6, 1.9, 0.0]]
    assert {e.key for e in touched(found, around_box)} == {"slab-0", "obstacle-0"}
    on_a_wall = [[1.0, 0.0, 1.2], [2.0, 0.0, 1.6]]  # a line drawn on the wall y = 0
    hit = touched(found, on_a_wall)
    assert len(hit) == 1 and isinstance(hit[0], Wall) and hit[0].start[1] == pytest.approx(0.0, abs=0.03)
    assert [type(e) for e in touched(found, [[3.5, 2.5, 0.0]])] == [Slab]  # a point on the open floor
    assert touched(found, [[9.0, 9.0, 0.0]]) == []


def _wall(a, b) -> Wall:
    a, b = np.array(a, float), np.array(b, float)
    d = (b - a) / np.linalg.norm(b - a)
    return Wall("", Label.WALL, 1.0, 100, np.zeros((0, 2)), 0.0, 2.0, start=a, end=b, inward=np.array([-d[1], d[0]]))


def test_walls_nearly_square_with_the_site_are_turned_square_and_others_kept():
    # The site's long walls run about 0.7 degrees off x; a short wall fitted 2 degrees off them
    # turns square with them, a 45-degree wall and one 10 degrees off keep their own angles.
    walls = [_wall((0, 0), (8, 0.1)), _wall((8, 0), (7.9, 5)), _wall((0, 3), (1.5, 3.05)),
             _wall((2, 2), (3, 3)), _wall((5, 1), (6.5, 1.26))]
    before = [np.degrees(np.arctan2(*(w.end - w.start)[::-1])) for w in walls]
    mids = [(w.start + w.end) / 2 for w in walls]
    after = [np.degrees(np.arctan2(*(w.end - w.start)[::-1])) for w in _squared(walls, ElementConfig())]
    main = after[0]
    assert abs(main - before[0]) < 0.5 and abs(after[1] - 90 - main) < 1e-9 and abs(after[2] - main) < 1e-9
    assert after[3] == pytest.approx(before[3]) and after[4] == pytest.approx(before[4])
    for w, m, b in zip(walls, mids, before):
        assert np.allclose((w.start + w.end) / 2, m)  # turned about its middle, its length kept
        d = (w.end - w.start) / w.length
        assert abs(float(d @ w.inward)) < 1e-9 and w.inward @ np.array([-np.sin(np.radians(b)), np.cos(np.radians(b))]) > 0.99


def test_an_obstacle_patch_that_floats_is_no_object_and_keeps_its_triangles(room):
    """A patch of a wall that the label rules left "obstacle" (0.3 m square, 1 m up on the wall at
    y = 0) and the foot of the wall at x = 4 (up to 15 cm: stereo's smear of the corner) are part
    of "other", not objects; the box standing on the floor stays the one object."""
    on_wall = (room.xyz[:, 1] < 0.02) & (np.abs(room.xyz[:, 0] - 1.0) < 0.15) & (np.abs(room.xyz[:, 2] - 1.15) < 0.15)
    foot = (room.xyz[:, 0] > 3.98) & (room.xyz[:, 2] > 0.02) & (room.xyz[:, 2] < 0.15)
    labels = room.labels.copy()
    labels[on_wall | foot] = Label.OBSTACLE
    patched = PlyMap(room.xyz, room.rgb, room.normals, labels, room.confidence, room.faces)
    before, after = map_elements(room), map_elements(patched)
    assert [o.key for o in after.obstacles] == ["obstacle-0"] and len(after.obstacles[0].faces) == 12 * 4 ** 4
    gained = len(after.other[0].faces) - len(before.other[0].faces)
    assert gained > 100  # the patch's triangles, in "other"
    assert len(map_elements(patched, ElementConfig(max_base_m=2.0)).obstacles) == 2  # the patch, as an object
    assert len(map_elements(patched, ElementConfig(min_top_m=0.0)).obstacles) == 2  # the foot, as an object
