"""Camera framing: a view that puts a box (the map) in the part of the canvas that the panels
leave free, filling a chosen share of it.

Conventions: world frame Z up, metres; the browser's camera looks along ``look_at - position``
with a vertical field of view ``fov_y`` (radians) and the canvas's aspect (width / height).
Canvas regions are fractions of the canvas, (left, top, right, bottom) with 0 at the left / top.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class View:
    """A camera placement: ``position`` and ``look_at`` (3,), world frame, metres."""

    position: np.ndarray
    look_at: np.ndarray


def _axes(forward: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Right, up and forward unit vectors of a camera looking along ``forward`` with Z up."""
    f = forward / np.linalg.norm(forward)
    right = np.cross(f, [0.0, 0.0, 1.0])
    right /= max(np.linalg.norm(right), 1e-12)
    return right, np.cross(right, f), f


def project(points: np.ndarray, view: View, fov_y: float, aspect: float) -> np.ndarray:
    """(N, 2) canvas fractions (x right, y down; 0..1 across the canvas) of world points (N, 3)
    seen from ``view``; points behind the camera get NaN."""
    right, up, fwd = _axes(np.asarray(view.look_at, float) - view.position)
    d = np.asarray(points, float) - view.position
    z = d @ fwd
    t = np.tan(fov_y / 2)
    with np.errstate(divide="ignore", invalid="ignore"):
        x = 0.5 + (d @ right) / (z * t * aspect) / 2
        y = 0.5 - (d @ up) / (z * t) / 2
    out = np.c_[x, y]
    out[z <= 1e-9] = np.nan
    return out


def frame_box(lo: np.ndarray, hi: np.ndarray, fov_y: float, aspect: float,
              free: tuple[float, float, float, float] = (0.0, 0.0, 1.0, 1.0), *, fill: float = 0.8,
              elevation_deg: float = 50.0) -> View:
    """A view of the box ``lo``..``hi`` (3,), ``elevation_deg`` down, that puts the box's
    projection in the middle of the ``free`` region, its larger relative side filling ``fill`` of
    that region's. Of the eight compass directions it looks from the one whose view covers most
    of the region (a long map lies across a wide region, along a tall one); ties go to a view
    across the long side.

    Args:
        fov_y: the camera's vertical field of view, radians; aspect: canvas width / height.
        free: (left, top, right, bottom) of the free region, canvas fractions.
    """
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    size = np.maximum(hi - lo, 1e-3)
    corners = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])
    across = 1.5 * np.pi if size[0] >= size[1] else np.pi  # from -y when x is the long side, else from -x
    best, best_cover = None, -1.0
    for k in range(8):
        azimuth = across + k * np.pi / 4
        view = _frame_from(corners, (lo + hi) / 2, np.array([np.cos(azimuth), np.sin(azimuth)]), fov_y, aspect, free,
                           fill, np.radians(elevation_deg))
        uv = project(corners, view, fov_y, aspect)
        cover = float(np.prod(uv.max(axis=0) - uv.min(axis=0)) / ((free[2] - free[0]) * (free[3] - free[1])))
        if cover > best_cover + 1e-6:
            best, best_cover = view, cover
    return best


def _frame_from(corners: np.ndarray, centre: np.ndarray, side: np.ndarray, fov_y: float, aspect: float,
                free: tuple[float, float, float, float], fill: float, elevation: float) -> View:
    """:func:`frame_box` from one direction: ``side`` (2,) the unit floor-plane direction from
    the box's centre towards the camera, ``elevation`` radians."""
    back = np.r_[np.cos(elevation) * side, np.sin(elevation)]  # from the centre towards the camera
    right, up, fwd = _axes(-back)
    left, top, rgt, bottom = free
    want = np.array([(left + rgt) / 2, (top + bottom) / 2])
    span = np.array([rgt - left, bottom - top]) * fill
    distance = float(np.linalg.norm(corners.max(axis=0) - corners.min(axis=0)))
    position = centre + distance * back
    t = np.tan(fov_y / 2)
    for _ in range(30):  # a few rounds: the depth scales the projection, a shift moves it
        depth = float((centre - position) @ fwd)
        uv = project(corners, View(position, position + fwd * depth), fov_y, aspect)
        if np.isnan(uv).any():
            position = position + distance * back
            continue
        zoom = float(np.max((uv.max(axis=0) - uv.min(axis=0)) / span))
        mid = (uv.max(axis=0) + uv.min(axis=0)) / 2
        # The centre's canvas-fraction offset at the box's depth, in metres along the camera's axes.
        shift = 2 * (mid - want) * depth * t * np.array([aspect, 1.0])
        position = position + shift[0] * right - shift[1] * up - fwd * depth * (zoom - 1.0)
        if abs(zoom - 1) < 1e-3 and np.abs(mid - want).max() < 1e-3:
            break
    return View(position, position + fwd * float((centre - position) @ fwd))
