"""Which pixels of a posed frame lie on the floor, from a neighbouring posed frame.

The floor (z = 0 in the aligned world) maps between two views by a plane-induced homography;
warping the neighbour into the frame with it lines up floor pixels and nothing else (walls and
obstacles rise from the floor and move with parallax). Where the image has texture, a small
residual after the warp is evidence of floor and a large one evidence of not-floor; untextured
pixels carry no evidence (any surface matches itself there).
"""

from __future__ import annotations

import cv2
import numpy as np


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
