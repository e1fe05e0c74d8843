"""Walls in 3D points: long vertical planes.

A wall is what the obstacle module must not call an obstacle, and what a map must not show as
one: a low camera 2 m from a wall sees it only up to about 1 m, as high as a box or a desk, and
rarely sees a wall's top at all. What tells the wall from an object standing there is its
length: seen from above, a wall's points lie along one straight line, without a gap, for
metres; objects are shorter (a desk 1.2 m, an open shelf 1.2 m, a steel frame 0.9 m) or stand in
front of it. Lines are found one after the other by RANSAC on the points' floor positions,
seeded and from the points in the order of their positions: the same points give the same
walls, whatever their order (a TSDF mesh lists its vertices in a new order on every run).

Stereo blurs the concave corner where the floor meets a wall: pixels at a wall's foot get depths
between the two, points in front of the wall and above the floor (:func:`wall_corner`).

Used on one frame's points (the floor frame below the camera: x to the right, y ahead, z up;
:func:`reconstruction.floor_homography.floor_frame_points`) and on a fused map's vertices (the
world: Z up, floor at z = 0). Metres.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class WallConfig:
    """Settings of :func:`wall_stretches`. Lengths in metres."""

    min_length_m: float = 1.5  #: a wall runs at least this far ...
    max_gap_m: float = 0.15  #: ... with no gap (seen from above) wider than this
    tolerance_m: float = 0.06  #: a wall's points lie this near its plane (stereo errs ~2 % at 3 m)
    min_height_m: float = 0.06  #: points between these heights are candidates (the floor and
    max_height_m: float = 2.5  #: the ceiling are not)
    #: A stretch spans at least this height (a wall stands; a line through a ceiling's or a
    #: floor's noisy patches lies at one height) ...
    min_span_m: float = 0.5
    #: ... and rises at least this high (None: any height) ...
    min_top_m: float | None = None
    facing: float = 0.8  #: ... and, given normals, its points face along its normal (|cos| above this)
    lines: int = 4  #: lines tried, one after the other
    hypotheses: int = 300  #: RANSAC point pairs per line
    sample: int = 3000  #: points that score each hypothesis
    min_points: int = 50  #: a line with fewer points on it ends the search
    #: Each plane is fitted again (least squares) to the points near it this many times: a plane
    #: through two sampled points leans, and the points near a leaning plane lean with it.
    refits: int = 3


@dataclass
class WallStretch:
    """One stretch of a wall seen from above: a straight run along a vertical plane. Metres,
    the points' frame (Z up)."""

    normal: np.ndarray  #: (2,) unit normal of the plane in the floor plane (its sign is arbitrary)
    offset: float  #: the plane is {p : p[:2] . normal = offset}
    start: float  #: the run's extent along the line, the direction (-normal[1], normal[0])
    end: float
    points: np.ndarray  #: (K,) int64 indices of its points

    @property
    def direction(self) -> np.ndarray:
        """(2,) unit vector along the wall."""
        return np.array([-self.normal[1], self.normal[0]])

    def endpoints(self) -> np.ndarray:
        """(2, 2) the run's two ends on the plane, in the floor plane."""
        base = self.normal * self.offset
        return np.stack([base + self.start * self.direction, base + self.end * self.direction])


def wall_stretches(points: np.ndarray, cfg: WallConfig = WallConfig(), seed: int = 0,
                   normals: np.ndarray | None = None) -> list[WallStretch]:
    """The walls among the (N, 3) points (Z up, metres; NaN rows never): runs between the
    candidate heights, within ``tolerance_m`` of a vertical plane (facing along it, when (N, 3)
    ``normals`` are given), at least ``min_length_m`` long without a gap wider than
    ``max_gap_m``, ``min_span_m`` high (and rising to ``min_top_m``). Planes are found one
    after the other (at most ``lines``), seeded, whatever the points' order."""
    z = points[:, 2]
    ok = np.isfinite(points).all(axis=1)
    if normals is not None:
        ok &= np.isfinite(normals).all(axis=1)
    with np.errstate(invalid="ignore"):
        cand = np.flatnonzero(ok & (z > cfg.min_height_m) & (z < cfg.max_height_m))
    cand = cand[np.lexsort(points[cand].T[::-1])]  # the points' order must not matter
    out: list[WallStretch] = []
    xy = points[:, :2].astype(np.float64)
    rng = np.random.default_rng(seed)
    free = cand
    for _ in range(cfg.lines):
        if len(free) < cfg.min_points:
            break
        a, b = xy[rng.choice(free, cfg.hypotheses)], xy[rng.choice(free, cfg.hypotheses)]
        d = b - a
        length = np.linalg.norm(d, axis=1)
        good = length > 2 * cfg.tolerance_m
        if not good.any():
            break
        normal = np.c_[-d[good, 1], d[good, 0]] / length[good, None]
        offset = (normal * a[good]).sum(axis=1)
        scored = xy[free[np.sort(rng.choice(len(free), min(cfg.sample, len(free)), replace=False))]]
        best = int(np.argmax((np.abs(scored @ normal.T - offset) <= cfg.tolerance_m).sum(axis=0)))
        n, c = normal[best], offset[best]
        near = np.abs(xy[free] @ n - c) <= cfg.tolerance_m
        for _ in range(cfg.refits):  # the plane through its points (least squares), not the two sampled
            sel = free[near]
            if normals is not None:
                sel = sel[np.abs(normals[sel, :2] @ n) > cfg.facing]
            if len(sel) < 2:
                break
            n, c = _line(xy[sel], n)
            near = np.abs(xy[free] @ n - c) <= cfg.tolerance_m
        if near.sum() < cfg.min_points:
            break
        on = free[near]
        free = free[~near]
        if normals is not None:
            on = on[np.abs(normals[on, :2] @ n) > cfg.facing]
            if not len(on):
                continue
        t = xy[on] @ np.array([-n[1], n[0]])  # position along the line
        order = np.argsort(t, kind="stable")
        ts = t[order]
        breaks = np.flatnonzero(np.diff(ts) > cfg.max_gap_m)
        for first, last in zip(np.r_[0, breaks + 1], np.r_[breaks, len(ts) - 1]):
            run = on[order[first:last + 1]]
            top = z[run].max()
            if ts[last] - ts[first] >= cfg.min_length_m and top - z[run].min() >= cfg.min_span_m and \
                    (cfg.min_top_m is None or top >= cfg.min_top_m):
                rn, rc = _line(xy[run], n)  # each stretch its own plane (a map's pieces may not align)
                along = xy[run] @ np.array([-rn[1], rn[0]])
                out.append(WallStretch(rn, rc, float(along.min()), float(along.max()), run))
    return out


def _line(xy: np.ndarray, near: np.ndarray) -> tuple[np.ndarray, float]:
    """The least-squares line through (K, 2) points: its unit normal (the sign of ``near``) and offset."""
    centre = xy.mean(axis=0)
    _, _, vt = np.linalg.svd(xy - centre, full_matrices=False)
    n = vt[1] if vt[1] @ near >= 0 else -vt[1]
    return n, float(n @ centre)


def wall_points(points: np.ndarray, cfg: WallConfig = WallConfig(), seed: int = 0,
                normals: np.ndarray | None = None) -> np.ndarray:
    """(N,) bool: which of the (N, 3) points lie on one of their :func:`wall_stretches`."""
    out = np.zeros(len(points), bool)
    for stretch in wall_stretches(points, cfg, seed, normals):
        out[stretch.points] = True
    return out


def wall_corner(points: np.ndarray, walls: np.ndarray, size_m: float) -> np.ndarray:
    """(N,) bool: which of the (N, 3) points (Z up, metres, floor at z = 0) lie in the corner
    where the floor meets a wall: their height plus their horizontal distance to the nearest of
    the (M, 3) ``walls`` points (:func:`wall_points`) is under ``size_m``. Nothing with no walls."""
    out = np.zeros(len(points), bool)
    ok = np.isfinite(points).all(axis=1)
    if not len(walls) or not ok.any():
        return out
    from scipy.spatial import cKDTree

    dist, _ = cKDTree(walls[:, :2]).query(points[ok, :2], distance_upper_bound=size_m)
    out[ok] = points[ok, 2] + dist < size_m
    return out
