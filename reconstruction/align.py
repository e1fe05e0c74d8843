"""Gravity and scale: turn an SfM model into the map's world frame (metres, Z up, floor z = 0).

**Up** comes from the floor: a RANSAC plane through the sparse points below the cameras whose
normal agrees with the cameras' mean up direction (a robot camera is mounted upright), refined
by least squares on its inliers. Without such a plane, the camera up direction is used, and the
alignment says so. **Scale** comes, in this order of preference, from a user factor, from the
known camera height above the floor (a robot's mount), or from the robot's speed and the frame
timestamps; each gives an uncertainty (relative standard error of the estimate). The world's
x axis is the first camera's viewing direction on the floor, its origin that camera's foot.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Literal

import numpy as np


@dataclass(frozen=True)
class AlignConfig:
    """How to find up and scale. Lengths in metres, speeds in m/s, angles in degrees."""

    #: Height of the camera above the floor; None when unknown (a hand-held drive).
    camera_height_m: float | None = 0.3
    #: Robot speed, used for scale when there is no camera height (needs timestamps).
    speed_m_s: float | None = None
    #: A user's SfM-to-metres factor; overrides everything else.
    scale_factor: float | None = None
    #: Largest angle between the floor normal and the cameras' up direction to accept a plane.
    max_floor_tilt_deg: float = 25.0
    #: RANSAC inlier distance, as a fraction of the median camera-to-point distance.
    plane_threshold: float = 0.01
    ransac_iterations: int = 2000
    seed: int = 0


@dataclass
class Alignment:
    """world = scale * R @ sfm + t (a similarity), and how it was found."""

    world_from_sfm: np.ndarray  #: (4, 4) similarity; its upper-left 3x3 is scale * R
    scale: float  #: metres per SfM unit
    scale_source: Literal["user", "camera_height", "speed", "none"]
    scale_uncertainty: float | None  #: relative standard error of ``scale`` (None if unknown)
    up_source: Literal["floor_plane", "camera_up"]
    floor_normal_sfm: list[float] | None  #: unit normal of the floor plane in the SfM frame
    floor_inliers: int
    up_agreement_deg: float | None  #: angle between the floor normal and the cameras' up
    camera_height_sfm: float | None  #: median camera height above the floor, SfM units

    def to_dict(self) -> dict:
        d = asdict(self)
        d["world_from_sfm"] = self.world_from_sfm.tolist()
        return d


def camera_centers(cam_from_world: np.ndarray) -> np.ndarray:
    """(N, 3) camera centres from (N, 3, 4) cam_from_world."""
    R, t = cam_from_world[:, :, :3], cam_from_world[:, :, 3]
    return -np.einsum("nji,nj->ni", R, t)


def _angle_deg(a: np.ndarray, b: np.ndarray) -> float:
    c = float(np.dot(a, b) / (np.linalg.norm(a) * np.linalg.norm(b)))
    return float(np.degrees(np.arccos(np.clip(c, -1.0, 1.0))))


def camera_up(cam_from_world: np.ndarray, min_spread: float = 0.05) -> np.ndarray:
    """Up direction in the SfM frame from the cameras' axes.

    Cameras are held or mounted with little roll, so their x axes are nearly horizontal: up is
    the direction most perpendicular to all of them, whatever the cameras' pitch (a hand-held
    camera looking 30 degrees down still has a horizontal x axis). When the x axes barely vary
    (a straight drive) that direction is undetermined, and up is the mean of the cameras' up
    axes (minus OpenCV's y, which points down), made perpendicular to the common x axis.
    """
    x_axes = cam_from_world[:, 0, :3]
    minus_y = -cam_from_world[:, 1, :3].mean(axis=0)
    eigval, eigvec = np.linalg.eigh(x_axes.T @ x_axes)  # ascending
    if eigval[1] > min_spread * eigval[2]:
        up = eigvec[:, 0]
    else:
        main = eigvec[:, 2]
        up = minus_y - (minus_y @ main) * main
    up = up / np.linalg.norm(up)
    return up if up @ minus_y > 0 else -up


def _fit_plane(points: np.ndarray) -> tuple[np.ndarray, float]:
    """Least-squares plane n.x + d = 0 (unit n)."""
    c = points.mean(axis=0)
    _, _, vt = np.linalg.svd(points - c, full_matrices=False)
    n = vt[2]
    return n, -float(n @ c)


def find_floor(points: np.ndarray, centers: np.ndarray, up_hint: np.ndarray, cfg: AlignConfig
               ) -> tuple[np.ndarray, float, int] | None:
    """RANSAC for the floor: a plane below every camera, its normal near ``up_hint``.

    Returns:
        (unit normal pointing up, offset d with n.x + d = 0, inliers), or None.
    """
    up_hint = up_hint / np.linalg.norm(up_hint)
    heights = points @ up_hint
    below = points[heights < np.median(centers @ up_hint)]
    if len(below) < 30:
        return None
    scale = float(np.median(np.linalg.norm(points - centers.mean(axis=0), axis=1)))
    threshold = cfg.plane_threshold * scale
    rng = np.random.default_rng(cfg.seed)
    cos_max = np.cos(np.radians(cfg.max_floor_tilt_deg))
    best: tuple[int, float, np.ndarray, float] | None = None
    for _ in range(cfg.ransac_iterations):
        sample = below[rng.choice(len(below), 3, replace=False)]
        n = np.cross(sample[1] - sample[0], sample[2] - sample[0])
        norm = np.linalg.norm(n)
        if norm < 1e-12:
            continue
        n /= norm
        if n @ up_hint < 0:
            n = -n
        if n @ up_hint < cos_max:
            continue
        d = -float(n @ sample[0])
        if np.any(centers @ n + d <= 0):
            continue  # the floor is below every camera
        residual = np.abs(below @ n + d)
        if np.sum(residual < threshold) < 20:
            continue
        # MSAC score (inliers weighted by how well they fit): plain inlier counts tie between
        # planes tilted within the band. Among equals, the lower plane (a table top is not
        # the floor).
        score = float(np.sum(np.maximum(0.0, 1.0 - (residual / threshold) ** 2)))
        lowness = -float(np.median(centers @ n + d))
        if best is None or (score, -lowness) > (best[0], -best[1]):
            best = (score, lowness, n, d)
    if best is None:
        return None
    n, d = best[2], best[3]
    # Refine with a band that shrinks with the camera height, each band refitted until the
    # plane stops moving: metric scale from a 30 cm mount needs the floor's offset to a few
    # millimetres, skirtings or rugs sit within the RANSAC band, and a single refit per band
    # kept a 0.35-degree RANSAC tilt at 0.19 degrees (a 3.6 % scale error on the demo drive).
    for band in (0.1, 0.05, 0.03):
        for _ in range(20):
            height = float(np.median(centers @ n + d))
            inl = below[np.abs(below @ n + d) < band * height]
            if len(inl) < 20:
                break
            n2, d2 = _fit_plane(inl)
            n2, d2 = (n2, d2) if n2 @ n > 0 else (-n2, -d2)
            moved = float(np.linalg.norm(n2 - n)) > 1e-6 or abs(d2 - d) > 1e-6 * height
            n, d = n2, d2
            if not moved:
                break
    return n, d, int(np.sum(np.abs(below @ n + d) < threshold))


def align(cam_from_world: np.ndarray, points: np.ndarray, timestamps: np.ndarray | None = None,
          cfg: AlignConfig = AlignConfig()) -> Alignment:
    """Similarity from the SfM frame to the world frame (metres, Z up, floor at z = 0).

    Args:
        cam_from_world: (N, 3, 4) registered cameras, in drive order, SfM frame.
        points: (M, 3) sparse points, SfM frame.
        timestamps: (N,) seconds of those frames, or None.
    """
    centers = camera_centers(cam_from_world)
    up_hint = camera_up(cam_from_world)
    floor = find_floor(points, centers, up_hint, cfg)
    if floor is not None:
        n, d, inliers = floor
        up_source, agreement = "floor_plane", _angle_deg(n, up_hint)
        heights = centers @ n + d
    else:
        n, inliers, agreement = up_hint, 0, None
        up_source = "camera_up"
        d = -float(np.min(centers @ n))  # no floor found: z = 0 at the lowest camera
        heights = None
    height_sfm = float(np.median(heights)) if heights is not None else None

    scale, source, unc = 1.0, "none", None
    if cfg.scale_factor is not None:
        scale, source, unc = float(cfg.scale_factor), "user", 0.0
    elif cfg.camera_height_m is not None and heights is not None and height_sfm > 0:
        scale, source = cfg.camera_height_m / height_sfm, "camera_height"
        mad = 1.4826 * float(np.median(np.abs(heights - height_sfm)))
        unc = mad / height_sfm / np.sqrt(len(heights))
    elif cfg.speed_m_s is not None and timestamps is not None and len(centers) > 2:
        steps = np.linalg.norm(np.diff(centers, axis=0), axis=1)
        dt = np.diff(timestamps)
        ok = (steps > 0) & (dt > 0)
        if ok.sum() >= 2:
            ratios = cfg.speed_m_s * dt[ok] / steps[ok]
            scale, source = float(np.sum(cfg.speed_m_s * dt[ok]) / np.sum(steps[ok])), "speed"
            unc = float(np.std(ratios) / np.mean(ratios) / np.sqrt(ok.sum()))

    # Rotation: z along the floor normal, x along the first camera's view direction on the floor.
    z = n / np.linalg.norm(n)
    view = cam_from_world[0, 2, :3]
    x = view - (view @ z) * z
    if np.linalg.norm(x) < 1e-6:  # looking straight down: use the camera's x axis instead
        x = cam_from_world[0, 0, :3] - (cam_from_world[0, 0, :3] @ z) * z
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    R = np.stack([x, y, z])  # rows: world axes in SfM coordinates
    foot = centers[0] - (centers[0] @ z + d) * z  # first camera's foot point on the floor
    T = np.eye(4)
    T[:3, :3] = scale * R
    T[:3, 3] = -scale * R @ foot
    return Alignment(world_from_sfm=T, scale=scale, scale_source=source, scale_uncertainty=unc,
                     up_source=up_source, floor_normal_sfm=z.tolist() if floor is not None else None,
                     floor_inliers=inliers, up_agreement_deg=agreement, camera_height_sfm=height_sfm)


def transform_cameras(cam_from_world: np.ndarray, world_from_sfm: np.ndarray) -> np.ndarray:
    """cam_from_world (N, 3, 4) in the SfM frame -> in the world frame (metric, rigid)."""
    sR = world_from_sfm[:3, :3]
    s = np.cbrt(np.linalg.det(sR))
    R_w = sR / s  # world_from_sfm rotation
    t_w = world_from_sfm[:3, 3]
    R_c, t_c = cam_from_world[:, :, :3], cam_from_world[:, :, 3]
    # x_cam = R_c x_sfm + t_c, x_sfm = R_w^T (x_world - t_w) / s  =>  scale the camera frame by s.
    R_new = R_c @ R_w.T
    t_new = s * t_c - np.einsum("nij,j->ni", R_new, t_w)
    return np.concatenate([R_new, t_new[:, :, None]], axis=2)


def transform_points(points: np.ndarray, world_from_sfm: np.ndarray) -> np.ndarray:
    """(M, 3) SfM-frame points -> world frame."""
    return points @ world_from_sfm[:3, :3].T + world_from_sfm[:3, 3]
