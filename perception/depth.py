"""Depth backends. Every depth map here is (H, W) float32, **larger = farther**, NaN where
unknown; ``Depth.metric`` says whether it is in metres or only relative (any positive scale).

The classical default, :class:`GeometricDepth`, needs no weights: a camera above a flat floor
sees floor row v at depth ``f·h / (v − v_horizon)`` (level camera, the horizon being the
forward vanishing point's row), and, in a "vertical world" (walls and objects stand upright
on the floor), every other pixel is as far as the first floor pixel below it in its column.
Given no floor mask yet, only the floor plane is filled (what the floor module merges with).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np


@dataclass
class Depth:
    """A depth map and its convention."""

    depth: np.ndarray  #: (H, W) float32, larger = farther, NaN unknown
    metric: bool  #: metres (True) or relative scale (False)
    source: str  #: backend name


@dataclass
class SceneHint:
    """What the caller knows of the camera's geometry (all optional)."""

    horizon_v: float | None = None  #: row of the horizon (pixels)
    focal_px: float | None = None
    camera_height_m: float | None = None
    floor: np.ndarray | None = None  #: (H, W) bool floor mask, once known
    #: (H, W) float32 multi-view floor evidence in -1..1 (reconstruction.floor_homography), in
    #: the input image's pixels; None: single image.
    floor_evidence: np.ndarray | None = None
    #: (N, 4) reconstructed points seen in the image: u, v (input pixels), depth along the
    #: optical axis and height above the floor, both in camera heights; None: single image.
    points: np.ndarray | None = None
    #: (H', W') float32 metric depth of the frame from the drive's geometry (metres, NaN unknown,
    #: any size: it is resized to the image); it replaces the backend's depth where known.
    depth_m: np.ndarray | None = None
    #: (H', W', 3) float32 each pixel's 3D point in the floor frame below the camera (x right,
    #: y ahead, z up from the floor; metres, NaN unknown; any size: resized to the image), from
    #: the drive's metric depth and pose; with it the depth module counts what stands in the
    #: path (:func:`perception.obstacles.depth_module`).
    floor_points: np.ndarray | None = None


class DepthBackend(Protocol):
    """A depth backend."""

    #: True when the backend needs the floor mask and horizon (it is re-run after the floor).
    uses_floor: bool

    def estimate(self, rgb: np.ndarray, hint: SceneHint) -> Depth:
        """Depth for the (H, W, 3) uint8 RGB image."""
        ...


def plane_depth(shape: tuple[int, int], horizon_v: float, focal_px: float, height: float = 1.0) -> np.ndarray:
    """(H, W) depth of a flat floor ``height`` below a level camera, NaN at and above the
    horizon (rows within one pixel of it are NaN too: depth there is unbounded)."""
    h, w = shape
    rows = np.arange(h, dtype=np.float32) + 0.5 - np.float32(horizon_v)
    with np.errstate(divide="ignore"):
        d = np.where(rows > 1.0, focal_px * height / rows, np.nan).astype(np.float32)
    return np.broadcast_to(d[:, None], (h, w)).copy()


def vertical_world_depth(floor: np.ndarray, floor_depth: np.ndarray) -> np.ndarray:
    """Every pixel as far as the first floor pixel at or below it in its column (NaN when
    there is none); floor pixels keep ``floor_depth``.

    Args:
        floor: (H, W) bool.
        floor_depth: (H, W) depth of the floor plane.
    """
    h, w = floor.shape
    rows = np.where(floor, np.arange(h)[:, None], h)
    below = np.minimum.accumulate(rows[::-1], axis=0)[::-1]  # nearest floor row at or below
    has = below < h
    cols = np.broadcast_to(np.arange(w), (h, w))
    out = np.full((h, w), np.nan, np.float32)
    out[has] = floor_depth[below[has], cols[has]]
    return out


@dataclass(frozen=True)
class GeometricDepth:
    """Classical single-image depth from the floor plane and the horizon (module doc).

    Metres when the camera height is given, else in units of the camera height."""

    uses_floor: bool = True

    def estimate(self, rgb: np.ndarray, hint: SceneHint) -> Depth:
        h, w = rgb.shape[:2]
        if hint.horizon_v is None:
            return Depth(np.full((h, w), np.nan, np.float32), False, "geometric")
        height = hint.camera_height_m or 1.0
        plane = plane_depth((h, w), hint.horizon_v, hint.focal_px or float(w), height)
        depth = plane if hint.floor is None else vertical_world_depth(hint.floor, plane)
        return Depth(depth, hint.camera_height_m is not None, "geometric")
