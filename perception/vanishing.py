"""The forward vanishing point: edge-based, depth-based, fused by the dynamic weighted pyramid
(the paper's Algorithm 1), and its spread over the multi-scale pyramid (the paper's Eq. 3).

Pixels are (u, v), origin top-left, in the image given. Points at or near infinity are
handled in homogeneous coordinates; a returned VP is always finite but may lie outside the
image (a lateral vanishing point far to the side).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np


@dataclass(frozen=True)
class EdgeVpConfig:
    """Line-based vanishing point detection (LSD segments, RANSAC on their intersections)."""

    #: Segments shorter than this fraction of the image diagonal are ignored.
    min_length: float = 0.03
    #: A segment supports a VP when the line from its midpoint to the VP is within this angle.
    inlier_deg: float = 1.5
    #: Intersections of random segment pairs (drawn by length) tried as VP hypotheses.
    hypotheses: int = 600
    #: Segments within this angle of the image vertical vote only for the vertical VP (the
    #: camera is roughly upright), which is never the forward one.
    vertical_deg: float = 12.0
    #: A second horizontal VP is a candidate for "forward" when its support is at least this
    #: share of the best one's.
    second_support: float = 0.5
    #: Horizontal VPs looked for, one after the other.
    max_vps: int = 2
    seed: int = 0


@dataclass
class EdgeVp:
    """Result of :func:`edge_vp`: ``point`` is None when the image has too few lines."""

    point: np.ndarray | None  #: (2,) pixels
    support: float  #: summed length (pixels) of the segments that agree with ``point``
    segments: np.ndarray  #: (N, 4) x1, y1, x2, y2 of every segment used
    inliers: np.ndarray  #: (N,) bool, segments that agree with ``point``
    candidates: list[tuple[np.ndarray, float]] = field(default_factory=list)  #: other VPs found


def detect_segments(grey: np.ndarray, min_length_px: float) -> np.ndarray:
    """LSD line segments of a uint8 (H, W) image, at least ``min_length_px`` long: (N, 4)."""
    lsd = cv2.createLineSegmentDetector(cv2.LSD_REFINE_STD)
    lines = lsd.detect(grey)[0]
    if lines is None:
        return np.zeros((0, 4), np.float32)
    seg = lines.reshape(-1, 4)
    length = np.hypot(seg[:, 2] - seg[:, 0], seg[:, 3] - seg[:, 1])
    return seg[length >= min_length_px]


def edge_vp(grey: np.ndarray, focal_px: float | None = None, cfg: EdgeVpConfig = EdgeVpConfig()) -> EdgeVp:
    """The forward vanishing point of a (H, W) uint8 grey image from its straight edges.

    Horizontal VPs are found one after the other by RANSAC over segment-pair intersections
    (score: summed length of agreeing segments) and refined by weighted least squares; the
    forward one is the best-supported VP, or a second one with at least ``second_support`` of
    its support whose ray is closer to the optical axis.

    Args:
        focal_px: focal length in pixels (assumed: the image width), for the ray angles.
    """
    h, w = grey.shape
    f = float(focal_px or w)
    seg = detect_segments(grey, cfg.min_length * np.hypot(w, h))
    empty = EdgeVp(None, 0.0, seg, np.zeros(len(seg), bool))
    if len(seg) < 4:
        return empty
    # Normalised coordinates: centred, divided by the focal length (conditions the algebra).
    c = np.array([w / 2.0, h / 2.0])
    p1, p2 = (seg[:, :2] - c) / f, (seg[:, 2:] - c) / f
    length = np.hypot(*(seg[:, 2:] - seg[:, :2]).T)
    direction = (p2 - p1) / np.linalg.norm(p2 - p1, axis=1, keepdims=True)
    vertical = np.abs(direction[:, 1]) > np.cos(np.radians(cfg.vertical_deg))
    lines = np.cross(np.c_[p1, np.ones(len(p1))], np.c_[p2, np.ones(len(p2))])
    lines /= np.linalg.norm(lines[:, :2], axis=1, keepdims=True)
    mid = (p1 + p2) / 2
    rng = np.random.default_rng(cfg.seed)
    available = ~vertical
    found: list[tuple[np.ndarray, float, np.ndarray]] = []
    for _ in range(cfg.max_vps):
        vp = _ransac_vp(lines, direction, mid, length, available, cfg, rng)
        if vp is None:
            break
        found.append(vp)
        available &= ~vp[2]
    if not found:
        return empty
    best_support = found[0][1]
    eligible = [v for v in found if v[1] >= cfg.second_support * best_support]
    forward = min(eligible, key=lambda v: _ray_angle(v[0]))
    to_pixels = lambda v: v[:2] / v[2] * f + c  # noqa: E731 (finite by construction)
    return EdgeVp(to_pixels(forward[0]), float(forward[1]), seg, forward[2],
                  [(to_pixels(v[0]), float(v[1])) for v in found if v is not forward])


def _ray_angle(v: np.ndarray) -> float:
    """Angle (radians) between the ray of homogeneous normalised point ``v`` and the optical axis."""
    return float(np.arccos(abs(v[2]) / np.linalg.norm(v)))


def segments_agree(v: np.ndarray, direction: np.ndarray, mid: np.ndarray, sin_thr: float) -> np.ndarray:
    """(K, N) bool: the sine of the angle between each of the N segments (unit ``direction``,
    midpoint ``mid``) and the line from its midpoint to each of the K homogeneous VPs ``v``
    (K, 3) is at most ``sin_thr`` (compared squared: this scores every RANSAC hypothesis)."""
    tx = v[:, 0:1] - v[:, 2:3] * mid[:, 0]
    ty = v[:, 1:2] - v[:, 2:3] * mid[:, 1]
    cross = direction[:, 0] * ty - direction[:, 1] * tx
    return cross * cross <= sin_thr * sin_thr * (tx * tx + ty * ty)


def _ransac_vp(lines, direction, mid, length, available, cfg: EdgeVpConfig, rng
               ) -> tuple[np.ndarray, float, np.ndarray] | None:
    idx = np.flatnonzero(available)
    if len(idx) < 3:
        return None
    p = length[idx] / length[idx].sum()
    a = rng.choice(idx, cfg.hypotheses, p=p)
    b = rng.choice(idx, cfg.hypotheses, p=p)
    keep = a != b
    hyp = np.cross(lines[a[keep]], lines[b[keep]])
    hyp = hyp[np.linalg.norm(hyp, axis=1) > 1e-9]
    # Forward/lateral VPs are finite points in front of the camera: |v3| not ~0 (a VP at
    # infinity would be a direction parallel to the image plane, i.e. no convergence).
    hyp = hyp[np.abs(hyp[:, 2]) > 1e-3 * np.linalg.norm(hyp, axis=1)]
    if not len(hyp):
        return None
    sin_thr = np.sin(np.radians(cfg.inlier_deg))
    scores = (segments_agree(hyp, direction, mid, sin_thr) & available) @ length
    v = hyp[int(np.argmax(scores))]
    for _ in range(3):  # refine: the VP closest to all inlier lines, weighted by length
        inl = segments_agree(v[None], direction, mid, sin_thr)[0] & available
        if inl.sum() < 2:
            return None
        wl = lines[inl] * np.sqrt(length[inl])[:, None]
        v = np.linalg.svd(wl, full_matrices=False)[2][-1]
    inl = segments_agree(v[None], direction, mid, sin_thr)[0] & available
    if inl.sum() < 3 or abs(v[2]) < 1e-6:
        return None
    return v, float(length[inl].sum()), inl


def depth_vp(depth: np.ndarray, sigma_frac: float = 0.03, row: float | None = None) -> np.ndarray | None:
    """Where the depth map is largest after Gaussian smoothing: (2,) pixels, or None.

    Args:
        depth: (H, W) float, larger = farther (metres or relative), NaN or 0 where unknown.
        sigma_frac: smoothing, as a fraction of the image width (one far pixel must not win).
        row: the VP's row when it is known (the horizon, for depth that is constant up each
            column, as the geometric backend's): only the column is searched.
    """
    valid = np.isfinite(depth) & (depth > 0)
    if valid.sum() < 0.01 * depth.size:
        return None
    sigma = max(1.0, sigma_frac * depth.shape[1])
    num = cv2.GaussianBlur(np.where(valid, depth, 0).astype(np.float32), (0, 0), sigma)
    den = cv2.GaussianBlur(valid.astype(np.float32), (0, 0), sigma)
    smooth = np.where(den > 0.5, num / np.maximum(den, 1e-6), 0)
    if row is not None:
        return np.array([int(np.argmax(smooth.max(axis=0))) + 0.5, float(row)])
    v, u = np.unravel_index(int(np.argmax(smooth)), smooth.shape)
    return np.array([u + 0.5, v + 0.5])


@dataclass(frozen=True)
class PyramidConfig:
    """The dynamic weighted pyramid (paper, Algorithm 1).

    Four nested rectangles centred on the depth VP; region i spans ``half_sizes[i]`` of the
    image width (and the same share of the height) on each side. An edge VP in region 0..3 is
    averaged with the depth VP with edge:depth weights 5:5, 4:6, 3:7, 2:8; outside all four the
    depth VP is kept. The paper gives no sizes; these were chosen on York Urban and the demo's
    single frames, where the geometric depth VP (the floor's farthest reach) is a weak cue that
    should pull only an edge VP already near it: half of the sizes first chosen (5 / 10 / 15 /
    20 %) take York's fused VP from 0.87° to 0.60° median (86 → 94 % under 5°) and leave the
    floor and the obstacle verdicts as they were (docs/RESULTS.md). A model depth backend's VP
    may deserve larger regions; that is not measured (no weights here).
    """

    half_sizes: tuple[float, float, float, float] = (0.025, 0.05, 0.075, 0.10)
    edge_weights: tuple[float, float, float, float] = (0.5, 0.4, 0.3, 0.2)


def pyramid_region(edge: np.ndarray, depth: np.ndarray, shape: tuple[int, int],
                   cfg: PyramidConfig = PyramidConfig()) -> int:
    """Index (0..3) of the innermost pyramid region around ``depth`` holding ``edge``; -1: none.

    Regions are closed rectangles: a point on a boundary belongs to the inner region.
    """
    h, w = shape
    dx, dy = np.abs(np.asarray(edge, float) - np.asarray(depth, float))
    for i, half in enumerate(cfg.half_sizes):
        if dx <= half * w and dy <= half * h:
            return i
    return -1


def fuse_vps(edge: np.ndarray | None, depth: np.ndarray | None, shape: tuple[int, int],
             cfg: PyramidConfig = PyramidConfig(), outside: str = "depth") -> tuple[np.ndarray | None, int]:
    """Fused VP (2,) and the pyramid region used (-1: outside, ``outside`` VP kept: "depth" as
    in the paper, "edge" when the depth VP is only a weak prior; -2: only one VP was available
    and is returned as it is)."""
    if edge is None or depth is None:
        return (edge if edge is not None else depth), -2
    region = pyramid_region(edge, depth, shape, cfg)
    if region < 0:
        return np.asarray(depth if outside == "depth" else edge, float), region
    we = cfg.edge_weights[region]
    return we * np.asarray(edge, float) + (1 - we) * np.asarray(depth, float), region


#: Scales of the multi-scale pyramid (paper, section 3.5.2).
PYRAMID_SCALES = (1.0, 0.8, 0.6, 0.4, 0.2)
#: Width (pixels) the VP coordinates are expressed in for Var(d): makes it resolution-free.
VAR_REFERENCE_WIDTH = 640


def degrade(image: np.ndarray, scale: float) -> np.ndarray:
    """``image`` shrunk by ``scale`` and enlarged back to its size (the pyramid's data loss)."""
    if scale >= 1.0:
        return image
    h, w = image.shape[:2]
    small = cv2.resize(image, (max(8, round(w * scale)), max(8, round(h * scale))), interpolation=cv2.INTER_AREA)
    return cv2.resize(small, (w, h), interpolation=cv2.INTER_LINEAR)


def pairwise_distance_variance(points: np.ndarray, width: int) -> float:
    """Var(d) of Eq. 3: the variance of the N(N-1)/2 pairwise distances between the (N, 2)
    points, in pixels² of an image ``VAR_REFERENCE_WIDTH`` wide (points are in an image
    ``width`` wide)."""
    p = np.asarray(points, float) * (VAR_REFERENCE_WIDTH / width)
    i, j = np.triu_indices(len(p), 1)
    return float(np.var(np.linalg.norm(p[i] - p[j], axis=1)))
