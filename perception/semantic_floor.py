"""The floor from a semantic segmenter's floor probability, adapted to the image.

A semantic network (:class:`perception.semantic.Ade20kSegmenter`) knows what floors look like in
general but sees the image at 128 x 128 and errs where a floor is unusual (a glossy supermarket
floor mirroring the shelves is "wall" to it). The image itself says what *its* floor looks like:
the pixels the network is sure of (floor probability above ``confident``, or below
``1 - confident``) train a small per-image forest on local colour and texture (the features of
:mod:`perception.floor_likelihood`), which scores every pixel. The two are combined as evidence
(naive Bayes in log-odds, the image's own model weighted ``colour_weight``), the pixels with more
floor than not are the floor, and floor regions much smaller than the largest are dropped (one
floor per image). Inside a drive, multi-view evidence (a neighbour frame warped by the floor's
homography) beyond ±0.3 decides, as in :mod:`perception.floor`.

This departs from the paper's floor (section 3.3: segments merged from a bottom ROI by colour and
depth similarity; :func:`perception.floor.detect_floor`), which stays the classical preset's.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import ndimage
from sklearn.ensemble import ExtraTreesClassifier

from perception.floor import Floor, bottom_roi
from perception.floor_likelihood import cie_lab, local_colour
from perception.segmentation import Segments

#: Multi-view floor evidence beyond ± this decides (as :data:`perception.floor._EVIDENCE`).
_EVIDENCE = 0.3


@dataclass(frozen=True)
class SemanticFloorConfig:
    """Settings of :func:`semantic_floor` (sizes in pixels of the analysis image)."""

    #: The network's sure pixels train the image's own model.
    confident: float = 0.9
    samples: int = 3000  #: drawn from each side (at least ``min_samples`` each, else the network alone)
    min_samples: int = 50
    window: int = 9  #: the local colour window
    trees: int = 10
    max_depth: int = 10
    min_leaf: int = 5
    #: Weight of the image's own model against the network's probability (log-odds). Chosen on
    #: ``../shared/data/floorseg`` from 1, 1.5 and 2 (docs/RESULTS.md gives all three).
    colour_weight: float = 2.0
    #: Floor regions under this share of the largest one are not floor.
    min_region_share: float = 0.1
    roi_size: float = 0.25  #: the bottom ROI reported with the floor (as the classical module's)
    seed: int = 0


def _logit(p: np.ndarray) -> np.ndarray:
    p = np.clip(p, 1e-3, 1 - 1e-3)
    return np.log(p / (1 - p))


def image_floor_model(rgb: np.ndarray, p_floor: np.ndarray, cfg: SemanticFloorConfig = SemanticFloorConfig()
                      ) -> np.ndarray | None:
    """(H, W) float32 0..1: how floor-like each pixel of the (H, W, 3) uint8 RGB image looks by
    its local colour, learnt from the pixels the (H, W) network probability ``p_floor`` is sure
    of; None when either side has fewer than ``cfg.min_samples`` of them."""
    x = local_colour(cie_lab(rgb), cfg.window).reshape(-1, 6)
    flat = p_floor.ravel()
    pos, neg = np.flatnonzero(flat > cfg.confident), np.flatnonzero(flat < 1 - cfg.confident)
    if len(pos) < cfg.min_samples or len(neg) < cfg.min_samples:
        return None
    rng = np.random.default_rng(cfg.seed)
    pos = rng.choice(pos, min(cfg.samples, len(pos)), replace=False)
    neg = rng.choice(neg, min(cfg.samples, len(neg)), replace=False)
    forest = ExtraTreesClassifier(cfg.trees, max_depth=cfg.max_depth, min_samples_leaf=cfg.min_leaf, n_jobs=1,
                                  random_state=cfg.seed, class_weight="balanced")
    forest.fit(x[np.r_[pos, neg]], np.r_[np.ones(len(pos)), np.zeros(len(neg))])
    return forest.predict_proba(x)[:, 1].reshape(p_floor.shape).astype(np.float32)


def semantic_floor(rgb: np.ndarray, p_floor: np.ndarray, segments: Segments,
                   cfg: SemanticFloorConfig = SemanticFloorConfig(), evidence: np.ndarray | None = None) -> Floor:
    """The floor of the (H, W, 3) uint8 RGB image from the network's (H, W) floor probability.

    Args:
        segments: a partition of the image (same H, W); the floor is cut out of it as one more
            segment, so the obstacle modules see the floor and what stands on it as before.
        evidence: (H, W) multi-view floor evidence in -1..1, or None (a single image).
    Returns:
        The floor, its ``likelihood`` the combined floor probability.
    """
    h, w = p_floor.shape
    score = _logit(p_floor)
    own = image_floor_model(rgb, p_floor, cfg)
    if own is not None:
        score = score + cfg.colour_weight * _logit(own)
    mask = score > 0
    if evidence is not None:
        mask = np.where(evidence > _EVIDENCE, True, np.where(evidence < -_EVIDENCE, False, mask))
    regions, n = ndimage.label(mask)
    if n:
        sizes = np.bincount(regions.ravel())[1:]
        mask = np.isin(regions, np.flatnonzero(sizes >= cfg.min_region_share * sizes.max()) + 1)
    floor_id = segments.count  # as the classical module: the floor is one id past the segments'
    masks = np.where(mask, floor_id, segments.labels).astype(np.int32)
    likelihood = (1 / (1 + np.exp(-score))).astype(np.float32)
    return Floor(mask, bottom_roi((h, w), cfg.roi_size), [], [], masks, floor_id, likelihood)
