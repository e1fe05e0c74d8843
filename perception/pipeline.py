"""One image in, the paper's floor, vanishing points and obstacle verdicts out (section 3).

Everything is computed at two working sizes: straight edges (also those of the multi-scale
pyramid's degraded images) at ``edge_width`` pixels across, as vanishing points need the detail;
segments, floor, depth and obstacles at ``analysis_width``. Every pixel coordinate and mask in
:class:`Perception` is in the analysis frame; ``scale`` converts to the input image's pixels.
"""

from __future__ import annotations

import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field, replace

import cv2
import numpy as np

from perception.backends import BackendConfig, load_depth, load_segmenter, load_semantics
from perception.depth import Depth, DepthBackend, SceneHint
from perception.floor import Floor, FloorConfig, detect_floor
from perception.image import PerceptionError, check_rgb, resize_to_width
from perception.labels import Label
from perception.obstacles import (
    ObstacleConfig,
    Verdicts,
    depth_module,
    depth_rule,
    fuse,
    gap_feature,
    gap_from_points,
    standing_in_path,
)
from perception.segmentation import Segmenter
from perception.semantic import FLOOR_CLASSES, Semantics
from perception.semantic_floor import SemanticFloorConfig, semantic_floor
from perception.vanishing import (
    PYRAMID_SCALES,
    EdgeVp,
    EdgeVpConfig,
    PyramidConfig,
    degrade,
    depth_vp,
    edge_vp,
    fuse_vps,
    pairwise_distance_variance,
    pyramid_region,
)


@dataclass(frozen=True)
class PerceptionConfig:
    """Backends, working sizes and every module's settings."""

    #: The preset these settings came from (:mod:`perception.presets`), stored with each run.
    preset: str = "classical"
    backends: BackendConfig = BackendConfig()
    edge_width: int = 640
    analysis_width: int = 320
    edge_vp: EdgeVpConfig = EdgeVpConfig()
    pyramid: PyramidConfig = PyramidConfig()
    floor: FloorConfig = FloorConfig()
    #: The floor from a semantic network's classes (``backends.segmentation == "ade20k"``).
    semantic_floor: SemanticFloorConfig = SemanticFloorConfig()
    #: Its classes as the mean of the image's and its mirror image's.
    semantic_flip: bool = True
    obstacles: ObstacleConfig = ObstacleConfig()
    #: A forward VP farther than this many image widths from the centre gives no horizon (a
    #: lateral VP's row is unreliable); the horizon is then ``default_horizon`` × height.
    horizon_max_offset: float = 3.0
    default_horizon: float = 0.5
    #: The geometric depth's VP is trusted only when the floor reaches within this share of the
    #: image height of the horizon (a corridor's far end is visible) and covers at least
    #: ``min_floor_for_depth_vp`` of the image; else there is no depth VP (fused = edge VP).
    depth_vp_reach: float = 0.2
    #: When the edge VP lies outside the pyramid, keep the depth VP (the paper's rule: its depth
    #: model is the better one) or the edge VP. None: the depth VP for model depth backends, the
    #: edge VP for the geometric one (whose far point only follows the floor's reach).
    outside_keeps: str | None = None
    #: A VP whose ray is more than this far off the optical axis (horizontally) is never the
    #: forward one (a lateral VP); with none left the forward VP is (image centre, horizon).
    max_forward_deg: float = 80.0
    #: RANSAC hypotheses per VP of the multi-scale pyramid's degraded images.
    pyramid_hypotheses: int = 200
    #: Segment the image (and find its classes) in a thread beside the edge VPs (the same result;
    #: one frame on two cores).
    overlap: bool = True
    min_floor_for_depth_vp: float = 0.02


@dataclass
class Perception:
    """Everything one image gave, in the analysis frame (see the module doc)."""

    shape: tuple[int, int]  #: (H, W) of the analysis frame
    scale: float  #: input pixels per analysis pixel
    edge_vp: np.ndarray | None  #: (2,)
    depth_vp: np.ndarray | None
    fused_vp: np.ndarray  #: (2,); the image centre when neither VP exists
    vp_region: int  #: pyramid region of the edge VP (-1 outside, -2 only one VP)
    pyramid_vps: np.ndarray  #: (5, 2) fused VP of each pyramid scale
    horizon_v: float
    horizon_source: str  #: "hint", "edge VP" or "default"
    floor: Floor
    depth: Depth
    verdicts: Verdicts
    labels: np.ndarray  #: (H, W) uint8 Label
    #: Seconds the frame spent on each module, one after the other (they add up to the call's
    #: time); with ``PerceptionConfig.overlap`` "segmentation" is only what the frame still waited
    #: for it after the edge VPs and the depth, which shared the cores with it.
    timings: dict[str, float] = field(default_factory=dict)


class Perceiver:
    """The pipeline with its backends loaded once (models are expensive to load)."""

    def __init__(self, cfg: PerceptionConfig = PerceptionConfig(), segmenter: Segmenter | None = None,
                 depth: DepthBackend | None = None) -> None:
        self.cfg = cfg
        self.segmenter = segmenter or load_segmenter(cfg.backends)
        self.depth = depth or load_depth(cfg.backends)
        self.semantic = load_semantics(cfg.backends)

    def __call__(self, image: np.ndarray, hint: SceneHint | None = None, what: str = "image") -> Perception:
        """Perceive one (H, W, 3) uint8 RGB image.

        Args:
            hint: known geometry (horizon row and focal length in *input* pixels, camera height).
            what: names the image in errors.
        Raises:
            PerceptionError: for images that cannot be perceived (empty, not RGB, too small,
                a single colour).
        """
        cfg = self.cfg
        rgb = check_rgb(image, what)
        if int(rgb.max()) - int(rgb.min()) < 8:
            raise PerceptionError(f"{what}: the image is a single colour (values {rgb.min()}..{rgb.max()}): "
                                  f"nothing to perceive (lens covered, or a blank frame)")
        hint = hint or SceneHint()
        t: dict[str, float] = {}
        clock = time.perf_counter()

        def lap(name: str) -> None:
            nonlocal clock
            now = time.perf_counter()
            t[name] = t.get(name, 0.0) + now - clock
            clock = now

        in_w = rgb.shape[1]
        edge_img = resize_to_width(rgb, min(cfg.edge_width, in_w))
        grey = cv2.cvtColor(edge_img, cv2.COLOR_RGB2GRAY)
        small = resize_to_width(edge_img, min(cfg.analysis_width, edge_img.shape[1]))
        h, w = small.shape[:2]
        to_small = w / grey.shape[1]
        scale = in_w / w
        focal = (hint.focal_px / scale) if hint.focal_px else None
        lap("resize")
        # The segmentation needs nothing the edge VPs give: it runs beside them (and beside the
        # pyramid's, whose lines need only the image), so one frame uses both cores.
        with ThreadPoolExecutor(1, thread_name_prefix="segmentation") as background:
            segmenting = background.submit(self.segmenter.segment, small) if cfg.overlap else None
            classes = background.submit(self.semantic.semantics, edge_img, cfg.semantic_flip) \
                if self.semantic is not None and cfg.overlap else None
            edge = edge_vp(grey, focal / to_small if focal else None, cfg.edge_vp)
            # Every horizontal VP lies on the horizon: the best-supported one near the image gives
            # it (a VP far to the side has an unreliable row).
            found = _scaled_vps(edge, to_small)
            near = [(p, s) for p, s in found if abs(p[0] - w / 2) <= cfg.horizon_max_offset * w]
            lap("edge_vp")
            # The pyramid degrades the edge-size image (at the analysis size, 0.2x leaves 64 px
            # across and its VPs are noise); fewer RANSAC hypotheses keep it affordable.
            light = replace(cfg.edge_vp, hypotheses=cfg.pyramid_hypotheses)
            degraded = [edge_vp(degrade(grey, s), focal / to_small if focal else None, light)
                        for s in PYRAMID_SCALES[1:]]
            lap("pyramid")
            if hint.horizon_v is not None:
                horizon, horizon_source = hint.horizon_v / scale, "hint"
            elif near:
                horizon, horizon_source = float(max(near, key=lambda x: x[1])[0][1]), "edge VP"
            else:
                horizon, horizon_source = cfg.default_horizon * h, "default"
            scene = SceneHint(horizon_v=horizon, focal_px=focal or float(w), camera_height_m=hint.camera_height_m)
            drive = None
            if hint.depth_m is not None and hint.camera_height_m:
                drive = cv2.resize(hint.depth_m.astype(np.float32), (w, h), interpolation=cv2.INTER_NEAREST)
            depth = _with_drive_depth(self.depth.estimate(small, scene), drive)
            lap("depth")
            segments = segmenting.result() if segmenting else self.segmenter.segment(small)
            lap("segmentation")
            semantics: Semantics | None = None
            if self.semantic is not None:
                semantics = classes.result() if classes is not None else self.semantic.semantics(edge_img,
                                                                                                cfg.semantic_flip)
            lap("semantics")
        evidence = None
        if hint.floor_evidence is not None:
            evidence = cv2.resize(hint.floor_evidence.astype(np.float32), (w, h), interpolation=cv2.INTER_AREA)
        if semantics is not None:
            floor = semantic_floor(small, semantics.share(FLOOR_CLASSES, (h, w)), segments, cfg.semantic_floor,
                                   evidence)
        else:
            floor = detect_floor(small, segments, depth.depth, horizon, cfg.floor, evidence)
        lap("floor")
        if self.depth.uses_floor:
            scene.floor = floor.mask
            depth = _with_drive_depth(self.depth.estimate(small, scene), drive)
            lap("depth")
        row = horizon if self.depth.uses_floor else None
        if self.depth.uses_floor and not _floor_reaches(floor.mask, horizon, cfg):
            depth_for_vp = np.full_like(depth.depth, np.nan)  # the floor says nothing about "far"
        else:
            depth_for_vp = depth.depth
        reach = np.tan(np.radians(cfg.max_forward_deg)) * scene.focal_px
        forward = [(p, s) for p, s in found if abs(p[0] - w / 2) <= reach]
        edge_pt, dvp, fused, region = self._fuse(forward, depth_for_vp, row, (h, w))
        if fused is None:
            fused = np.array([w / 2.0, horizon])
        lap("fusion_vp")
        pyramid = [fused]
        for s, e in zip(PYRAMID_SCALES[1:], degraded):
            ahead = [(p, s) for p, s in _scaled_vps(e, to_small) if abs(p[0] - w / 2) <= reach]
            _, _, p, _ = self._fuse(ahead, degrade(depth_for_vp, s), row, (h, w))
            pyramid.append(p if p is not None else fused)
        pyramid_vps = np.stack(pyramid)
        var_d = pairwise_distance_variance(pyramid_vps, w)
        lap("pyramid")
        oc = cfg.obstacles
        disp_x = float(np.log10(max(var_d, 1e-6)))
        # Camera heights per depth unit, for the depth module's height test (None: unknown scale).
        h_cam = hint.camera_height_m
        unit = 1.0 / h_cam if (depth.metric and h_cam) else (1.0 if depth.source == "geometric" else None)
        points = None
        if hint.points is not None:
            points = np.asarray(hint.points, float).copy()
            points[:, :2] /= scale
        floor_points = standing = None
        gap_boundary = oc.gap
        if hint.floor_points is not None and depth.metric and h_cam:
            # Inside a drive the 3D points say where the free floor ends (walls excepted).
            floor_points = cv2.resize(hint.floor_points.astype(np.float32), (w, h), interpolation=cv2.INTER_NEAREST)
            standing = standing_in_path(floor_points, h_cam, oc)
            gap_x, gap_boundary = gap_from_points(standing, floor_points[..., 1], h_cam, scene.focal_px, oc)
        else:
            gap_x = gap_feature(floor.mask, float(fused[1]), oc.path_band)
        d_verdict, in_path, n_cand, median = depth_module(floor.masks, floor.floor_id, depth.depth, horizon,
                                                        scene.focal_px, oc, unit, points, floor_points, standing)
        g, dsp = gap_boundary.decide(gap_x), oc.dispersion.decide(disp_x)
        verdicts = Verdicts(gap_x, g, disp_x, dsp, d_verdict, fuse(g, dsp, d_verdict), in_path, n_cand, median,
                            None if gap_boundary is oc.gap else gap_boundary.threshold,
                            depth_rule((h, w), oc, unit, points, floor_points))
        labels = np.full((h, w), Label.OTHER, np.uint8)
        labels[floor.mask] = Label.FLOOR
        for o in in_path:
            labels[floor.masks == o["segment"]] = Label.OBSTACLE
        lap("obstacles")
        return Perception((h, w), scale, edge_pt, dvp, np.asarray(fused, float), region, pyramid_vps, horizon,
                          horizon_source, floor, depth, verdicts, labels, t)

    def _fuse(self, found: list[tuple[np.ndarray, float]], depth: np.ndarray, row: float | None,
              shape: tuple[int, int]) -> tuple[np.ndarray | None, np.ndarray | None, np.ndarray | None, int]:
        """Edge VP, depth VP, fused VP and pyramid region. The edge VP is the forward one of
        :func:`edge_vp` unless another of the VPs it found lies in the pyramid around the depth VP
        (then the nearest such: the depth says which of them is ahead)."""
        edge_pt = found[0][0] if found else None
        dvp = depth_vp(depth, row=row)
        if dvp is not None and found:
            nearest = min((p for p, _ in found), key=lambda p: float(np.abs(p - dvp).max()))
            if pyramid_region(nearest, dvp, shape, self.cfg.pyramid) >= 0:
                edge_pt = nearest
        outside = self.cfg.outside_keeps or ("edge" if self.depth.uses_floor else "depth")
        fused, region = fuse_vps(edge_pt, dvp, shape, self.cfg.pyramid, outside)
        return edge_pt, dvp, fused, region


def _with_drive_depth(depth: Depth, drive: np.ndarray | None) -> Depth:
    """The backend's depth with the drive's metric depth where that is known (metres; the
    backend's own values fill the rest when they are metric too)."""
    if drive is None:
        return depth
    known = np.isfinite(drive)
    rest = depth.depth if depth.metric else np.full_like(drive, np.nan)
    return Depth(np.where(known, drive, rest).astype(np.float32), True, f"drive+{depth.source}")


def _floor_reaches(floor: np.ndarray, horizon_v: float, cfg: PerceptionConfig) -> bool:
    """Whether the floor is large enough and reaches close enough to the horizon for the
    geometric depth's far point to mean something."""
    h = floor.shape[0]
    rows = np.flatnonzero(floor.any(axis=1))
    return bool(floor.mean() >= cfg.min_floor_for_depth_vp and len(rows)
                and rows[0] - horizon_v <= cfg.depth_vp_reach * h)


def _scaled_vps(edge: EdgeVp, factor: float) -> list[tuple[np.ndarray, float]]:
    """The forward VP then the other VPs :func:`edge_vp` found, as (point × factor, support)."""
    first = [(edge.point, edge.support)] if edge.point is not None else []
    return [(p * factor, s) for p, s in first + edge.candidates]
