"""Pose accuracy against ground truth: Sim(3) alignment (Umeyama), ATE, relative rotation error."""

from __future__ import annotations

import numpy as np

from reconstruction.align import camera_centers


def umeyama(source: np.ndarray, target: np.ndarray) -> tuple[float, np.ndarray, np.ndarray]:
    """Similarity (s, R, t) minimising sum |s R source_i + t - target_i|^2 (Umeyama 1991).

    Args:
        source, target: (N, 3) corresponding points, N >= 3.
    """
    mu_s, mu_t = source.mean(axis=0), target.mean(axis=0)
    xs, xt = source - mu_s, target - mu_t
    cov = xt.T @ xs / len(source)
    U, D, Vt = np.linalg.svd(cov)
    E = np.eye(3)
    if np.linalg.det(U) * np.linalg.det(Vt) < 0:
        E[2, 2] = -1
    R = U @ E @ Vt
    var = (xs ** 2).sum() / len(source)
    s = float(np.trace(np.diag(D) @ E) / var)
    return s, R, mu_t - s * R @ mu_s


def camera_alignment(cam_from_world: np.ndarray, gt_world_from_cam: np.ndarray, reach: float = 0.5
                     ) -> tuple[float, np.ndarray, np.ndarray]:
    """Similarity (s, R, t) from an estimated world to the ground truth's, from whole cameras.

    The camera centres alone leave the rotation about a nearly straight path (a hand-held
    sweep, a corridor drive) loosely fixed: on 7-Scenes an ICP of the map onto the truth then
    still turned it by 8 degrees. So each camera also contributes the points ``reach`` (ground
    truth units) along its three axes, in both frames (ours scaled by the centres' first fit).

    Args:
        cam_from_world: (N, 3, 4) estimated cameras; gt_world_from_cam: (N, 4, 4) the truth's.
    Returns:
        (s, R, t) with gt ~ s R est + t.
    """
    c_est = camera_centers(cam_from_world)
    c_gt = gt_world_from_cam[:, :3, 3]
    s, _, _ = umeyama(c_est, c_gt)
    axes_est = cam_from_world[:, :, :3]  # row k of cam_from_world's rotation: camera axis k in world coordinates
    axes_gt = np.transpose(gt_world_from_cam[:, :3, :3], (0, 2, 1))
    src = np.concatenate([c_est] + [c_est + reach / s * axes_est[:, k] for k in range(3)])
    dst = np.concatenate([c_gt] + [c_gt + reach * axes_gt[:, k] for k in range(3)])
    return umeyama(src, dst)


def ate_rmse(est_centers: np.ndarray, gt_centers: np.ndarray) -> tuple[float, tuple[float, np.ndarray, np.ndarray]]:
    """Absolute trajectory error (RMSE of camera centres, target units) after Sim(3) alignment.

    Returns:
        (rmse, (s, R, t)) with gt ~ s R est + t.
    """
    s, R, t = umeyama(est_centers, gt_centers)
    residual = (s * est_centers @ R.T + t) - gt_centers
    return float(np.sqrt((residual ** 2).sum(axis=1).mean())), (s, R, t)


def rotation_angle_deg(R: np.ndarray) -> np.ndarray:
    """Rotation angle (degrees) of one (3, 3) or many (N, 3, 3) rotation matrices."""
    trace = np.trace(R, axis1=-2, axis2=-1)
    return np.degrees(np.arccos(np.clip((trace - 1) / 2, -1.0, 1.0)))


def relative_rotation_error_deg(est_cam_from_world: np.ndarray, gt_cam_from_world: np.ndarray) -> float:
    """Mean angle (degrees) between estimated and true rotations from each frame to the next.

    Args:
        est_cam_from_world, gt_cam_from_world: (N, 3, >=3) in drive order; only rotations are used.
    """
    Re, Rg = est_cam_from_world[:, :3, :3], gt_cam_from_world[:, :3, :3]
    rel_e = Re[1:] @ np.transpose(Re[:-1], (0, 2, 1))
    rel_g = Rg[1:] @ np.transpose(Rg[:-1], (0, 2, 1))
    return float(rotation_angle_deg(rel_e @ np.transpose(rel_g, (0, 2, 1))).mean())
