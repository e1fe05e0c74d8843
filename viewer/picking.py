"""Server-side picking: a click ray against the map's mesh (open3d's ``RaycastingScene``, a BVH:
microseconds per ray), the vertex nearest the hit, and where a world point lies in a frame."""

from __future__ import annotations

from dataclasses import dataclass
from itertools import pairwise

import numpy as np
import open3d as o3d


@dataclass(frozen=True)
class Hit:
    point: np.ndarray  #: (3,) world frame, metres
    vertex: int  #: the hit triangle's vertex nearest the hit point
    distance_m: float  #: along the ray


class MeshPicker:
    """Ray casting against a triangle mesh.

    Args:
        vertices: (V, 3) world frame, metres; faces: (F, 3) vertex indices.
    """

    def __init__(self, vertices: np.ndarray, faces: np.ndarray):
        self.vertices = np.asarray(vertices, np.float32)
        self.faces = np.asarray(faces, np.uint32)
        self._used: np.ndarray | None = None  # the vertices faces use, found at the first near-miss
        self._scene = o3d.t.geometry.RaycastingScene()
        if len(self.faces):
            self._scene.add_triangles(o3d.core.Tensor(self.vertices), o3d.core.Tensor(self.faces))

    def cast(self, origin: np.ndarray, direction: np.ndarray) -> Hit | None:
        """The first hit of the ray ``origin + t · direction`` (t > 0), or None."""
        if not len(self.faces):
            return None
        d = np.asarray(direction, np.float64)
        d = d / max(np.linalg.norm(d), 1e-12)
        ray = np.r_[np.asarray(origin, np.float64), d].astype(np.float32)[None]
        ans = self._scene.cast_rays(o3d.core.Tensor(ray))
        t = float(ans["t_hit"].numpy()[0])
        if not np.isfinite(t):
            return None
        point = np.asarray(origin, np.float64) + t * d
        tri = self.faces[int(ans["primitive_ids"].numpy()[0])]
        nearest = int(tri[np.argmin(np.linalg.norm(self.vertices[tri] - point, axis=1))])
        return Hit(point, nearest, t)

    def cast_near(self, origin: np.ndarray, direction: np.ndarray, max_angle_deg: float) -> Hit | None:
        """The first hit of the ray, or, when it misses, the mesh vertex nearest the camera among
        those within ``max_angle_deg`` of the ray (a click just beside the surface); None when
        there is none."""
        hit = self.cast(origin, direction)
        if hit is not None or not len(self.faces):
            return hit
        if self._used is None:
            self._used = np.unique(self.faces)
        o = np.asarray(origin, np.float64)
        d = np.asarray(direction, np.float64)
        d = d / max(np.linalg.norm(d), 1e-12)
        rel = self.vertices[self._used].astype(np.float64) - o
        along = rel @ d
        off = np.linalg.norm(rel - along[:, None] * d, axis=1)
        near = np.flatnonzero((along > 0) & (off <= along * np.tan(np.radians(max_angle_deg))))
        if not len(near):
            return None
        k = near[np.argmin(along[near])]
        return Hit(self.vertices[self._used[k]].astype(np.float64), int(self._used[k]), float(np.linalg.norm(rel[k])))

    def snap_path(self, points: np.ndarray, step_m: float, lift_m: float = 0.5) -> np.ndarray:
        """Densify a polyline to ``step_m`` and drop each sample onto the surface below it (a
        vertical ray from ``lift_m`` above); samples with nothing below keep their height.

        Args:
            points: (N, 3) world frame, metres. Returns (M, 3), M >= N.
        """
        p = np.asarray(points, np.float64)
        if len(p) < 2:
            return p
        out = [p[0]]
        for a, b in pairwise(p):
            n = max(int(np.ceil(np.linalg.norm(b - a) / step_m)), 1)
            out.extend(a + (b - a) * (np.arange(1, n + 1)[:, None] / n))
        dense = np.asarray(out)
        if not len(self.faces):
            return dense
        rays = np.c_[dense + [0, 0, lift_m], np.tile([0.0, 0.0, -1.0], (len(dense), 1))].astype(np.float32)
        t = self._scene.cast_rays(o3d.core.Tensor(rays))["t_hit"].numpy()
        ok = np.isfinite(t) & (t < 2 * lift_m)
        dense[ok, 2] = dense[ok, 2] + lift_m - t[ok]
        return dense


def project(point: np.ndarray, world_from_cam: np.ndarray, K: np.ndarray) -> tuple[float, float] | None:
    """Pixel (u, v) of a world point in a frame (K at the frame's size), None when behind it."""
    cam_from_world = np.linalg.inv(world_from_cam)
    pc = cam_from_world[:3, :3] @ np.asarray(point, float) + cam_from_world[:3, 3]
    if pc[2] <= 1e-6:
        return None
    uv = K @ (pc / pc[2])
    return float(uv[0]), float(uv[1])
