"""Walls in one frame's metric 3D points: long vertical planes.

A wall is what the obstacle module must not call an obstacle: a low camera 2 m from a wall sees
it only up to about 1 m, as high as a box or a desk. What tells the wall from an object standing
there is its length: seen from above, a wall's points lie along one straight line, without a
gap, for metres; objects are shorter (a desk 1.2 m, an open shelf 1.2 m, a steel frame 0.9 m)
or stand in front of it. Lines are found one after the other by RANSAC on the points' floor
positions (seeded: the same points give the same walls).

Points are in a frame on the floor below the camera: x to the right, y ahead, z up, metres.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class WallConfig:
    """Settings of :func:`wall_points`. Lengths in metres."""

    min_length_m: float = 1.5  #: a wall runs at least this far ...
    max_gap_m: float = 0.15  #: ... with no gap (seen from above) wider than this
    tolerance_m: float = 0.06  #: a wall's points lie this near its line (stereo errs ~2 % at 3 m)
    min_height_m: float = 0.06  #: points between these heights are candidates (the floor and
    max_height_m: float = 2.5  #: the ceiling are not)
    lines: int = 4  #: lines tried, one after the other
    hypotheses: int = 300  #: RANSAC point pairs per line
    sample: int = 3000  #: points that score each hypothesis
    min_points: int = 50  #: fewer candidates than this: no line is tried


def wall_points(points: np.ndarray, cfg: WallConfig = WallConfig(), seed: int = 0) -> np.ndarray:
    """(N,) bool: which of the (N, 3) points (floor frame, metres; NaN rows never) lie on a wall:
    between the candidate heights, within ``tolerance_m`` of a vertical plane, in a stretch of it
    at least ``min_length_m`` long without a gap wider than ``max_gap_m``."""
    z = points[:, 2]
    with np.errstate(invalid="ignore"):
        cand = np.flatnonzero(np.isfinite(points).all(axis=1) & (z > cfg.min_height_m) & (z < cfg.max_height_m))
    out = np.zeros(len(points), bool)
    xy = points[:, :2].astype(np.float64)
    rng = np.random.default_rng(seed)
    free = cand
    for _ in range(cfg.lines):
        if len(free) < cfg.min_points:
            break
        a, b = xy[rng.choice(free, cfg.hypotheses)], xy[rng.choice(free, cfg.hypotheses)]
        d = b - a
        length = np.linalg.norm(d, axis=1)
        ok = length > 2 * cfg.tolerance_m
        if not ok.any():
            break
        normal = np.c_[-d[ok, 1], d[ok, 0]] / length[ok, None]
        offset = (normal * a[ok]).sum(axis=1)
        scored = xy[free[rng.choice(len(free), min(cfg.sample, len(free)), replace=False)]]
        best = int(np.argmax((np.abs(scored @ normal.T - offset) <= cfg.tolerance_m).sum(axis=0)))
        n, c = normal[best], offset[best]
        on = free[np.abs(xy[free] @ n - c) <= cfg.tolerance_m]
        t = xy[on] @ np.array([-n[1], n[0]])  # position along the line
        order = np.argsort(t)
        ts = t[order]
        breaks = np.flatnonzero(np.diff(ts) > cfg.max_gap_m)
        for first, last in zip(np.r_[0, breaks + 1], np.r_[breaks, len(ts) - 1]):
            if ts[last] - ts[first] >= cfg.min_length_m:
                out[on[order[first:last + 1]]] = True
        free = np.setdiff1d(free, on, assume_unique=True)
    return out
