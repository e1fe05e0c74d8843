"""How floor-like each pixel looks, learnt from the image itself (no weights, no training set).

Every image labels part of itself: the floor in front of the robot (the floor module's seeds in
the bottom ROI) is floor, and nothing above the horizon is. A small extremely randomised forest
(scikit-learn) learns per image which local colours and textures (mean and spread of CIE Lab over
a small window) tell the two apart and scores every pixel. It separates the floor from what is
not floor below the horizon with a per-pixel ROC AUC of 0.91 on ``../shared/data/floorseg``,
where the colour histograms of the two (:func:`perception.floor._colour_log_ratio`) reach 0.79:
a corridor's white walls have the floor's colour but not its texture. Copies of the floor
samples a little darker and brighter stand for the far floor, which is lit differently.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from sklearn.ensemble import ExtraTreesClassifier


@dataclass(frozen=True)
class LikelihoodConfig:
    """The per-image classifier (sizes in pixels of the analysis image)."""

    #: Side of the square window the colour mean and spread are taken over.
    window: int = 9
    #: The forest: few shallow trees score smoothly (deep ones are sure of everything) and fast.
    trees: int = 6
    max_depth: int = 10
    min_leaf: int = 5
    #: Pixels drawn from each side to train on, and the fewest either side must have.
    positives: int = 1500
    negatives: int = 3000
    min_samples: int = 50
    #: Floor samples are repeated with their lightness scaled by these factors.
    brightness: tuple[float, ...] = (0.85, 1.15)
    #: Pixels are scored on every ``stride``-th row and column and interpolated between.
    stride: int = 2
    seed: int = 0


def cie_lab(rgb: np.ndarray) -> np.ndarray:
    """(H, W, 3) float32 CIE Lab of the (H, W, 3) uint8 RGB image: L in 0..100, a and b around 0
    (OpenCV's 8-bit Lab has L in 0..255 and a, b offset by 128)."""
    lab = cv2.cvtColor(rgb, cv2.COLOR_RGB2LAB).astype(np.float32)
    lab[..., 0] *= 100.0 / 255.0
    lab[..., 1:] -= 128.0
    return lab


def local_colour(lab: np.ndarray, window: int) -> np.ndarray:
    """(H, W, 6) float32: mean L, a, b and their standard deviations over a ``window`` square
    around each pixel of the (H, W, 3) CIE Lab image (L 0..100, a and b around 0)."""
    lab = lab.astype(np.float32)
    mean = cv2.boxFilter(lab, -1, (window, window))
    sq = cv2.boxFilter(lab * lab, -1, (window, window))
    return np.concatenate([mean, np.sqrt(np.maximum(sq - mean * mean, 0.0))], axis=2)


def floor_likelihood(lab: np.ndarray, floor: np.ndarray, not_floor: np.ndarray,
                     cfg: LikelihoodConfig = LikelihoodConfig()) -> np.ndarray | None:
    """(H, W) float32 in 0..1: how much each pixel of the (H, W, 3) CIE Lab image looks like the
    ``floor`` (H, W) bool pixels rather than the ``not_floor`` ones; None when either has fewer
    than ``cfg.min_samples`` pixels."""
    h, w = floor.shape
    if floor.sum() < cfg.min_samples or not_floor.sum() < cfg.min_samples:
        return None
    x = local_colour(lab, cfg.window)
    rng = np.random.default_rng(cfg.seed)

    def draw(mask: np.ndarray, n: int) -> np.ndarray:
        samples = x[mask]
        return samples[rng.choice(len(samples), min(n, len(samples)), replace=False)]

    pos, neg = draw(floor, cfg.positives), draw(not_floor, cfg.negatives)
    relit = [pos * np.array([f, 1, 1, f, 1, 1], np.float32) for f in cfg.brightness]  # L's mean and spread
    pos = np.concatenate([pos, *relit])
    forest = ExtraTreesClassifier(cfg.trees, max_depth=cfg.max_depth, min_samples_leaf=cfg.min_leaf, n_jobs=1,
                                  random_state=cfg.seed, class_weight="balanced")
    forest.fit(np.concatenate([pos, neg]), np.r_[np.ones(len(pos)), np.zeros(len(neg))])
    s = cfg.stride
    grid = x[s // 2::s, s // 2::s]
    p = forest.predict_proba(grid.reshape(-1, x.shape[2]))[:, 1].reshape(grid.shape[:2]).astype(np.float32)
    return cv2.resize(p, (w, h), interpolation=cv2.INTER_LINEAR) if s > 1 else p
