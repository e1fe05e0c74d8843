"""The floor module (paper, section 3.3): a bottom region of interest, a segmentation, and the
merging of segments adjacent to the floor whose depth is similar into one floor mask.

Segments grow into the floor from those covering the square ROI at the bottom centre. How
floor-like each pixel looks is learnt from the image itself (:mod:`perception.floor_likelihood`:
the seeds' pixels in the ROI against those above the horizon); segments at the ROI are first
split where that changes (a corridor's white walls fall in one segment with its grey floor). A
neighbour joins when the depth step across the shared boundary is small (a continuous surface),
it looks floor-like enough, and either its colour is close to the seed floor's or it is close to
the floor segment it touches across a weak edge (shading and reflections change gradually); a
second pass adds neighbours clearly floor-coloured by the grown floor's own colour histogram.
Last, the floor grows pixel by pixel into the connected pixels the likelihood calls floor (a
segment that also held something else, or the far floor's reflections, stayed out whole).
With the geometric depth backend the depth test is the floor plane's: it stops at the horizon.
Inside a drive, multi-view evidence (a neighbour frame warped by the floor's homography)
overrides the looks: segments that line up join, segments that do not never do.
"""

from __future__ import annotations

import heapq
from dataclasses import dataclass

import cv2
import numpy as np
from skimage.measure import label

from perception.floor_likelihood import LikelihoodConfig, cie_lab, floor_likelihood
from perception.segmentation import Segments

#: Multi-view floor evidence beyond ± this says something (floor, or not floor); nearer 0 it is none.
_EVIDENCE = 0.3


@dataclass(frozen=True)
class FloorConfig:
    """Thresholds of the floor merging (colour in CIE Lab units, depth as |Δ log depth|)."""

    #: Side of the square ROI as a fraction of the image height, at the bottom centre.
    roi_size: float = 0.25
    #: A segment is a seed when it covers at least this share of the ROI.
    seed_cover: float = 0.08
    #: Joins when its mean colour is within this distance of the seed floor's.
    global_color: float = 14.0
    #: ... or within this of the touching floor segment's, across an edge weaker than ``edge``.
    local_color: float = 9.0
    edge: float = 14.0
    #: Largest mean |Δ log depth| across the boundary (0.15: a 16 % depth step).
    depth_step: float = 0.15
    #: A segment joins only when at least this share of its pixels has a known depth (with
    #: the geometric backend: lies below the horizon).
    depth_known: float = 0.9
    #: A segment joins only when its mean floor likelihood p (:mod:`perception.floor_likelihood`)
    #: has log(p / (1 - p)) at least this (-0.5: p >= 0.38).
    min_likelihood_logit: float = -0.5
    likelihood: LikelihoodConfig = LikelihoodConfig()
    #: Segments reaching into the ROI are split into the parts whose likelihood (smoothed over
    #: ``split_sigma`` pixels) is above this and those below it; None: no split. Parts under
    #: ``split_min_share`` of the image stay with the largest part of their segment.
    split_likelihood: float | None = 0.3
    split_sigma: float = 2.0
    split_min_share: float = 0.0005
    #: Second pass: neighbours whose mean log ratio, against the histogram of the floor grown
    #: so far, is at least this join; None: no second pass.
    second_pass_log_ratio: float | None = 1.0
    #: Multi-view floor evidence (+1 consistent with the floor plane, -1 not, 0 none; from a
    #: posed neighbour frame): a segment with evidence on at least ``evidence_share`` of its
    #: pixels joins when at least ``evidence_floor`` of them are consistent (whatever its
    #: colour), and never joins when fewer than ``evidence_veto`` are.
    evidence_share: float = 0.03
    evidence_floor: float = 0.75
    evidence_veto: float = 0.4
    #: Last, the floor grows pixel by pixel into the pixels whose likelihood, smoothed over
    #: ``grow_sigma`` pixels, is at least this, 4-connected to it, no farther than it reaches
    #: (a segment that held floor and something else stayed out whole); None: no growth.
    grow_likelihood: float | None = 0.6
    grow_sigma: float = 2.0
    #: Non-floor holes inside the floor smaller than this share of the image are filled.
    fill_holes: float = 0.002


@dataclass
class Floor:
    """The floor mask and what produced it."""

    mask: np.ndarray  #: (H, W) bool
    roi: tuple[int, int, int, int]  #: x0, y0, x1, y1 (pixels, exclusive end)
    #: Segment ids that seeded the floor and that were merged into it (seeds included), of the
    #: partition the module merged: the given one with the segments at the ROI split.
    seeds: list[int]
    merged: list[int]
    masks: np.ndarray  #: (H, W) int32 that partition after merging: the floor is one id (``floor_id``)
    floor_id: int
    #: (H, W) float32 0..1 floor likelihood (:mod:`perception.floor_likelihood`); None when the
    #: image gave too little to learn it from (no horizon, or too few seed pixels).
    likelihood: np.ndarray | None = None


def bottom_roi(shape: tuple[int, int], size: float) -> tuple[int, int, int, int]:
    """The square ROI at the bottom centre: x0, y0, x1, y1 (side ``size`` × image height)."""
    h, w = shape
    side = max(2, round(size * h))
    x0 = (w - side) // 2
    return x0, h - side, x0 + side, h


def detect_floor(rgb: np.ndarray, segments: Segments, depth: np.ndarray | None,
                 horizon_v: float | None = None, cfg: FloorConfig = FloorConfig(),
                 evidence: np.ndarray | None = None) -> Floor:
    """Merge the segments of the (H, W, 3) uint8 RGB image into one floor mask.

    Args:
        segments: partition of the image (same H, W).
        depth: (H, W) larger = farther, NaN unknown (unknown depth never merges); None: no depth
            test.
        horizon_v: row of the horizon; None: nothing is known not to be floor (no likelihood).
        evidence: (H, W) multi-view floor evidence in -1..1 (see ``FloorConfig``), or None.
    """
    h, w = segments.labels.shape
    lab = cie_lab(rgb)
    roi = x0, y0, x1, y1 = bottom_roi((h, w), cfg.roi_size)
    color = segments.mean(lab)
    seeds = _seeds(segments, color, roi, cfg)
    top = _rows_above(horizon_v, h)
    likelihood = None
    if top is not None:
        in_front = np.zeros((h, w), bool)
        in_front[y0:y1, x0:x1] = np.isin(segments.labels[y0:y1, x0:x1], seeds)
        above = np.zeros((h, w), bool)
        above[:top] = True
        likelihood = floor_likelihood(lab, in_front, above, cfg.likelihood)
    if likelihood is not None and cfg.split_likelihood is not None:
        segments = _split_at_roi(segments, likelihood, roi, cfg)
        color = segments.mean(lab)
        seeds = _seeds(segments, color, roi, cfg)
    ratio = np.zeros(segments.count)
    if likelihood is not None:
        p = np.clip(segments.mean(likelihood)[:, 0], 1e-3, 1 - 1e-3)
        ratio = np.log(p / (1 - p))
    grey = lab[..., 0]
    grad = np.hypot(cv2.Sobel(grey, cv2.CV_32F, 1, 0, ksize=3), cv2.Sobel(grey, cv2.CV_32F, 0, 1, ksize=3)) / 4
    areas = segments.areas()
    pairs, _, strength, step = segments.boundaries(grad, depth)
    has_depth = np.ones((h, w), bool) if depth is None else np.isfinite(depth) & (depth > 0)
    known = segments.mean(has_depth)[:, 0] >= cfg.depth_known
    says_floor = np.zeros(segments.count, bool)
    says_not = np.zeros(segments.count, bool)
    if evidence is not None:
        has = segments.mean(np.abs(evidence) > _EVIDENCE)[:, 0]
        consistent = segments.mean(np.where(np.abs(evidence) > _EVIDENCE, evidence > _EVIDENCE, np.nan))[:, 0]
        enough = has >= cfg.evidence_share
        says_floor = enough & (np.nan_to_num(consistent) >= cfg.evidence_floor)
        says_not = enough & (np.nan_to_num(consistent) < cfg.evidence_veto)
    seed_color = (color[seeds] * areas[seeds, None]).sum(0) / areas[seeds].sum()
    neighbours: dict[int, list[tuple[int, float, float]]] = {}
    for (a, b), s, d in zip(pairs.tolist(), strength.tolist(), step.tolist()):
        neighbours.setdefault(a, []).append((b, s, d))
        neighbours.setdefault(b, []).append((a, s, d))
    in_floor = np.zeros(segments.count, bool)
    in_floor[seeds] = True

    def grow(priority) -> None:
        """Best-first growth: the most similar candidate (lowest ``priority(nb, src, edge)``,
        None: may not join) joins first, so one leak cannot open a path for segments that
        better neighbours would otherwise have reached."""
        heap: list[tuple[float, int]] = []

        def push(src: int) -> None:
            for nb, edge, d in neighbours.get(src, []):
                if in_floor[nb] or not known[nb] or d > cfg.depth_step or says_not[nb]:
                    continue
                p = -1.0 if says_floor[nb] else priority(nb, src, edge)
                if p is not None:
                    heapq.heappush(heap, (p, nb))

        for src in np.flatnonzero(in_floor):
            push(int(src))
        while heap:
            _, nb = heapq.heappop(heap)
            if not in_floor[nb]:
                in_floor[nb] = True
                push(nb)

    def by_colour(nb: int, src: int, edge: float) -> float | None:
        if ratio[nb] < cfg.min_likelihood_logit:
            return None
        g = float(np.linalg.norm(color[nb] - seed_color))
        loc = float(np.linalg.norm(color[nb] - color[src]))
        if g <= cfg.global_color or (loc <= cfg.local_color and edge <= cfg.edge):
            return min(g / cfg.global_color, loc / cfg.local_color)
        return None

    grow(by_colour)
    if cfg.second_pass_log_ratio is not None:
        # The grown floor shows more of the floor's looks (far, lit, reflective parts) than the
        # seeds: neighbours whose colours are clearly more floor-like than not join too.
        ratio2 = _colour_log_ratio(lab, in_floor[segments.labels], horizon_v, segments)
        grow(lambda nb, src, edge: -float(ratio2[nb]) if ratio2[nb] >= cfg.second_pass_log_ratio else None)
    mask = in_floor[segments.labels]
    if likelihood is not None and cfg.grow_likelihood is not None:
        # Never into pixels of unknown depth (as segments) or that a neighbour frame says are not floor.
        barred = ~has_depth
        if evidence is not None:
            barred |= evidence < -_EVIDENCE
        mask = _grow_into_likely(mask, likelihood, top, barred, cfg)
    mask = _fill_small_holes(mask, cfg.fill_holes * h * w)
    merged = [int(i) for i in np.flatnonzero(in_floor)]
    floor_id = segments.count
    masks = np.where(mask, floor_id, segments.labels).astype(np.int32)
    return Floor(mask, roi, seeds, merged, masks, floor_id, likelihood)


def _seeds(segments: Segments, color: np.ndarray, roi: tuple[int, int, int, int], cfg: FloorConfig) -> list[int]:
    """The segments the floor grows from (``color``: (count, 3) their mean Lab): those covering
    at least ``seed_cover`` of the ROI and reaching its lowest quarter, as the floor in front of
    the robot does (an obstacle standing in the ROI rarely reaches the image's lower edge); with
    none that large (glare breaks the floor up), the ROI's largest segment that reaches it. The
    ROI's other large segments seed too when they look like those (floor further ahead)."""
    x0, y0, x1, y1 = roi
    areas = segments.areas()
    roi_counts = np.bincount(segments.labels[y0:y1, x0:x1].ravel(), minlength=segments.count)
    at_bottom = np.zeros(segments.count, bool)
    at_bottom[segments.labels[y1 - max(1, (y1 - y0) // 4):y1, x0:x1]] = True
    big = roi_counts >= cfg.seed_cover * (x1 - x0) * (y1 - y0)
    seeds = [int(i) for i in np.flatnonzero(big & at_bottom)] or [int(np.argmax(roi_counts * at_bottom))]
    near = (color[seeds] * areas[seeds, None]).sum(0) / areas[seeds].sum()
    return seeds + [int(i) for i in np.flatnonzero(big & ~at_bottom)
                    if np.linalg.norm(color[i] - near) <= cfg.global_color]


def _split_at_roi(segments: Segments, likelihood: np.ndarray, roi: tuple[int, int, int, int], cfg: FloorConfig
                  ) -> Segments:
    """``segments`` with those reaching into the ROI cut into 4-connected pieces where the
    smoothed (H, W) floor ``likelihood`` crosses ``cfg.split_likelihood``; pieces smaller than
    ``cfg.split_min_share`` of the image stay with their segment's largest piece."""
    labels = segments.labels
    h, w = labels.shape
    x0, y0, x1, y1 = roi
    at_roi = np.zeros(segments.count, bool)
    at_roi[labels[y0:y1, x0:x1]] = True
    likely = cv2.GaussianBlur(likelihood, (0, 0), cfg.split_sigma) >= cfg.split_likelihood
    pieces = label(labels.astype(np.int64) * 2 + (likely | ~at_roi[labels]), background=-1, connectivity=1)
    size = np.bincount(pieces.ravel())
    parent = np.zeros(len(size), np.int64)
    parent[pieces.ravel()] = labels.ravel()
    order = np.lexsort((size, parent))  # by segment, then by size: each segment's largest piece last
    last = np.r_[np.flatnonzero(np.diff(parent[order])), len(order) - 1]
    largest = np.zeros(segments.count, np.int64)
    largest[parent[order[last]]] = order[last]
    target = np.where(size < cfg.split_min_share * h * w, largest[parent], np.arange(len(size)))
    _, compact = np.unique(target[pieces], return_inverse=True)
    return Segments(compact.reshape(h, w).astype(np.int32))


def _grow_into_likely(floor: np.ndarray, likelihood: np.ndarray, top: int, barred: np.ndarray,
                      cfg: FloorConfig) -> np.ndarray:
    """The (H, W) bool ``floor`` with the pixels whose smoothed (H, W) ``likelihood`` reaches
    ``cfg.grow_likelihood`` and that connect to it through such pixels, none of them ``barred``
    ((H, W) bool), none above row ``top`` or farther than the floor reaches (its top row): the
    likelihood learnt the floor in front, and is least sure far away."""
    likely = cv2.GaussianBlur(likelihood, (0, 0), cfg.grow_sigma) >= cfg.grow_likelihood
    rows = np.flatnonzero(floor.any(axis=1))
    likely[:max(top, int(rows[0]) if len(rows) else top)] = False
    likely &= ~barred
    parts = label(likely | floor, connectivity=1)
    keep = np.zeros(parts.max() + 1, bool)
    keep[parts[floor]] = True  # floor pixels are never background (0): it stays False
    return keep[parts]


def _rows_above(horizon_v: float | None, h: int) -> int | None:
    """How many image rows lie above the horizon (never floor); None when under 5 % of the
    ``h`` rows (too few to learn what is not floor from) or no horizon is known."""
    top = int(np.clip(np.floor(horizon_v), 0, h)) if horizon_v is not None else 0
    return top if top >= 0.05 * h else None


def _colour_log_ratio(lab: np.ndarray, floor: np.ndarray, horizon_v: float | None, segments: Segments
                      ) -> np.ndarray:
    """(count,) mean log p(colour | floor) / p(colour | above the horizon) of each segment's
    pixels, from 8x8x8-bin Lab histograms (a colour seen in neither scores 0, whatever the two
    sample sizes); zeros when the image shows less than 5 % above the horizon."""
    top = _rows_above(horizon_v, lab.shape[0])
    if top is None or not floor.any():
        return np.zeros(segments.count)
    q = np.clip(((lab + [0.0, 128.0, 128.0]) / [100.0 / 8, 256.0 / 8, 256.0 / 8]).astype(np.int32), 0, 7)
    code = (q[..., 0] * 64 + q[..., 1] * 8 + q[..., 2])
    p_floor = np.bincount(code[floor], minlength=512) / floor.sum()
    p_other = np.bincount(code[:top].ravel(), minlength=512) / code[:top].size
    log_ratio = np.log(p_floor + 1e-3) - np.log(p_other + 1e-3)
    return segments.mean(log_ratio[code])[:, 0]


def _fill_small_holes(mask: np.ndarray, max_area: float) -> np.ndarray:
    """``mask`` with enclosed non-mask components smaller than ``max_area`` pixels filled."""
    n, comp, stats, _ = cv2.connectedComponentsWithStats((~mask).astype(np.uint8), connectivity=4)
    h, w = mask.shape
    out = mask.copy()
    for i in range(1, n):
        x, y, bw, bh, area = stats[i]
        touches_border = x == 0 or y == 0 or x + bw == w or y + bh == h
        if area < max_area and not touches_border:
            out[comp == i] = True
    return out


def floor_diagnostics(masks: np.ndarray, truth: np.ndarray, ignore: np.ndarray | None = None) -> dict[str, float]:
    """The paper's Table 2 figures for one image.

    Args:
        masks: (H, W) int partition after merging (the floor one id).
        truth: (H, W) bool ground-truth floor.
        ignore: (H, W) bool pixels not scored.
    Returns:
        ``fragmentation``: masks lying mostly (> 50 %) inside the true floor; ``max_ratio``:
        best IoU of one mask with the true floor; ``mask_dispersion``: variance of those
        masks' areas as fractions of the image.
    """
    keep = ~ignore if ignore is not None else np.ones_like(truth)
    ids = masks[keep]
    t = truth[keep]
    n = int(masks.max()) + 1
    area = np.bincount(ids, minlength=n)
    inside = np.bincount(ids, t.astype(np.int64), n)
    inner = np.flatnonzero((area > 0) & (inside > 0.5 * area))
    iou = inside / np.maximum(area + t.sum() - inside, 1)
    fractions = area[inner] / keep.sum()
    return {"fragmentation": float(len(inner)), "max_ratio": float(iou.max()) if n else 0.0,
            "mask_dispersion": float(np.var(fractions)) if len(inner) else 0.0}
