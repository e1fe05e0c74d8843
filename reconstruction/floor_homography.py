"""Which pixels of a posed frame lie on the floor, from a neighbouring posed frame or from the
frame's own metric depth.

The floor (z = 0 in the aligned world) maps between two views by a plane-induced homography;
warping the neighbour into the frame with it lines up floor pixels and nothing else (walls and
obstacles rise from the floor and move with parallax). Where the image has texture, a small
residual after the warp is evidence of floor and a large one evidence of not-floor; untextured
pixels carry no evidence (any surface matches itself there).

With a metric depth map (the depth stage's stereo), the depth the floor plane would have at each
pixel says the same more directly: a pixel as far as the floor there is floor-consistent, one
clearly nearer sees something standing on the floor (a wall, an obstacle); and each pixel's 3D
point in a frame on the floor below the camera tells how far ahead and how high it is.
"""

from __future__ import annotations

import cv2
import numpy as np

from reconstruction.align import camera_centers
from reconstruction.depth import index_homography, pixel_rays


def floor_homography(K_a: np.ndarray, cam_a_from_world: np.ndarray, K_b: np.ndarray,
                     cam_b_from_world: np.ndarray) -> np.ndarray | None:
    """(3, 3) H with x_b ~ H x_a for pixels x_a of view a that see the floor z = 0.

    Args:
        K_a, K_b: (3, 3) intrinsics (pixels of the images the homography is used on).
        cam_a_from_world, cam_b_from_world: (3, 4) poses in the Z-up world.
    Returns:
        None when the floor plane passes (nearly) through camera a.
    """
    plane_a = cam_a_from_world[:, [0, 1, 3]]  # (r1 r2 t): floor point (x, y, 1) -> camera a
    plane_b = cam_b_from_world[:, [0, 1, 3]]
    if abs(np.linalg.det(plane_a)) < 1e-9:
        return None
    return K_b @ plane_b @ np.linalg.inv(plane_a) @ np.linalg.inv(K_a)


def floor_evidence(grey_a: np.ndarray, grey_b: np.ndarray, H_ab: np.ndarray, horizon_v: float | None = None,
                   residual: float = 10.0, texture: float = 4.0) -> np.ndarray:
    """(H, W) float32 per-pixel floor evidence of view a: +1 floor-consistent, -1 not, 0 no
    evidence (untextured, outside view b, or at/above the horizon), NaN never.

    Args:
        grey_a, grey_b: (H, W) uint8 images of the two views (same size).
        H_ab: floor homography from a's pixels to b's (:func:`floor_homography`).
        residual: grey-level difference (after a 1.5 px Gaussian blur) below which a textured
            pixel is consistent; above 2x it is inconsistent, linear in between.
        texture: smallest blurred gradient magnitude (grey levels / pixel) that counts as
            texture.
    """
    h, w = grey_a.shape
    a = cv2.GaussianBlur(grey_a.astype(np.float32), (0, 0), 1.5)
    H_ab = index_homography(H_ab)
    warped = cv2.warpPerspective(grey_b.astype(np.float32), H_ab, (w, h), flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
                                 borderMode=cv2.BORDER_CONSTANT, borderValue=-1)
    inside = cv2.warpPerspective(np.ones_like(grey_b, np.float32), H_ab, (w, h),
                                 flags=cv2.INTER_NEAREST | cv2.WARP_INVERSE_MAP) > 0.5
    b = cv2.GaussianBlur(np.where(inside, warped, 0), (0, 0), 1.5)
    diff = cv2.GaussianBlur(np.abs(a - b), (0, 0), 2.0)
    grad = cv2.GaussianBlur(np.hypot(cv2.Sobel(a, cv2.CV_32F, 1, 0, ksize=3),
                                     cv2.Sobel(a, cv2.CV_32F, 0, 1, ksize=3)) / 8, (0, 0), 2.0)
    evidence = np.clip((2 * residual - diff) / residual, -1, 1) * np.clip(grad / texture - 1, 0, 1)
    inside = cv2.erode(inside.astype(np.uint8), np.ones((7, 7), np.uint8)) > 0
    evidence[~inside] = 0
    if horizon_v is not None:
        evidence[: max(0, int(np.ceil(horizon_v)) + 2)] = 0
    return evidence.astype(np.float32)


def floor_depth_evidence(depth: np.ndarray, K: np.ndarray, cam_from_world: np.ndarray, tolerance: float = 0.06,
                         rise: float = 0.15) -> np.ndarray:
    """(H, W) float32 per-pixel floor evidence of a frame from its metric depth: +1 where the
    depth is the floor plane's there (within ``tolerance``, relative), -1 where it is nearer by
    more than ``rise`` (relative: something stands on the floor), linear in between; 0 where the
    depth is unknown, farther than the floor (a reflection in a glossy floor) or the pixel's ray
    never meets the floor (at or above the horizon).

    Args:
        depth: (H, W) metres along the optical axis, NaN or <= 0 unknown.
        K: (3, 3) intrinsics of the depth map's pixels (pixel centres at +0.5).
        cam_from_world: (3, 4) pose in the Z-up metric world, floor at z = 0.
    """
    h, w = depth.shape
    up = cam_from_world[:, 2]  # world +Z in camera coordinates
    height = float(camera_centers(cam_from_world[None])[0, 2])
    down = np.einsum("i,ihw->hw", up, pixel_rays(K, h, w))  # < 0: the ray descends and meets the floor
    with np.errstate(divide="ignore", invalid="ignore"):
        floor = np.where(down < -1e-6, -height / down, np.nan)
        ratio = depth / floor
    evidence = np.clip(((1 - tolerance) - ratio) / (rise - tolerance) * -2 + 1, -1, 1)
    evidence = np.where(ratio >= 1 - tolerance, 1.0, evidence)
    known = np.isfinite(ratio) & (depth > 0) & (ratio <= 1 + tolerance) & (height > 0)
    return np.where(known, evidence, 0).astype(np.float32)


def floor_frame_points(depth: np.ndarray, K: np.ndarray, cam_from_world: np.ndarray) -> np.ndarray:
    """(H, W, 3) float32: each pixel's 3D point in the floor frame below the camera: origin on the
    floor (z = 0) under the camera centre, y ahead (the optical axis's horizontal direction), x to
    the right, z up; metres, NaN where the depth is unknown (or the camera looks straight down).

    Args:
        depth: (H, W) metres along the optical axis, NaN or <= 0 unknown.
        K: (3, 3) intrinsics of the depth map's pixels (pixel centres at +0.5).
        cam_from_world: (3, 4) pose in the Z-up metric world, floor at z = 0.
    """
    h, w = depth.shape
    R = cam_from_world[:, :3]
    centre = camera_centers(cam_from_world[None])[0]
    ahead = np.array([R[2, 0], R[2, 1], 0.0])
    if np.linalg.norm(ahead) < 1e-6:
        return np.full((h, w, 3), np.nan, np.float32)
    ahead /= np.linalg.norm(ahead)
    axes = np.stack([np.cross(ahead, [0.0, 0.0, 1.0]), ahead, [0.0, 0.0, 1.0]])  # rows: x, y, z
    rays = pixel_rays(K, h, w).reshape(3, -1)
    d = np.where(depth > 0, depth, np.nan).ravel()
    world = R.T @ (rays * d - cam_from_world[:, 3:4])
    local = axes @ (world - np.array([centre[0], centre[1], 0.0])[:, None])
    return local.T.reshape(h, w, 3).astype(np.float32)
