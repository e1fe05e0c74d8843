"""Visibility-aware change detection between two registered map versions, and change objects.

All geometry is in A's world frame (Z up, metres); B's points and cameras are mapped there by
the registration first.

**Per point** (:func:`surface_states`): a point of one map is tested against the other drive's
depth maps. Each of the other frames that has the point in view, nearer than ``depth_max_m``,
and a depth at its pixel votes:
*present* when its depth agrees with the point's (within ``max(depth_tol_m, depth_tol_rel x
depth)``), *free* when it saw beyond the point (the place is empty in the other version);
a depth in front of the point (an occluder) is no vote. A point is

- ``UNOBSERVED`` when no frame of the other drive voted (it never looked there, or only at
  something in front): never shown or counted as a change;
- ``CHANGED`` when at least ``min_free_votes`` frames saw through it, free votes outnumber
  present ones by ``free_ratio``, and the other map has no surface within ``distance_m``;
- ``SAME`` otherwise.

A's changed points are *removed* surface, B's are *added* surface.

**Change objects** (:func:`change_objects`): the changed points between ``min_height_m`` and
``max_height_m`` above the floor are clustered (DBSCAN, ``cluster_eps_m``), clusters whose
points come within ``merge_gap_m`` of one another seen from above are united (the parts of one
object), and small ones go (too few points, too thin, or changed over too little of the whole
object). A removed and an added object of the same label within ``max_move_m`` pair up as
one *moved* object when a same-object test says so (their images,
:mod:`reconstruction.appearance`; surest pairs first), or else when their shapes and looks are
alike (:func:`similarity`: height profile and chroma; most alike first).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import cv2
import numpy as np
from scipy.spatial import ConvexHull, QhullError, cKDTree
from sklearn.cluster import DBSCAN

from perception.labels import Label

SAME, CHANGED, UNOBSERVED = 0, 1, 2
#: The frames of each drive kept per change object, those that see most of it first.
FRAMES_KEPT = 3
#: Height bins of an object's shape (metres above the floor) and chroma bins of its look (CIE
#: a*, b* within this far of grey, in 8-bit Lab units).
HEIGHT_BINS = np.linspace(0.0, 2.4, 13)
CHROMA_RANGE, CHROMA_BINS = 32, 8
#: ``same(removed, added)`` -> how sure it is that they are one object (0: not).
SameTest = Callable[["ChangeObject", "ChangeObject"], float]


@dataclass(frozen=True)
class ChangeConfig:
    """Settings of change detection. Lengths in metres."""

    voxel_m: float = 0.03  #: the points analysed: each map voxel-downsampled to this
    depth_tol_m: float = 0.06
    depth_tol_rel: float = 0.04
    #: Points further than this from a frame get no vote from it (stereo is poor there); what
    #: the frame saw behind them may be further: a far wall seen past a point is still free space.
    depth_max_m: float = 6.0
    min_free_votes: int = 2
    free_ratio: float = 2.0  #: free votes at least this many times the present ones
    distance_m: float = 0.1  #: no surface of the other map within this
    min_height_m: float = 0.05  #: above the floor (z = 0): the floor itself never changes here
    max_height_m: float = 2.2  #: below the ceiling
    cluster_eps_m: float = 0.1
    #: Clusters whose footprints are this close are one object (its parts).
    merge_gap_m: float = 0.3
    min_cluster_points: int = 100
    min_extent_m: float = 0.15  #: the largest side of a change object's box
    #: ... and its footprint's smaller side: thinner is a fragment of a wall or panel fused a few
    #: centimetres off in one version, not an object standing on the floor.
    min_thickness_m: float = 0.1
    #: At least this share of the whole object in its own map (its changed points grown through
    #: the non-structure points connected to them) must be changed: a sliver seen through at
    #: the edge of what the other drive looked at, or a fringe of a surface the registration
    #: left a few centimetres off, is not a change of the object.
    min_changed_share: float = 0.05
    #: An object stands on the floor: its lowest changed point is at most this high.
    max_base_m: float = 0.3
    max_move_m: float = 5.0
    #: Pairing a removed and an added object as a move without their images' word: the product
    #: of their height profiles' and their chromas' histogram intersections (0..1) at least this.
    min_similarity: float = 0.5


@dataclass
class DepthView:
    """One frame of a drive, for visibility tests: depth (H, W) float32 metres, NaN or 0 unknown;
    K (3, 3) of that size; cam_from_world (3, 4) or (4, 4) in A's world frame."""

    idx: int
    depth: np.ndarray
    K: np.ndarray
    cam_from_world: np.ndarray


@dataclass
class SurfaceStates:
    """Per point of one map against the other drive: (N,) arrays."""

    xyz: np.ndarray  #: (N, 3) float32, A's world frame
    labels: np.ndarray  #: (N,) uint8 Label
    rgb: np.ndarray  #: (N, 3) uint8
    state: np.ndarray  #: (N,) uint8: SAME, CHANGED or UNOBSERVED
    distance_m: np.ndarray  #: (N,) float32 distance to the other map's nearest point
    free_votes: np.ndarray  #: (N,) int16
    present_votes: np.ndarray  #: (N,) int16


def votes(xyz: np.ndarray, views: Sequence[DepthView], cfg: ChangeConfig = ChangeConfig()
          ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per point of ``xyz`` (N, 3): free and present votes of ``views`` (N,) int16 each, and
    (V, N) bool: which view looked at it (present or free), for the frames that show it best."""
    free = np.zeros(len(xyz), np.int16)
    present = np.zeros(len(xyz), np.int16)
    looked = np.zeros((len(views), len(xyz)), bool)
    for k, v in enumerate(views):
        T = np.asarray(v.cam_from_world, float)
        pc = xyz @ T[:3, :3].T.astype(np.float32) + T[:3, 3].astype(np.float32)
        z = pc[:, 2]
        ok = (z > 0.1) & (z < cfg.depth_max_m)
        idx = np.flatnonzero(ok)
        uv = (pc[idx] / z[idx, None]) @ np.asarray(v.K, np.float32).T
        u, w = np.floor(uv[:, 0]).astype(np.int64), np.floor(uv[:, 1]).astype(np.int64)
        h, wd = v.depth.shape
        inside = (u >= 0) & (u < wd) & (w >= 0) & (w < h)
        idx, u, w = idx[inside], u[inside], w[inside]
        d = v.depth[w, u]
        known = np.isfinite(d) & (d > 0)
        idx, d = idx[known], d[known]
        zi = z[idx]
        tol = np.maximum(cfg.depth_tol_m, cfg.depth_tol_rel * zi)
        is_present = np.abs(d - zi) <= tol
        is_free = d > zi + tol
        present[idx[is_present]] += 1
        free[idx[is_free]] += 1
        looked[k, idx[is_present | is_free]] = True
    return free, present, looked


def downsample(xyz: np.ndarray, voxel_m: float) -> np.ndarray:
    """(M,) indices of one point per occupied voxel (the first of each), in order."""
    keys = np.floor(xyz / voxel_m).astype(np.int64)
    _, first = np.unique(keys, axis=0, return_index=True)
    first.sort()
    return first


def surface_states(xyz: np.ndarray, labels: np.ndarray, rgb: np.ndarray, other_xyz: np.ndarray,
                   other_views: Sequence[DepthView], cfg: ChangeConfig = ChangeConfig()) -> tuple[SurfaceStates, np.ndarray]:
    """The state of each point of a map against the other version (module doc).

    Args:
        xyz, labels, rgb: (N, 3) points, (N,) labels and (N, 3) uint8 colours of the map tested, A's frame.
        other_xyz: (M, 3) the other map's points, A's frame.
        other_views: the other drive's depth maps, posed in A's frame.
    Returns:
        The states, and (V, N) bool: which of ``other_views`` looked at each point.
    """
    free, present, looked = votes(xyz, other_views, cfg)
    distance = cKDTree(other_xyz).query(xyz, distance_upper_bound=1.0)[0].astype(np.float32) if len(other_xyz) else \
        np.full(len(xyz), np.inf, np.float32)
    state = np.full(len(xyz), SAME, np.uint8)
    state[(free + present) == 0] = UNOBSERVED
    changed = (free >= cfg.min_free_votes) & (free >= cfg.free_ratio * present) & (distance > cfg.distance_m)
    state[changed] = CHANGED
    return SurfaceStates(xyz.astype(np.float32), labels, rgb, state, distance, free, present), looked


@dataclass
class ChangeObject:
    """A changed object. Boxes are (min (3,), max (3,)) in A's frame, metres."""

    kind: str  #: "added", "removed" or "moved"
    label: str  #: the majority map label of its points
    box_min: np.ndarray  #: where it is now (moved: its new place; removed: where it was)
    box_max: np.ndarray
    volume_m3: float  #: the box's footprint area x its top height above the floor
    points: int
    #: Frames of A and of B that show the place best (most of its points in view), best first.
    frames_a: list[int] = field(default_factory=list)
    frames_b: list[int] = field(default_factory=list)
    #: Moved objects: the box where it was, and how far its centre moved (m).
    from_min: np.ndarray | None = None
    from_max: np.ndarray | None = None
    distance_m: float | None = None
    #: (K, 2) footprint outline (convex hull in the floor plane), counter-clockwise.
    outline: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))
    #: Its shape and look, for pairing moves: the share of its points in each height bin
    #: (``HEIGHT_BINS``), and in each (a*, b*) chroma bin (``CHROMA_BINS`` squared).
    heights: np.ndarray = field(default_factory=lambda: np.zeros(len(HEIGHT_BINS) - 1))
    chroma: np.ndarray = field(default_factory=lambda: np.zeros(CHROMA_BINS * CHROMA_BINS))

    @property
    def centre(self) -> np.ndarray:
        return (self.box_min + self.box_max) / 2

    @property
    def size(self) -> np.ndarray:
        return self.box_max - self.box_min


def _hull(xy: np.ndarray) -> np.ndarray:
    try:
        return xy[ConvexHull(xy).vertices]
    except (QhullError, ValueError):
        lo, hi = xy.min(axis=0), xy.max(axis=0)
        return np.array([lo, [hi[0], lo[1]], hi, [lo[0], hi[1]]])


def _clusters(states: SurfaceStates, kind: str, own_looked: np.ndarray, other_looked: np.ndarray,
              own_idx: Sequence[int], other_idx: Sequence[int], cfg: ChangeConfig) -> list[ChangeObject]:
    sel = np.flatnonzero((states.state == CHANGED) & (states.xyz[:, 2] > cfg.min_height_m)
                         & (states.xyz[:, 2] < cfg.max_height_m))
    if len(sel) < cfg.min_cluster_points:
        return []
    ids = DBSCAN(eps=cfg.cluster_eps_m, min_samples=5).fit_predict(states.xyz[sel])
    out = []
    for members in _merge_parts([sel[ids == c] for c in np.unique(ids[ids >= 0])], states.xyz, cfg.merge_gap_m):
        if len(members) < cfg.min_cluster_points:
            continue
        p = states.xyz[members]
        lo, hi = p.min(axis=0), p.max(axis=0)
        if (hi - lo).max() < cfg.min_extent_m or (hi - lo)[:2].min() < cfg.min_thickness_m or lo[2] > cfg.max_base_m:
            continue
        whole = _whole(states, members, cfg)
        if float((states.state[whole] == CHANGED).mean()) < cfg.min_changed_share:
            continue
        lo = np.r_[lo[:2], 0.0]  # it stands on the floor
        labs, counts = np.unique(states.labels[members], return_counts=True)
        label = Label(int(labs[np.argmax(counts)])).name.lower()
        best_own = np.argsort(-own_looked[:, members].sum(axis=1), kind="stable")
        best_other = np.argsort(-other_looked[:, members].sum(axis=1), kind="stable")
        frames_own = [int(own_idx[k]) for k in best_own[:FRAMES_KEPT] if own_looked[k, members].any()]
        frames_other = [int(other_idx[k]) for k in best_other[:FRAMES_KEPT] if other_looked[k, members].any()]
        fa, fb = (frames_own, frames_other) if kind == "removed" else (frames_other, frames_own)
        out.append(ChangeObject(kind, label, lo.astype(float), hi.astype(float),
                                float(np.prod(hi[:2] - lo[:2]) * hi[2]), len(members), fa, fb,
                                outline=_hull(p[:, :2].astype(float)),
                                heights=_share(np.histogram(states.xyz[whole, 2], HEIGHT_BINS)[0]),
                                chroma=_chroma(states.rgb[whole])))
    return out


def _share(counts: np.ndarray) -> np.ndarray:
    return counts.astype(float) / max(float(counts.sum()), 1.0)


def _chroma(rgb: np.ndarray) -> np.ndarray:
    """(CHROMA_BINS**2,) the share of colours (N, 3) uint8 RGB in each CIE (a*, b*) bin near grey."""
    lab = cv2.cvtColor(np.asarray(rgb, np.uint8)[None], cv2.COLOR_RGB2LAB)[0].astype(float)
    edges = np.linspace(128 - CHROMA_RANGE, 128 + CHROMA_RANGE, CHROMA_BINS + 1)
    return _share(np.histogram2d(lab[:, 1].clip(edges[0], edges[-1]), lab[:, 2].clip(edges[0], edges[-1]),
                                 (edges, edges))[0].ravel())


def similarity(removed: ChangeObject, added: ChangeObject) -> float:
    """How alike two objects' shapes and looks are, 0..1: the product of their height profiles'
    and their chroma histograms' intersections (a moved object keeps both, seen from any side;
    a box and a bin differ in one or the other)."""
    return float(np.minimum(removed.heights, added.heights).sum() * np.minimum(removed.chroma, added.chroma).sum())


def _whole(states: SurfaceStates, members: np.ndarray, cfg: ChangeConfig) -> np.ndarray:
    """The whole object in its own map: its changed ``members`` and the points connected to them
    within ``cluster_eps_m`` (floor, walls and ceiling aside). Point indices."""
    p = states.xyz
    lo, hi = p[members].min(axis=0) - 1.0, p[members].max(axis=0) + 1.0
    structure = np.isin(states.labels, [Label.FLOOR, Label.WALL, Label.CEILING])
    near = np.flatnonzero(np.all((p >= lo) & (p <= hi), axis=1) & ~structure & (p[:, 2] > cfg.min_height_m)
                          & (p[:, 2] < cfg.max_height_m))
    near = np.union1d(near, members)
    ids = DBSCAN(eps=cfg.cluster_eps_m, min_samples=1).fit_predict(p[near])
    return near[np.isin(ids, np.unique(ids[np.isin(near, members)]))]


def _merge_parts(parts: list[np.ndarray], xyz: np.ndarray, gap_m: float) -> list[np.ndarray]:
    """Unite clusters whose points come within ``gap_m`` of each other in the floor plane: the
    parts of one object (a chair's legs, seen apart where the views between them are missing).
    (Point to point: the boxes of two objects side by side on a diagonal overlap.)"""
    trees = [cKDTree(xyz[m, :2]) for m in parts]
    boxes = [(xyz[m, :2].min(axis=0), xyz[m, :2].max(axis=0)) for m in parts]
    owner = list(range(len(parts)))

    def root(i: int) -> int:
        while owner[i] != i:
            i = owner[i]
        return i

    for i in range(len(parts)):
        for j in range(i + 1, len(parts)):
            if np.maximum(boxes[i][0] - boxes[j][1], boxes[j][0] - boxes[i][1]).max() >= gap_m:
                continue  # their boxes are already farther apart
            if np.isfinite(trees[j].query(xyz[parts[i], :2], distance_upper_bound=gap_m)[0]).any():
                owner[root(j)] = root(i)
    groups: dict[int, list[np.ndarray]] = {}
    for i, m in enumerate(parts):
        groups.setdefault(root(i), []).append(m)
    return [np.concatenate(g) for g in groups.values()]


def _pair_moves(removed: list[ChangeObject], added: list[ChangeObject], cfg: ChangeConfig,
                same: SameTest | None = None) -> list[ChangeObject]:
    pairs = []
    for i, r in enumerate(removed):
        for j, a in enumerate(added):
            d = float(np.linalg.norm(r.centre[:2] - a.centre[:2]))
            if d > cfg.max_move_m or r.label != a.label:
                continue
            # Their images' word first (features that move together), then shape and look.
            matched = same(r, a) if same is not None else 0
            if matched > 0:
                pairs.append((0, -matched, i, j))
            elif (alike := similarity(r, a)) >= cfg.min_similarity:
                pairs.append((1, -alike, i, j))
    used_r, used_a, moved = set(), set(), []
    for *_, i, j in sorted(pairs):
        if i in used_r or j in used_a:
            continue
        used_r.add(i)
        used_a.add(j)
        r, a = removed[i], added[j]
        d = float(np.linalg.norm(r.centre[:2] - a.centre[:2]))
        moved.append(ChangeObject("moved", a.label, a.box_min, a.box_max, a.volume_m3, r.points + a.points,
                                  r.frames_a or a.frames_a, a.frames_b or r.frames_b, r.box_min, r.box_max, d,
                                  a.outline, a.heights, a.chroma))
    rest = [r for i, r in enumerate(removed) if i not in used_r] + [a for j, a in enumerate(added) if j not in used_a]
    return moved + rest


@dataclass
class Analysis:
    """Both maps' points against the other drive, and which frames looked at them.

    ``a_looked_by_a`` is (len(frames_a), N_a) bool: which of A's own frames saw each of A's
    points; the other three likewise. They choose the frames that show each object best."""

    a: SurfaceStates  #: A's points against B
    b: SurfaceStates  #: B's points against A
    a_looked_by_a: np.ndarray
    a_looked_by_b: np.ndarray
    b_looked_by_b: np.ndarray
    b_looked_by_a: np.ndarray
    frames_a: list[int]  #: the frame indices of A's views, in order
    frames_b: list[int]


def analyse(a_points: tuple[np.ndarray, np.ndarray, np.ndarray], b_points: tuple[np.ndarray, np.ndarray, np.ndarray],
            views_a: Sequence[DepthView], views_b: Sequence[DepthView], cfg: ChangeConfig = ChangeConfig()) -> Analysis:
    """The states of both maps' points (each (xyz (N, 3), labels (N,), rgb (N, 3)) in A's
    frame, e.g. voxel-downsampled by :func:`downsample`) against the other drive's views."""
    sa, a_by_b = surface_states(*a_points, b_points[0], views_b, cfg)
    sb, b_by_a = surface_states(*b_points, a_points[0], views_a, cfg)
    a_by_a = votes(a_points[0], views_a, cfg)[2]
    b_by_b = votes(b_points[0], views_b, cfg)[2]
    return Analysis(sa, sb, a_by_a, a_by_b, b_by_b, b_by_a, [v.idx for v in views_a], [v.idx for v in views_b])


def change_objects(an: Analysis, cfg: ChangeConfig = ChangeConfig(), same: SameTest | None = None
                   ) -> list[ChangeObject]:
    """Cluster A's changed points into removed objects and B's into added ones; pair moves:
    by ``same(removed, added)`` (> 0: one object, the larger the surer; e.g. their images,
    :class:`reconstruction.appearance.SameObject`) when given, else (or when it says no) by
    their shapes and looks (:func:`similarity`). Largest first."""
    removed = _clusters(an.a, "removed", an.a_looked_by_a, an.a_looked_by_b, an.frames_a, an.frames_b, cfg)
    added = _clusters(an.b, "added", an.b_looked_by_b, an.b_looked_by_a, an.frames_b, an.frames_a, cfg)
    objs = _pair_moves(removed, added, cfg, same)
    return sorted(objs, key=lambda o: -o.volume_m3)
