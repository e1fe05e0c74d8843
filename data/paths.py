"""Drive paths on the floor plan: straight runs joined by circular arcs, driven at constant speed.

A path maps an arc length ``s`` (metres from its start) to the robot's position (x, y) in
metres and heading in radians (from +x, counter-clockwise). The demo's path and the random
layouts' paths are both :class:`RoundedPath`s: a polyline of waypoints whose corners are
rounded with a given radius.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np


@dataclass(frozen=True)
class _Piece:
    start: float  #: arc length at the piece's start (m)
    length: float
    p0: np.ndarray  #: (2,) start point
    heading0: float  #: heading at the start (rad)
    turn: float = 0.0  #: signed curvature (1/m); 0 for a straight run


@dataclass(frozen=True)
class RoundedPath:
    """Waypoints (x, y) in metres joined by straight runs, each corner rounded by an arc of
    ``radius`` (shrunk where the runs beside it are too short)."""

    waypoints: tuple[tuple[float, float], ...]
    radius: float = 1.0
    _pieces: list[_Piece] = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        pts = np.asarray(self.waypoints, float)
        if len(pts) < 2:
            raise ValueError("a path needs at least two waypoints")
        d = np.diff(pts, axis=0)
        lengths = np.linalg.norm(d, axis=1)
        headings = np.arctan2(d[:, 1], d[:, 0])
        # Tangent length of each corner's arc: radius * tan(angle / 2), at most half of each run.
        cut = np.zeros(len(pts))
        turns = np.zeros(len(pts))
        radii = np.zeros(len(pts))
        for k in range(1, len(pts) - 1):
            turn = math.remainder(headings[k] - headings[k - 1], 2 * math.pi)
            if abs(turn) < 1e-9:
                continue
            tangent = min(self.radius * math.tan(abs(turn) / 2), lengths[k - 1] / 2, lengths[k] / 2)
            cut[k], turns[k], radii[k] = tangent, turn, tangent / math.tan(abs(turn) / 2)
        pieces: list[_Piece] = []
        s = 0.0
        for k in range(len(d)):
            u = d[k] / lengths[k]
            start = pts[k] + u * cut[k]
            run = lengths[k] - cut[k] - cut[k + 1]
            pieces.append(_Piece(s, run, start, float(headings[k])))
            s += run
            if k + 1 < len(pts) - 1 and turns[k + 1] != 0:
                arc = radii[k + 1] * abs(turns[k + 1])
                pieces.append(_Piece(s, arc, start + u * run, float(headings[k]),
                                     math.copysign(1.0 / radii[k + 1], turns[k + 1])))
                s += arc
        object.__setattr__(self, "_pieces", pieces)

    @property
    def length(self) -> float:
        """Total arc length (m)."""
        last = self._pieces[-1]
        return last.start + last.length

    def pose(self, s: float) -> tuple[np.ndarray, float]:
        """Robot position (x, y) in metres and heading (rad, from +x) at arc length ``s`` (m),
        clipped to the path."""
        s = float(np.clip(s, 0.0, self.length))
        piece = next((p for p in self._pieces if s <= p.start + p.length), self._pieces[-1])
        t = s - piece.start
        h0 = piece.heading0
        if piece.turn == 0.0:
            return piece.p0 + t * np.array([math.cos(h0), math.sin(h0)]), h0
        r = 1.0 / piece.turn  # signed: positive turns left
        h = h0 + t * piece.turn
        centre = piece.p0 + r * np.array([-math.sin(h0), math.cos(h0)])
        return centre + r * np.array([math.sin(h), -math.cos(h)]), h

    def polyline(self, step_m: float = 0.1) -> np.ndarray:
        """(N, 2) points along the path every ``step_m`` metres (both ends included)."""
        n = max(2, int(math.ceil(self.length / step_m)) + 1)
        return np.array([self.pose(s)[0] for s in np.linspace(0.0, self.length, n)])
