"""The obstacle module (paper, section 3.5): gap, dispersion and depth modules and their fusion.

- gap: x = (top of the floor in the driving path − fused VP row) / image height (per path
  column, see :func:`gap_feature`); the paper's linear SVM boundary −4.431 + 23.518·x = 0
  (obstacle when x > 0.188). Inside a drive, with the drive's metric depth, the floor in front
  ends under the nearest thing standing in each path column, walls excepted, and the boundary
  is the floor row at the lookahead (:func:`gap_from_points`).
- dispersion: x = log10 Var(d) of the fused VPs of the multi-scale pyramid (Eq. 3); the paper's
  boundary 0.6624·x − 1 = 0 (obstacle when Var(d) > 10^1.51 ≈ 32 px², in a 640-px-wide frame).
- depth (inside a drive, with the drive's metric depth: what stands in the path, walls excepted,
  decides; with only the reconstructed points: elevated points in the path; else):
  the candidate masks are the segments that are not floor, minus those wholly above the
  horizon (ceiling, upper walls, pictures for a low camera) and those without depth; candidates
  nearer than the candidates' median depth are "in front". One of them is an obstacle in the
  driving path when it covers enough of the path (the central third of the width, below the
  horizon) and stands up from the floor (its height, from its depth, above ``min_height``:
  floor fragments the floor module did not merge are flat and do not count).
- fusion: (1, 1) → obstacle, (0, 0) → free, (1, 0) / (0, 1) → the depth module decides.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np

from perception.walls import WallConfig, wall_corner, wall_points


@dataclass(frozen=True)
class LinearBoundary:
    """A one-feature linear SVM: obstacle when ``weight · x + bias > 0``."""

    weight: float
    bias: float
    source: str = ""  #: where it comes from (the paper, or a `train-obstacles` run)

    def decide(self, x: float) -> bool:
        return bool(self.weight * x + self.bias > 0)

    @property
    def threshold(self) -> float:
        """The feature value on the boundary."""
        return -self.bias / self.weight

    @property
    def rule(self) -> str:
        """The side of the boundary that says "obstacle", e.g. ``x > 0.188`` (a fitted boundary
        may have the paper's opposite sign: ``x < 0.348``)."""
        return f"x {'>' if self.weight > 0 else '<'} {self.threshold:.3f}"


@dataclass(frozen=True)
class ObstacleConfig:
    """Boundaries and thresholds of the three modules."""

    gap: LinearBoundary = LinearBoundary(23.518, -4.431, "paper Eq. 1")
    dispersion: LinearBoundary = LinearBoundary(0.6624, -1.0, "paper Eq. 4")
    #: The driving path: this band of the image width (fractions), below the horizon.
    path_band: tuple[float, float] = (1 / 3, 2 / 3)
    #: A candidate is in the path when it covers at least this share of the image there.
    min_path_area: float = 0.003
    #: The path ends this far ahead, in camera heights (3 m for a camera 0.3 m up); pixels
    #: farther away are not in it. Not applied to depth of unknown scale.
    lookahead: float = 10.0
    #: Smallest height of an obstacle, in camera heights (9 cm for a camera 0.3 m up); not
    #: tested with a depth of unknown scale.
    min_height: float = 0.3
    #: Inside a drive, reconstructed 3D points decide instead of the masks' median depth: an
    #: obstacle when at least ``min_points`` points seen in the path lie within the lookahead
    #: and between ``point_min_height`` and ``point_max_height`` camera heights above the
    #: floor (6 cm .. 1.2 m for a camera 0.3 m up), in frames that see at least
    #: ``points_needed`` points at all.
    min_points: int = 1
    point_min_height: float = 0.2
    point_max_height: float = 4.0
    points_needed: int = 20
    #: With the drive's metric depth (a 3D point per pixel) instead: an obstacle when the
    #: pixels in the path, within the lookahead and between those heights, that lie on no wall
    #: (:mod:`perception.walls`) cover at least this share of the image (stereo's stray pixels
    #: at a wall's foot cover ~0.1 %); a segment holding at least ``min_segment_share`` of them
    #: is an obstacle mask.
    min_path_share: float = 0.002
    min_segment_share: float = 0.1
    walls: WallConfig = WallConfig()
    #: Points in the corner where the floor meets a wall, their height plus their distance to
    #: the wall under this many metres, do not count either (stereo's blur of the corner:
    #: :func:`perception.walls.wall_corner`) ...
    wall_corner_m: float = 0.15
    #: ... nor do pixels in an 8-connected cluster smaller than this share of the image (10
    #: pixels of a 320 x 240 depth map: stereo's strays scatter; a chair's leg is a longer run).
    min_cluster_share: float = 0.00013
    #: Inside a drive a path column holding fewer standing pixels than this is free for the
    #: gap (:func:`gap_from_points`; a few are stereo's strays at a wall's foot), and the gap
    #: is the one this share of the path's columns exceed (a chair's or a frame's legs block
    #: few columns, a box's edge 9 %; single images: a quarter, :func:`gap_feature`).
    gap_min_pixels: int = 6
    gap_points_share: float = 0.08


@dataclass
class Verdicts:
    """Every intermediate value of the obstacle decision for one image."""

    gap_x: float  #: gap feature
    gap: bool
    dispersion_x: float  #: log10 Var(d)
    dispersion: bool
    depth: bool
    fused: bool
    #: Obstacle masks in the driving path, nearest first: segment id, median depth, pixels.
    obstacles: list[dict] = field(default_factory=list)
    #: Candidate masks of the depth module (with SfM points: points in the path; with the
    #: drive's 3D point per pixel: pixels standing in the path).
    candidates: int = 0
    median_depth: float | None = None  #: the depth module's threshold (masks)
    #: The gap boundary's feature value where it is not the configured one (inside a drive: the
    #: lookahead's floor row), and what the depth module counted against what ("": the masks).
    gap_threshold: float | None = None
    depth_rule: str = ""


def _path_columns(width: int, band: tuple[float, float]) -> slice:
    """The image columns of the driving path: the ``band`` (fractions of the ``width``), widened
    to whole pixels."""
    return slice(int(band[0] * width), int(np.ceil(band[1] * width)))


def gap_feature(floor: np.ndarray, vp_v: float, band: tuple[float, float], share: float = 0.25) -> float:
    """The gap between the floor ahead and the VP row, as a fraction of the image height (≥ 0).

    In each column of the driving path (the column ``band`` of the (H, W) bool floor mask) the
    floor in front ends where the floor connected to the image's bottom row stops; the gap of a
    column is (that row − ``vp_v``) / H (a column without floor at the bottom: (H − vp_v) / H).
    The feature is the gap that ``share`` of the path's columns exceed, so an obstacle across a
    quarter of the path widens it even when the floor shows on both sides of it (the paper
    takes the top of the floor mask: ``share`` = 1).
    """
    h, w = floor.shape
    cols = floor[:, _path_columns(w, band)]
    # Rows from the bottom up while the floor lasts: the first non-floor row above the bottom run.
    blocked = ~cols[::-1]
    run = np.where(blocked.any(axis=0), blocked.argmax(axis=0), h)
    top = h - run
    gaps = np.maximum(0.0, (top - vp_v) / h)
    return float(np.quantile(gaps, 1.0 - share))


def fuse(gap: bool, dispersion: bool, depth: bool) -> bool:
    """The paper's fusion rule: agreement decides; on disagreement the depth module does."""
    return gap if gap == dispersion else depth


def depth_module(masks: np.ndarray, floor_id: int, depth: np.ndarray, horizon_v: float, focal_px: float,
                 cfg: ObstacleConfig, height_unit: float | None = 1.0, points: np.ndarray | None = None,
                 floor_points: np.ndarray | None = None, standing: np.ndarray | None = None
                 ) -> tuple[bool, list[dict], int, float | None]:
    """The depth module on the partition ``masks`` (H, W) whose floor is ``floor_id``.

    Args:
        depth: (H, W) larger = farther, NaN unknown.
        height_unit: camera heights per depth unit (1 for the geometric backend without a camera
            height, 1 / h for metres with the camera h metres up); None: depth of unknown
            scale, no height test.
        points: (N, 4) reconstructed points seen in this image: u, v (pixels of ``masks``),
            depth along the optical axis and height above the floor, both in camera heights;
            with enough of them they decide (see ``ObstacleConfig.min_points``).
        floor_points: (H, W, 3) each pixel's 3D point in the floor frame below the camera (x
            right, y ahead, z up; metres, NaN unknown; :mod:`perception.walls`); with it and a
            metric ``height_unit`` it decides (see ``ObstacleConfig.min_path_share``).
        standing: :func:`standing_in_path` of ``floor_points``, when the caller has it.
    Returns:
        verdict, obstacles in the path (nearest first), number of candidates (with
        ``floor_points``: pixels counted), median depth.
    """
    basis = _basis(cfg, height_unit, points, floor_points)
    if basis == "pixels":
        if standing is None:
            standing = standing_in_path(floor_points, 1.0 / height_unit, cfg)
        return _dense_verdict(masks, floor_id, floor_points, standing, 1.0 / height_unit, cfg)
    if basis == "points":
        return _points_verdict(masks, floor_id, points, cfg)
    h, w = masks.shape
    n = int(masks.max()) + 1
    ids = masks.ravel()
    d = depth.ravel()
    ok = np.isfinite(d) & (d > 0)
    rows = np.repeat(np.arange(h), w)
    below = rows >= horizon_v
    cols = np.tile(np.arange(w), h)
    path = below & (cols >= cfg.path_band[0] * w) & (cols < cfg.path_band[1] * w)
    if height_unit is not None:
        path &= ok & (np.nan_to_num(d, nan=np.inf) * height_unit <= cfg.lookahead)
    area_below = np.bincount(ids, below.astype(float), n)
    in_path = np.bincount(ids, path.astype(float), n)
    with_depth = np.bincount(ids, ok.astype(float), n) > 0
    candidates = [i for i in range(n) if i != floor_id and area_below[i] > 0 and with_depth[i]]
    if not candidates:
        return False, [], 0, None
    order = np.argsort(ids, kind="stable")
    bounds = np.searchsorted(ids[order], np.arange(n + 1))
    median = {}
    for i in candidates:
        px = order[bounds[i]:bounds[i + 1]]
        px = px[ok[px]]
        # A candidate reaching into the path is as near as its part in the path (a side wall is
        # near beside the robot but far where it meets the path).
        in_p = px[path[px]]
        median[i] = float(np.median(d[in_p] if len(in_p) >= cfg.min_path_area * h * w else d[px]))
    threshold = float(np.median(list(median.values())))
    found = []
    for i in candidates:
        if median[i] >= threshold or in_path[i] < cfg.min_path_area * h * w:
            continue
        px = order[bounds[i]:bounds[i + 1]]
        top, bottom = rows[px].min(), rows[px].max() + 1
        height = (bottom - top) * median[i] / focal_px  # vertical world: upright at its depth
        if height_unit is None or height * height_unit >= cfg.min_height:
            found.append({"segment": int(i), "depth": median[i], "path_pixels": int(in_path[i]),
                          "height": float(height)})
    found.sort(key=lambda o: o["depth"])
    return bool(found), found, len(candidates), threshold


def _basis(cfg: ObstacleConfig, height_unit: float | None, points: np.ndarray | None,
           floor_points: np.ndarray | None) -> str:
    """What :func:`depth_module` decides on: "pixels" (a metric 3D point per pixel), "points"
    (enough SfM points) or "masks"."""
    if floor_points is not None and height_unit is not None:
        return "pixels"
    if points is not None and len(points) >= cfg.points_needed:
        return "points"
    return "masks"


def depth_rule(shape: tuple[int, int], cfg: ObstacleConfig, height_unit: float | None = 1.0,
               points: np.ndarray | None = None, floor_points: np.ndarray | None = None) -> str:
    """What :func:`depth_module` counts against what on an (H, W) image with these inputs (its
    arguments of the same names), for people judging a verdict; "" for the masks' rule (its
    median depth says it)."""
    basis = _basis(cfg, height_unit, points, floor_points)
    if basis == "pixels":
        need = int(np.ceil(cfg.min_path_share * shape[0] * shape[1]))
        return f"≥ {need} px standing in the path; walls, their foot and specks excepted"
    return f"≥ {cfg.min_points} SfM point(s) in the path" if basis == "points" else ""


def standing_in_path(floor_points: np.ndarray, camera_height: float, cfg: ObstacleConfig) -> np.ndarray:
    """(H, W) bool: the pixels whose 3D points (``floor_points`` (H, W, 3), floor frame below a
    camera ``camera_height`` metres up; see :mod:`perception.walls`) stand in the driving path:
    in its columns, ahead within the lookahead, between the point heights, on no wall, not in
    the corner at a wall's foot, and in a cluster of at least ``min_cluster_share`` of the image."""
    h, w = floor_points.shape[:2]
    y, z = floor_points[..., 1], floor_points[..., 2]
    cols = np.zeros((h, w), bool)
    cols[:, _path_columns(w, cfg.path_band)] = True
    with np.errstate(invalid="ignore"):
        standing = cols & (y > 0) & (y <= cfg.lookahead * camera_height) & \
            (z >= cfg.point_min_height * camera_height) & (z <= cfg.point_max_height * camera_height)
    flat = floor_points.reshape(-1, 3)
    wall = wall_points(flat, cfg.walls)
    standing = standing.reshape(-1) & ~wall
    counted = np.flatnonzero(standing)
    standing[counted[wall_corner(flat[counted], flat[wall], cfg.wall_corner_m)]] = False
    standing = standing.reshape(h, w)
    _, cluster, stats, _ = cv2.connectedComponentsWithStats(standing.astype(np.uint8), connectivity=8)
    return standing & (stats[:, cv2.CC_STAT_AREA] >= cfg.min_cluster_share * h * w)[cluster]


def gap_from_points(standing: np.ndarray, ahead_m: np.ndarray, camera_height: float, focal_px: float,
                    cfg: ObstacleConfig) -> tuple[float, LinearBoundary]:
    """The gap feature inside a drive, and its boundary: the floor in front ends, in each path
    column, under the nearest thing standing there (the row where the floor ``ahead_m`` metres
    ahead meets the image: ``focal_px`` · ``camera_height`` / ``ahead_m`` below the horizon,
    the forward VP's row), so an overhang (a desk's top, a chair's seat) ends it at its
    footprint, and a wall does not end it at all; a column holding fewer than
    ``gap_min_pixels`` of the ``standing`` (H, W) pixels (:func:`standing_in_path`) is free
    (gap 0). The feature is the gap that ``gap_points_share`` of the path's columns exceed; the
    boundary is the floor row at the lookahead (the paper's boundary is its own camera's: for a
    camera 0.3 m up it would call only what stands within ~1.7 m an obstacle).
    """
    h, w = standing.shape
    sl = _path_columns(w, cfg.path_band)
    cols, near = standing[:, sl], np.where(standing, ahead_m, np.inf)[:, sl]
    blocked = cols.sum(axis=0) >= cfg.gap_min_pixels
    gaps = np.where(blocked, focal_px * camera_height / np.where(blocked, near.min(axis=0), 1.0) / h, 0.0)
    threshold = focal_px / (cfg.lookahead * h)
    return float(np.quantile(gaps, 1.0 - cfg.gap_points_share)), LinearBoundary(1.0, -threshold,
                                                                               "the lookahead's floor row")


def _dense_verdict(masks: np.ndarray, floor_id: int, floor_points: np.ndarray, standing: np.ndarray,
                   camera_height: float, cfg: ObstacleConfig) -> tuple[bool, list[dict], int, float | None]:
    """The depth module from a 3D point per pixel: what stands in the path (``standing``). The
    segments holding enough of it (the floor's excepted) are the obstacle masks, nearest first."""
    h, w = masks.shape
    y, z = floor_points[..., 1], floor_points[..., 2]
    count = int(standing.sum())
    found = []
    ids, per = np.unique(masks[standing], return_counts=True)
    for seg, n in zip(ids.tolist(), per.tolist()):
        if seg != floor_id and n >= cfg.min_segment_share * count:
            sel = standing & (masks == seg)
            found.append({"segment": int(seg), "depth": float(y[sel].min() / camera_height), "path_pixels": int(n),
                          "height": float(z[sel].max() / camera_height)})
    found.sort(key=lambda o: o["depth"])
    return count >= cfg.min_path_share * h * w, found, count, None


def _points_verdict(masks: np.ndarray, floor_id: int, points: np.ndarray, cfg: ObstacleConfig
                    ) -> tuple[bool, list[dict], int, float | None]:
    """The depth module from 3D points: elevated points in the path within the lookahead. The
    segments they fall on (the floor's excepted) are the obstacle masks, nearest first."""
    h, w = masks.shape
    u, v, z, height = points.T
    # In 3D the height test replaces "below the horizon": a chair's seat above the camera counts.
    in_path = (u >= cfg.path_band[0] * w) & (u < cfg.path_band[1] * w) & (v >= 0) & (v < h) & \
        (z > 0) & (z <= cfg.lookahead) & (height >= cfg.point_min_height) & (height <= cfg.point_max_height)
    hits = points[in_path]
    found: dict[int, dict] = {}
    for pu, pv, pz, ph in hits:
        seg = int(masks[min(h - 1, int(pv)), min(w - 1, int(pu))])
        if seg != floor_id:
            o = found.setdefault(seg, {"segment": seg, "depth": float(pz), "path_pixels": 0, "height": float(ph),
                                       "points": 0})
            o["depth"], o["height"] = min(o["depth"], float(pz)), max(o["height"], float(ph))
            o["points"] += 1
    return len(hits) >= cfg.min_points, sorted(found.values(), key=lambda o: o["depth"]), len(hits), None
