"""Ray-cast rendering of the demo site with open3d's RaycastingScene: RGB, depth, labels.

Pixel convention (COLMAP's): pixel (col, row) covers [col, col+1) x [row, row+1) and its centre
is at (col + 0.5, row + 0.5); K maps camera coordinates (OpenCV axes: x right, y down,
z forward) to those continuous pixel coordinates.
"""

from __future__ import annotations

import zlib
from dataclasses import dataclass

import numpy as np
import open3d as o3d

from data.scene import CEILING_Z, Placement, SceneObject
from data.textures import GLOSS, Noise, material_color


@dataclass
class Render:
    """One rendered view. Shapes are (H, W[, 3])."""

    rgb: np.ndarray  #: uint8 (H, W, 3)
    depth: np.ndarray  #: float32 metres along the optical axis (z in camera), 0 where nothing was hit
    object_id: np.ndarray  #: int32 index into the scene's object list, -1 where nothing was hit
    points_world: np.ndarray  #: float32 (H, W, 3) hit points in world coordinates (NaN where none)


def ceiling_lights(rects: list[tuple[float, float, float, float]], spacing: float = 3.0) -> np.ndarray:
    """(L, 3) positions of the ceiling lights: a grid over each floor rectangle (x0, y0, x1, y1),
    5 cm under the ceiling."""
    lights = []
    for x0, y0, x1, y1 in rects:
        nx, ny = max(1, round((x1 - x0) / spacing)), max(1, round((y1 - y0) / spacing))
        for i in range(nx):
            for j in range(ny):
                lights.append((x0 + (i + 0.5) * (x1 - x0) / nx, y0 + (j + 0.5) * (y1 - y0) / ny, CEILING_Z - 0.05))
    return np.asarray(lights, np.float32)


class SiteRenderer:
    """Renders views of one version of the site; build once, render many frames."""

    def __init__(self, objects: list[SceneObject], seed: int):
        self.objects = objects
        self.noise = Noise(seed)
        self.lights = ceiling_lights([tuple(r) for o in objects for r in o.params.get("rects", ())])
        self.scene = o3d.t.geometry.RaycastingScene()
        self._object_of_geometry: dict[int, int] = {}
        for index, obj in enumerate(objects):
            mesh = o3d.t.geometry.TriangleMesh()
            mesh.vertex.positions = o3d.core.Tensor(np.asarray(obj.mesh.vertices, np.float32))
            mesh.triangle.indices = o3d.core.Tensor(np.asarray(obj.mesh.faces, np.uint32))
            self._object_of_geometry[self.scene.add_triangles(mesh)] = index
        self._geometry_to_object = np.full(max(self._object_of_geometry) + 2, -1, np.int32)
        for g, i in self._object_of_geometry.items():
            self._geometry_to_object[g] = i

    def render(self, K: np.ndarray, cam_from_world: np.ndarray, width: int, height: int,
               noise_sigma: float = 0.0, rng: np.random.Generator | None = None) -> Render:
        """Render a pinhole view.

        Args:
            K: (3, 3) intrinsics in COLMAP's pixel convention.
            cam_from_world: (3, 4) or (4, 4) rigid transform, OpenCV camera axes.
            width, height: image size in pixels.
            noise_sigma: std of additive sensor noise in 8-bit units (needs ``rng``).
        """
        R, t = cam_from_world[:3, :3], cam_from_world[:3, 3]
        center_world = -R.T @ t
        cols, rows = np.meshgrid(np.arange(width) + 0.5, np.arange(height) + 0.5)
        pix = np.stack([cols, rows, np.ones_like(cols)], axis=-1).reshape(-1, 3)
        dirs_cam = pix @ np.linalg.inv(K).T  # z = 1: the ray parameter is the depth
        dirs_world = dirs_cam @ R  # (R.T @ d) for each row
        rays = np.concatenate([np.broadcast_to(center_world, dirs_world.shape), dirs_world], axis=1)
        hit = self.scene.cast_rays(o3d.core.Tensor(rays.astype(np.float32)), nthreads=0)
        t_hit = hit["t_hit"].numpy()
        valid = np.isfinite(t_hit)
        geometry = hit["geometry_ids"].numpy().astype(np.int64)
        object_id = np.where(valid, self._geometry_to_object[np.minimum(geometry, len(self._geometry_to_object) - 1)], -1)
        normals = hit["primitive_normals"].numpy()
        points = center_world[None, :] + dirs_world * np.where(valid, t_hit, np.nan)[:, None]

        rgb = np.zeros((pix.shape[0], 3), np.float32)
        view = dirs_world / np.linalg.norm(dirs_world, axis=1, keepdims=True)
        for index in np.unique(object_id[valid]):
            sel = np.flatnonzero(object_id == index)
            obj = self.objects[index]
            p, n = points[sel], normals[sel]
            # Face the normal towards the camera (thin parts are seen from both sides).
            n = np.where((_dot(n, view[sel]) > 0)[:, None], -n, n)
            if obj.placement is not None:  # an obstacle keeps its look when it moves: its own frame, its own salt
                u, v = _triplanar(*_local(p, n, obj.placement))
                salt = zlib.crc32(obj.name.encode()) % 100_000
            else:
                u, v = _triplanar(p, n)
                salt = index
            albedo = material_color(obj.material, u, v, self.noise, salt=salt)
            rgb[sel] = self._shade(albedo, p, n, view[sel], obj.material)
        if noise_sigma > 0:
            rgb += (rng or np.random.default_rng(0)).normal(0, noise_sigma / 255.0, rgb.shape).astype(np.float32)
        rgb8 = (np.clip(rgb, 0, 1) ** (1 / 2.2) * 255 + 0.5).astype(np.uint8)
        shape = (height, width)
        return Render(
            rgb=rgb8.reshape(height, width, 3),
            depth=np.where(valid, t_hit, 0).astype(np.float32).reshape(shape),
            object_id=object_id.astype(np.int32).reshape(shape),
            points_world=points.astype(np.float32).reshape(height, width, 3),
        )

    def _shade(self, albedo: np.ndarray, p: np.ndarray, n: np.ndarray, view: np.ndarray, material: str) -> np.ndarray:
        """Ambient + Lambert + glossy reflection of the ceiling lights (no shadows), linear RGB.

        Glossy materials add a Fresnel-weighted sheen (Schlick) that brightens towards grazing
        angles, and Blinn-Phong highlights of the lights; both depend on the viewpoint, as the
        reflections on a polished floor do.
        """
        diffuse = np.full(len(p), 0.12, np.float32)
        specular = np.zeros(len(p), np.float32)
        strength, shininess = GLOSS.get(material, (0.0, 1.0))
        for light in self.lights:
            to_light = light[None, :] - p
            dist2 = _dot(to_light, to_light)
            towards = to_light / np.sqrt(dist2)[:, None]
            falloff = 4.0 / (4.0 + dist2)
            diffuse += 0.45 * np.maximum(0, _dot(n, towards)) * falloff
            if strength > 0:
                half = towards - view
                half /= np.sqrt(_dot(half, half))[:, None]
                # Highlights are not dimmed with distance as much as diffuse light: a polished
                # floor mirrors lights far down the corridor.
                specular += strength * np.maximum(0, _dot(n, half)) ** shininess * np.sqrt(falloff)
        if strength > 0:
            cos_view = np.abs(_dot(n, view))
            specular += strength * 0.25 * (0.04 + 0.96 * (1 - cos_view) ** 5)
        return albedo * diffuse[:, None] + specular[:, None]


def _dot(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(N,) row-wise dot products of (N, 3) arrays, summed in ``np.sum``'s order (the same
    values) without its slow reduction over a length-3 axis."""
    return a[:, 0] * b[:, 0] + a[:, 1] * b[:, 1] + a[:, 2] * b[:, 2]


def _local(p: np.ndarray, n: np.ndarray, at: Placement) -> tuple[np.ndarray, np.ndarray]:
    """(N, 3) world points and normals in an obstacle's own frame (its footprint centre, its yaw)."""
    c, s = np.cos(at.yaw), np.sin(at.yaw)
    R = np.array([[c, s, 0.0], [-s, c, 0.0], [0.0, 0.0, 1.0]], np.float32)  # world -> object: Rz(-yaw)
    return (p - np.array([at.x, at.y, 0.0], np.float32)) @ R.T, n @ R.T


def _triplanar(p: np.ndarray, n: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Surface coordinates (m) by projecting along the dominant normal axis; v is the height on
    vertical surfaces."""
    axis = np.argmax(np.abs(n), axis=1)
    u = np.where(axis == 0, p[:, 1], p[:, 0])
    v = np.where(axis == 2, p[:, 1], p[:, 2])
    return u.astype(np.float32), v.astype(np.float32)
