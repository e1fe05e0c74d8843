"""The parts of a comparison on exact synthetic inputs: the similarity from localised frames,
the same-object test of a move's two places, and the visibility states and change objects of
a box that one drive saw and the other saw through."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from perception.labels import Label
from reconstruction.appearance import AppearanceConfig, ObjectFeatures, agreeing_matches
from reconstruction.changes import (
    CHANGED,
    SAME,
    UNOBSERVED,
    ChangeConfig,
    ChangeObject,
    DepthView,
    _merge_parts,
    _pair_moves,
    analyse,
    change_objects,
    similarity,
)
from reconstruction.localise import _fit


def _similarity(scale: float, yaw_deg: float, t) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = scale * Rotation.from_euler("z", yaw_deg, degrees=True).as_matrix()
    T[:3, 3] = t
    return T


def test_the_fit_recovers_the_similarity_between_two_sets_of_poses():
    rng = np.random.default_rng(0)
    own = np.tile(np.eye(4), (12, 1, 1))
    own[:, :3, :3] = Rotation.from_euler("z", rng.uniform(-180, 180, (12, 1)), degrees=True).as_matrix()
    own[:, :3, 3] = rng.uniform(-5, 5, (12, 3)) * [1, 1, 0.05]
    T = _similarity(1.03, 37.0, [2.5, -1.0, 0.02])
    in_a = np.einsum("ij,njk->nik", T, own)
    in_a[:, :3, :3] /= 1.03  # poses keep orthonormal rotations
    got = _fit(own, in_a)
    assert np.allclose(got, T, atol=1e-9)


def _features(points: np.ndarray, descriptors: np.ndarray) -> ObjectFeatures:
    return ObjectFeatures(descriptors.astype(np.float32), points)


def test_features_that_move_together_agree_and_others_do_not():
    rng = np.random.default_rng(1)
    desc = rng.integers(0, 255, (40, 128)).astype(np.float32)
    before = rng.uniform([-0.3, -0.3, 0.1], [0.3, 0.3, 0.8], (40, 3))
    yaw = np.radians(70)
    R = np.array([[np.cos(yaw), -np.sin(yaw), 0], [np.sin(yaw), np.cos(yaw), 0], [0, 0, 1]])
    after = before @ R.T + [2.0, 1.0, 0.0]
    cfg = AppearanceConfig()
    # The same object moved 2.2 m and turned 70 degrees: every feature agrees.
    assert agreeing_matches(_features(before, desc), _features(after, desc), cfg) == 40
    # The same features scattered (another object that happens to look alike): few agree.
    scattered = rng.uniform([1.5, 0.5, 0.1], [2.5, 1.5, 0.8], (40, 3))
    assert agreeing_matches(_features(before, desc), _features(scattered, desc), cfg) < cfg.min_matches
    # Another look altogether: nothing matches.
    other = rng.integers(0, 255, (40, 128)).astype(np.float32)
    assert agreeing_matches(_features(before, desc), _features(after, other), cfg) == 0
    # Lifted off the floor is no move.
    assert agreeing_matches(_features(before, desc), _features(after + [0, 0, 0.5], desc), cfg) == 0


def _view(idx: int, centre, target, scene_depth) -> DepthView:
    """A 160x120 camera at ``centre`` looking at ``target``, its depth ray-cast by ``scene_depth``."""
    K = np.array([[100.0, 0, 80], [0, 100, 60], [0, 0, 1]])
    z = np.asarray(target, float) - centre
    z /= np.linalg.norm(z)
    x = np.cross(z, [0, 0, 1.0])
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    R = np.stack([x, y, z])  # rows: camera axes in the world
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, -R @ centre
    u, v = np.meshgrid(np.arange(160) + 0.5, np.arange(120) + 0.5)
    rays = np.stack([u, v, np.ones_like(u)], -1) @ np.linalg.inv(K).T @ R  # world directions, z = 1 in camera
    return DepthView(idx, scene_depth(np.asarray(centre, float), rays).astype(np.float32), K, T)


def _scene(with_box: bool):
    """A floor (z = 0), a wall at x = 4, and (optionally) a 0.4 m box standing at (2, 0)."""
    def depth(c, rays):
        best = np.full(rays.shape[:2], np.inf)
        t = np.where(rays[..., 2] < 0, -c[2] / np.minimum(rays[..., 2], -1e-9), np.inf)  # floor
        best = np.minimum(best, t)
        t = np.where(rays[..., 0] > 0, (4 - c[0]) / np.maximum(rays[..., 0], 1e-9), np.inf)  # wall
        best = np.minimum(best, t)
        if with_box:
            lo, hi = np.array([1.8, -0.2, 0.0]), np.array([2.2, 0.2, 0.4])
            with np.errstate(divide="ignore", invalid="ignore"):
                t0, t1 = (lo - c) / rays, (hi - c) / rays
            near = np.nanmax(np.minimum(t0, t1), axis=-1)
            far = np.nanmin(np.maximum(t0, t1), axis=-1)
            best = np.where((near <= far) & (near > 0), np.minimum(best, near), best)
        return best  # ray parameter = depth along the camera's z (rays have z = 1 in the camera)
    return depth


def _surface(with_box: bool) -> np.ndarray:
    g = np.arange(0, 4, 0.03)
    floor = np.array([[x, y, 0.0] for x in g for y in np.arange(-1.5, 1.5, 0.03)])
    wall = np.array([[4.0, y, z] for y in np.arange(-1.5, 1.5, 0.03) for z in np.arange(0, 2, 0.03)])
    parts = [floor, wall]
    if with_box:
        s = np.arange(-0.2, 0.2001, 0.03)
        h = np.arange(0, 0.4001, 0.03)
        parts += [np.array([[1.8, y, z] for y in 0 + s for z in h]), np.array([[2 + x, y, 0.4] for x in s for y in s]),
                  np.array([[2 + x, -0.2, z] for x in s for z in h]), np.array([[2 + x, 0.2, z] for x in s for z in h])]
    return np.vstack(parts)


def test_a_box_seen_through_by_the_other_drive_is_removed_and_an_unseen_place_is_not():
    # Drive A: the box stands; drive B: it is gone. Both drive along x, looking ahead; B also
    # never sees the floor behind the start (x < 0.5) nor beyond y = 1.2.
    views_a = [_view(i, np.array([x, 0.4, 0.3]), [x + 2, 0.0, 0.1], _scene(True)) for i, x in enumerate((0.0, 0.4, 0.8))]
    views_b = [_view(i, np.array([x, -0.4, 0.3]), [x + 2, 0.0, 0.1], _scene(False)) for i, x in enumerate((0.0, 0.4, 0.8))]
    xyz_a, xyz_b = _surface(True), _surface(False)
    labels_a = np.where(xyz_a[:, 2] > 0.01, Label.OBSTACLE, Label.FLOOR).astype(np.uint8)
    labels_a[xyz_a[:, 0] >= 3.99] = Label.WALL
    labels_b = np.where(xyz_b[:, 0] >= 3.99, Label.WALL, Label.FLOOR).astype(np.uint8)
    rgb_a, rgb_b = np.full((len(xyz_a), 3), 120, np.uint8), np.full((len(xyz_b), 3), 120, np.uint8)
    cfg = ChangeConfig(min_cluster_points=20)
    an = analyse((xyz_a, labels_a, rgb_a), (xyz_b, labels_b, rgb_b), views_a, views_b, cfg)
    # The box's surface B saw through is removed (but its foot, within 10 cm of B's floor, is not).
    on_box = (np.abs(xyz_a[:, 0] - 2) <= 0.21) & (np.abs(xyz_a[:, 1]) <= 0.21) & (xyz_a[:, 2] > 0.11)
    seen = an.a.state[on_box] != UNOBSERVED
    assert seen.mean() > 0.5 and (an.a.state[on_box][seen] == CHANGED).all()
    # The wall and the floor in view are the same in both; B never looked behind itself.
    assert (an.a.state[(xyz_a[:, 0] >= 3.99) & (an.a.state != UNOBSERVED)] == SAME).all()
    assert (an.a.state[xyz_a[:, 0] < 0.2] == UNOBSERVED).all()
    assert not (an.b.state == CHANGED).any()  # nothing appeared
    (obj,) = change_objects(an, cfg)
    assert obj.kind == "removed" and obj.label == "obstacle" and obj.frames_a and obj.frames_b
    assert np.allclose(obj.centre[:2], [2.0, 0.0], atol=0.1) and 0.25 < obj.size[2] < 0.45


def test_localise_without_a_first_registration_finds_the_drives_similarity():
    """Two drives of one room, B's world an unknown similarity of A's (a 2-radian yaw, 4 m
    away, 3 % larger): with no first registration to choose A's frames by, each of B's frames
    is matched against the frames of A it shares the most features with, and the similarity
    comes out exact."""
    from reconstruction.localise import Drive, FrameFeatures, LocaliseConfig, localise

    rng = np.random.default_rng(0)
    K = np.array([[300.0, 0, 160], [0, 300.0, 120], [0, 0, 1]])
    points = np.c_[rng.uniform(-4, 4, 3000), rng.uniform(-4, 4, 3000), rng.uniform(0, 2.5, 3000)]
    points = points[np.abs(points[:, :2]).max(axis=1) > 3.0]  # on the walls of an 8 x 8 m room
    descriptors = rng.integers(0, 256, (len(points), 128)).astype(np.uint8)

    def pose(yaw: float, xy) -> np.ndarray:
        f = np.array([np.cos(yaw), np.sin(yaw), 0.0])
        x = np.array([np.sin(yaw), -np.cos(yaw), 0.0])
        T = np.eye(4)
        T[:3, :3] = np.stack([x, np.cross(f, x), f], axis=1)
        T[:3, 3] = [xy[0], xy[1], 1.2]
        return T

    def drive(poses: dict[int, np.ndarray], world_from_a: np.ndarray) -> Drive:
        pts = points @ world_from_a[:3, :3].T + world_from_a[:3, 3]

        def features(i: int) -> FrameFeatures:
            cam = np.linalg.inv(poses[i])
            pc = pts @ cam[:3, :3].T + cam[:3, 3]
            uv = (pc @ K.T)[:, :2] / pc[:, 2:]
            seen = (pc[:, 2] > 0.3) & np.all((uv >= 0) & (uv < [320, 240]), axis=1)
            return FrameFeatures(uv[seen] + rng.normal(0, 0.3, (seen.sum(), 2)), descriptors[seen], pts[seen])

        return Drive(poses, K, features)

    a_poses = {i: pose(2 * np.pi * i / 40, (0.5 * np.cos(i / 6), 0.5 * np.sin(i / 6))) for i in range(40)}
    b_in_a = {i: pose(2 * np.pi * i / 30 + 0.1, (-0.4, 0.3 * np.sin(i / 5))) for i in range(30)}
    s, yaw, t = 1.03, 2.0, np.array([4.0, -1.0, 0.0])
    b_from_a = np.eye(4)
    b_from_a[:3, :3] = s * np.array([[np.cos(yaw), -np.sin(yaw), 0], [np.sin(yaw), np.cos(yaw), 0], [0, 0, 1]])
    b_from_a[:3, 3] = t
    a_from_b_true = np.linalg.inv(b_from_a)
    b_poses = {}
    for i, P in b_in_a.items():  # B's camera in B's world: the same camera, mapped by b_from_a
        Q = b_from_a @ P
        Q[:3, :3] /= s
        b_poses[i] = Q
    a, b = drive(a_poses, np.eye(4)), drive(b_poses, b_from_a)
    loc = localise(a, b, None, LocaliseConfig())
    assert loc is not None and loc.frames >= 0.8 * loc.tried and loc.tried == LocaliseConfig().global_frames
    assert np.allclose(loc.a_from_b, a_from_b_true, atol=0.01) and loc.centre_rms_m < 0.01
    # A wrong first registration (the identity: B's frames looked for 4 m off) finds nothing.
    assert localise(a, b, np.eye(4), LocaliseConfig()) is None


def _object(kind: str, centre, rgb, heights, n: int = 400) -> ChangeObject:
    """A change object standing at ``centre`` (x, y) whose points have colours near ``rgb`` and
    heights drawn from ``heights`` (metres), as :func:`change_objects` makes them."""
    from reconstruction.changes import HEIGHT_BINS, _chroma, _share

    rng = np.random.default_rng(len(kind) + int(10 * centre[0]))
    z = rng.choice(heights, n)
    colours = np.clip(np.asarray(rgb) + rng.normal(0, 6, (n, 3)), 0, 255).astype(np.uint8)
    c = np.asarray(centre, float)
    return ChangeObject(kind, "obstacle", np.r_[c - 0.25, 0.0], np.r_[c + 0.25, z.max()], 0.1, n,
                        heights=_share(np.histogram(z, HEIGHT_BINS)[0]), chroma=_chroma(colours))


def test_moves_pair_objects_alike_in_shape_and_look_and_not_others():
    chair = np.r_[np.linspace(0.0, 0.45, 30), np.full(20, 0.45), np.linspace(0.45, 0.9, 20)]  # legs, seat, back
    box = np.linspace(0.0, 0.6, 60)
    removed = [_object("removed", (1.0, 0.0), (150, 90, 60), chair),  # a brown chair
               _object("removed", (6.0, 0.0), (60, 90, 160), box)]  # a blue box
    added = [_object("added", (3.0, 1.0), (150, 90, 60), chair),  # the chair, 2.2 m on
             _object("added", (7.0, 1.5), (160, 160, 60), box)]  # a yellow box: another object
    assert similarity(removed[0], added[0]) > 0.8 and similarity(removed[1], added[1]) < 0.3
    assert similarity(removed[0], added[1]) < 0.3  # neither shape nor look
    an_objects = _pair_moves(removed, added, ChangeConfig())
    kinds = sorted((o.kind, round(float(o.centre[0]))) for o in an_objects)
    assert kinds == [("added", 7), ("moved", 3), ("removed", 6)]
    (moved,) = [o for o in an_objects if o.kind == "moved"]
    assert moved.distance_m == pytest.approx(np.hypot(2.0, 1.0)) and np.allclose(moved.from_min[:2], [0.75, -0.25])
    # The images' word comes first: they say the blue box is the yellow one (say, repainted).
    said = _pair_moves(removed, added, ChangeConfig(), same=lambda r, a: 12 if r is removed[1] and a is added[1] else 0)
    assert sorted(o.kind for o in said) == ["moved", "moved"]
    # Beyond max_move_m nothing pairs.
    assert not [o for o in _pair_moves(removed, added, ChangeConfig(max_move_m=1.0)) if o.kind == "moved"]


def test_parts_unite_when_their_points_come_near_not_their_boxes():
    """Two long objects side by side on a diagonal: their boxes overlap, their points stay 0.42 m
    apart (two objects); a chair's two legs 0.2 m apart are one."""
    t = np.linspace(0.0, 1.5, 40)
    diagonal = np.c_[t, t, np.full_like(t, 0.5)]
    beside = diagonal + [0.6, 0.0, 0.0]  # 0.6 m on in x: 0.42 m from the first across the diagonal
    legs = np.array([[5.0, 0.0, 0.2], [5.0, 0.0, 0.4]]), np.array([[5.2, 0.0, 0.2], [5.2, 0.0, 0.4]])
    xyz = np.vstack([diagonal, beside, *legs])
    parts = [np.arange(40), np.arange(40, 80), np.arange(80, 82), np.arange(82, 84)]
    merged = sorted(sorted(m.tolist()) for m in _merge_parts(parts, xyz, 0.3))
    assert merged == [list(range(40)), list(range(40, 80)), list(range(80, 84))]
    assert len(_merge_parts(parts, xyz, 0.45)) == 2  # within 0.45 m the diagonal pair is one too
