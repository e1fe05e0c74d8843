"""Gravity and scale: turn an SfM model into the map's world frame (metres, Z up, floor at z = 0).

**Up** has three witnesses. The cameras' own axes (:func:`camera_up`: a camera is held or
mounted with little roll) say little when they all pitch alike, as a hand-held camera looking
down does. The scene's plumb edges (:mod:`reconstruction.vertical`) give the vertical whatever
the pitch. The floor, a RANSAC plane through the sparse points below the cameras, is the most
precise, and is accepted only when its normal agrees with the edges' vertical (within
``floor_agree_deg``; without edges, with the cameras' up within ``max_floor_tilt_deg``): a table
top, a slanted heap of clutter or a wall must not become the floor. Without an accepted floor,
up is the edges' vertical, else the cameras' up, and the alignment says so.

**Scale** comes, in this order of preference, from a user factor, from the known camera height
above the floor (a robot's mount), or from the robot's speed and the frame timestamps; each gives
an uncertainty (relative standard error of the estimate). The camera-height rule needs a robot:
cameras whose height over the floor and angle to up stay steady, and that travel where they look
(a wheeled base moves along its heading and the camera is fixed to it: :func:`heading_spread`).
A hand-held camera can be held steady in height and pitch, but it looks where its holder pleases;
its map is then left unscaled (SfM units) rather than scaled by a height it never had.

A self-calibrated focal length is checked against the one the scene's edges give
(:func:`check_focal`, :mod:`reconstruction.focal`).

The world's x axis is the first camera's viewing direction on the floor, its origin that
camera's foot. :meth:`Alignment.warnings` words what a user must know (an up or a scale that
could not be checked, witnesses that disagree).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field, fields, replace
from typing import Literal

import numpy as np

from reconstruction.focal import FocalConfig, FocalEstimate
from reconstruction.vertical import FrameLines, VerticalConfig, vertical_direction


@dataclass(frozen=True)
class AlignConfig:
    """How to find up and scale. Lengths in metres, speeds in m/s, angles in degrees."""

    #: Height of the camera above the floor; None when unknown (a hand-held drive).
    camera_height_m: float | None = 0.3
    #: Whether a user gave ``camera_height_m`` (else it is the robot's default): a height given is
    #: used, as the cameras' median height, even when they are not steady (with a warning).
    camera_height_given: bool = False
    #: Robot speed, used for scale when there is no camera height (needs timestamps).
    speed_m_s: float | None = None
    #: A user's SfM-to-metres factor; overrides everything else.
    scale_factor: float | None = None
    #: Largest angle between the floor normal and the cameras' up direction to accept a plane
    #: (when the scene's plumb edges gave no vertical).
    max_floor_tilt_deg: float = 25.0
    #: Largest angle between the floor normal and the plumb edges' vertical to accept a plane. The
    #: edges are a coarse witness, the floor a precise one: not every edge drawn near the image's
    #: vertical is plumb (a chair's back, a splayed leg), and a lens not quite the pinhole assumed
    #: bends them, so the edges' vertical can lie a few degrees off while the floor is right; a
    #: slanted heap or a wall lies farther off.
    floor_agree_deg: float = 15.0
    #: The camera-height rule needs steady cameras: a relative spread of their heights over the
    #: floor (1.4826 MAD / median) at most this (a few frames posed off the path raise a robot's) ...
    max_height_spread: float = 0.08
    #: ... and a spread (1.4826 MAD) of their angles to up at most this, in degrees: a robot's
    #: mount rocks a fraction of a degree, a hand-held camera's pitch wanders by several.
    max_tilt_spread_deg: float = 2.0
    #: ... and a spread of the angle between their view and their direction of travel (on the
    #: floor, :func:`heading_spread`) at most this, in degrees: a wheeled robot travels along its
    #: heading (its turns and a camera's wobble spread that by a few degrees), a hand-held camera
    #: sweeps across the scene as it moves.
    max_heading_spread_deg: float = 15.0
    vertical: VerticalConfig = field(default_factory=VerticalConfig)
    #: The scene's edges check a self-calibrated focal length (:mod:`reconstruction.focal`) ...
    focal: FocalConfig = field(default_factory=FocalConfig)
    #: ... from at least this many frames whose edges fix it: a relative difference above
    #: ``max_focal_disagreement`` is a warning. Twice the edges' worst error seen: they give
    #: 1-2 % off the true focal on York Urban and SUN3D, 10 % under the 7-Scenes kitchen's given K
    #: (with which its SfM fits best); a gross self-calibration stands out, a bend of a few
    #: percent does not.
    focal_min_frames: int = 5
    max_focal_disagreement: float = 0.2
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
    up_source: Literal["floor_plane", "vertical_lines", "camera_up"]
    floor_normal_sfm: list[float] | None  #: unit normal of the floor plane in the SfM frame
    floor_inliers: int
    #: Angle between the floor plane found and its witness (the edges' vertical, else the cameras'
    #: up); None without a plane.
    up_agreement_deg: float | None
    camera_height_sfm: float | None  #: median camera height above the floor, SfM units
    #: Angle between the up used and the plumb edges' vertical; None when the edges gave none.
    lines_up_deg: float | None = None
    lines_support: float | None = None  #: share of the candidate edges' length that is plumb
    camera_up_deg: float | None = None  #: angle between the up used and the cameras' up
    #: Why the floor plane found was not used (None: used, or none found).
    floor_rejected: str | None = None
    #: Spreads of the cameras over the floor: relative height (1.4826 MAD / median) and angle to
    #: up (1.4826 MAD, degrees); None without a floor.
    height_spread: float | None = None
    tilt_spread_deg: float | None = None
    #: Spread of the angle between the cameras' view and their travel (:func:`heading_spread`);
    #: None when the drive has too few steps to tell.
    heading_spread_deg: float | None = None
    #: Why a camera height given was not used for scale (None: used, or none given).
    scale_rejected: str | None = None
    #: Self-calibrated: SfM's focal length and the one the scene's edges give (pixels; None when
    #: the intrinsics were given, or the edges fixed none), from how many frames.
    sfm_focal_px: float | None = None
    edge_focal_px: float | None = None
    edge_focal_frames: int = 0
    #: How the two disagree past ``AlignConfig.max_focal_disagreement`` (None: they agree, or
    #: unchecked).
    focal_mismatch: str | None = None

    def to_dict(self) -> dict:
        d = asdict(self)
        d["world_from_sfm"] = self.world_from_sfm.tolist()
        return d

    @classmethod
    def from_dict(cls, d: dict) -> Alignment:
        """The inverse of :meth:`to_dict` (fields stored before they existed are None)."""
        known = {f.name for f in fields(cls)}
        return cls(**{k: v for k, v in d.items() if k in known and k != "world_from_sfm"},
                   world_from_sfm=np.asarray(d["world_from_sfm"], np.float64).reshape(4, 4))

    @property
    def metric(self) -> bool:
        """Whether the world frame is in metres (a scale source was found)."""
        return self.scale_source != "none"

    def warnings(self) -> list[str]:
        """What a user must know about this alignment, one sentence each (empty: nothing)."""
        out = []
        if self.floor_rejected:
            out.append(f"the floor plane found was not used: {self.floor_rejected}")
        if self.up_source == "camera_up":
            out.append("up comes from the cameras' own axes alone (no floor plane and too few plumb edges agreed): "
                       "it is unchecked, and the map may be tilted")
        elif self.up_source == "vertical_lines":
            out.append("up comes from the scene's plumb edges (no floor plane agreed): z = 0 is the lowest camera, "
                       "not the floor")
        if self.focal_mismatch:
            out.append(f"the focal length is in doubt: {self.focal_mismatch}; the map may be bent and its up tilted: "
                       "give the camera's intrinsics (--intrinsics FX,FY,CX,CY)")
        if self.scale_rejected:
            out.append(f"the camera height was not used for scale: {self.scale_rejected}")
        if not self.metric:
            out.append("the map is unscaled (SfM units, not metres): give the camera's height over the floor "
                       "(--camera-height; a hand-held camera's median height), the robot's speed (--speed, with "
                       "timestamps) or a factor (--scale-factor)")
        elif self.scale_source == "camera_height" and self.height_spread is not None and self.height_spread > 0.1:
            out.append(f"the cameras' height over the floor varies by {self.height_spread:.0%}: the scale from the "
                       "camera height given (taken as their median) is rough")
        elif self.scale_uncertainty is not None and self.scale_uncertainty > 0.01:
            out.append(f"the metric scale is uncertain ({self.scale_uncertainty:.1%} from {self.scale_source}): "
                       "the cameras' heights over the floor found vary; a denser drive (higher --fps) helps")
        return out


def check_focal(a: Alignment, sfm_focal_px: float, edges: FocalEstimate, cfg: AlignConfig) -> Alignment:
    """``a`` with a self-calibrated focal length (pixels) checked against the one the drive's
    edges give (:func:`reconstruction.focal.edge_focal`)."""
    mismatch = None
    if edges.focal_px is not None and edges.frames_used >= cfg.focal_min_frames:
        off = sfm_focal_px / edges.focal_px - 1
        if abs(off) > cfg.max_focal_disagreement:
            mismatch = (f"self-calibration found {sfm_focal_px:.0f} px, {abs(off):.0%} "
                        f"{'longer' if off > 0 else 'shorter'} than the {edges.focal_px:.0f} px the scene's straight "
                        f"edges give ({edges.frames_used} frames; at most {cfg.max_focal_disagreement:.0%} apart)")
    return replace(a, sfm_focal_px=sfm_focal_px, edge_focal_px=edges.focal_px, edge_focal_frames=edges.frames_used,
                   focal_mismatch=mismatch)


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


def heading_spread(cam_from_world: np.ndarray, up: np.ndarray, min_steps: int = 5) -> float | None:
    """How far the cameras' view strays from their direction of travel, on the floor plane.

    A wheeled robot moves along its heading and its camera is fixed to it, so the angle between
    the camera's viewing direction and its step (both projected on the plane normal to ``up``)
    stays at the mount's yaw whatever the path; a hand-held camera looks where its holder
    pleases. Steps shorter than the median are left out: a robot turning on the spot moves its
    camera sideways, a short way, and the shorter a step the more the poses' noise turns it. The
    viewing direction of a step is the mean of its two cameras' (the heading half-way along an
    arc).

    Args:
        cam_from_world: (N, 3, 4) cameras in drive order (any frame and scale).
        up: (3,) up in that frame.
    Returns:
        1.4826 times the median absolute deviation, in degrees, of that angle from its circular
        mean; None with fewer than ``min_steps`` steps kept.
    """
    up = up / np.linalg.norm(up)

    def flat(v: np.ndarray) -> np.ndarray:
        return v - np.outer(v @ up, up)

    steps = flat(np.diff(camera_centers(cam_from_world), axis=0))
    view = flat(cam_from_world[:-1, 2, :3] + cam_from_world[1:, 2, :3])
    length = np.linalg.norm(steps, axis=1)
    keep = (length > 0) & (length >= np.median(length)) & (np.linalg.norm(view, axis=1) > 1e-9)
    if keep.sum() < min_steps:
        return None
    s, v = steps[keep], view[keep]
    angle = np.arctan2(np.cross(v, s) @ up, np.sum(v * s, axis=1))
    offset = np.angle(np.exp(1j * angle).mean())
    deviation = np.angle(np.exp(1j * (angle - offset)))
    return float(np.degrees(1.4826 * np.median(np.abs(deviation))))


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
          cfg: AlignConfig = AlignConfig(), lines: list[FrameLines] | None = None) -> Alignment:
    """Similarity from the SfM frame to the world frame (metres, Z up, floor at z = 0).

    Args:
        cam_from_world: (N, 3, 4) registered cameras, in drive order, SfM frame.
        points: (M, 3) sparse points, SfM frame.
        timestamps: (N,) seconds of those frames, or None.
        lines: the N frames' candidate plumb edges (:func:`reconstruction.vertical.frame_lines`),
            or None (up from the floor and the cameras only).
    """
    centers = camera_centers(cam_from_world)
    cams_up = camera_up(cam_from_world)
    vertical = vertical_direction(cam_from_world, lines, cfg.vertical) if lines else None
    witness, window = (vertical.direction, cfg.floor_agree_deg) if vertical is not None else \
        (cams_up, cfg.max_floor_tilt_deg)
    floor = find_floor(points, centers, witness, replace(cfg, max_floor_tilt_deg=window))
    rejected = agreement = None
    if floor is not None:
        agreement = _angle_deg(floor[0], witness)
        if agreement > window:  # the refit on the plane's inliers tilted it away
            rejected = (f"its normal is {agreement:.1f} degrees from the "
                        + ("plumb edges' vertical" if vertical is not None else "cameras' up")
                        + f" (at most {window:g} accepted)")
            floor = None
    if floor is not None:
        n, d, inliers = floor
        up_source = "floor_plane"
        heights = centers @ n + d
    else:
        n, inliers = witness, 0
        up_source = "vertical_lines" if vertical is not None else "camera_up"
        d = -float(np.min(centers @ n))  # no floor: z = 0 at the lowest camera
        heights = None
    height_sfm = float(np.median(heights)) if heights is not None else None
    height_spread = tilt_spread = None
    if heights is not None and height_sfm > 0:
        height_spread = 1.4826 * float(np.median(np.abs(heights - height_sfm))) / height_sfm
        tilt = np.degrees(np.arccos(np.clip(-cam_from_world[:, 1, :3] @ n, -1.0, 1.0)))
        tilt_spread = 1.4826 * float(np.median(np.abs(tilt - np.median(tilt))))
    heading = heading_spread(cam_from_world, n)

    scale, source, unc, scale_rejected = 1.0, "none", None, None
    if cfg.camera_height_m is not None and cfg.scale_factor is None:
        if heights is None or height_sfm <= 0:
            scale_rejected = "no floor plane to measure it from"
        elif (height_spread > cfg.max_height_spread or tilt_spread > cfg.max_tilt_spread_deg
              or (heading is not None and heading > cfg.max_heading_spread_deg)) and not cfg.camera_height_given:
            travel, limit = ((f" and their view's angle to their direction of travel by {heading:.0f} degrees",
                              f", {cfg.max_tilt_spread_deg:g} and {cfg.max_heading_spread_deg:g} degrees")
                             if heading is not None else ("", f" and {cfg.max_tilt_spread_deg:g} degrees"))
            scale_rejected = (f"the cameras' height over the floor varies by {height_spread:.1%}, their angle to up "
                              f"by {tilt_spread:.1f} degrees{travel} (on a robot's mount at most "
                              f"{cfg.max_height_spread:.0%}{limit}): a hand-held camera?")
    if cfg.scale_factor is not None:
        scale, source, unc = float(cfg.scale_factor), "user", 0.0
    elif cfg.camera_height_m is not None and scale_rejected is None:
        scale, source = cfg.camera_height_m / height_sfm, "camera_height"
        unc = height_spread / np.sqrt(len(heights))  # the median height's relative standard error
    elif cfg.speed_m_s is not None and timestamps is not None and len(centers) > 2:
        steps = np.linalg.norm(np.diff(centers, axis=0), axis=1)
        dt = np.diff(timestamps)
        ok = (steps > 0) & (dt > 0)
        if ok.sum() >= 2:
            ratios = cfg.speed_m_s * dt[ok] / steps[ok]
            scale, source = float(np.sum(cfg.speed_m_s * dt[ok]) / np.sum(steps[ok])), "speed"
            unc = float(np.std(ratios) / np.mean(ratios) / np.sqrt(ok.sum()))

    # Rotation: z along up, x along the first camera's view direction on the floor.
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
                     floor_inliers=inliers, up_agreement_deg=agreement, camera_height_sfm=height_sfm,
                     lines_up_deg=_angle_deg(z, vertical.direction) if vertical is not None else None,
                     lines_support=vertical.support if vertical is not None else None,
                     camera_up_deg=_angle_deg(z, cams_up), floor_rejected=rejected,
                     height_spread=height_spread, tilt_spread_deg=tilt_spread, heading_spread_deg=heading,
                     scale_rejected=scale_rejected)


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
