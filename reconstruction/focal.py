"""The focal length from the scene's straight edges: built indoor scenes are Manhattan worlds.

Self-calibrating SfM on a short hand-held drive finds the focal length in a flat valley of the
bundle adjustment's cost (on the 7-Scenes kitchen 503 px where the sequence's K says 585: the
model bends, and up tilts with it). The scene's edges give an independent witness, used to check
a self-calibration (:func:`reconstruction.align.check_focal`). Walls, floors, cabinets and
door frames run along three orthogonal directions, and the vanishing points v1, v2 of two of them
satisfy (v1 - c) . (v2 - c) = -f^2 (c the principal point): a frame whose edges converge to two
or three finite vanishing points fixes f; one whose edges stay parallel in the image (a vanishing
point at infinity) says nothing about it.

Per frame, for each focal length of a grid, RANSAC fits Manhattan frames to the LSD segments
(two segments give one direction, a third segment the second, orthogonal to it, their cross
product the third) and scores each by the summed length of the segments pointing at one of its
three vanishing points; the same random segments are drawn for every focal length, so the scores
differ by the focal length alone. A frame whose scores peak well inside the grid is informative;
its focal length is the middle of the peak. The drive's is the median of the informative
frames'. The principal point is taken at the image centre.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from perception.vanishing import detect_segments, segments_agree


@dataclass(frozen=True)
class FocalConfig:
    """How to find the focal length from edges. Focal lengths as a multiple of the image width."""

    min_focal: float = 0.4  #: about 103 degrees of horizontal field of view
    max_focal: float = 2.5  #: about 23 degrees
    grid: int = 43  #: focal lengths tried, spaced evenly in log between the two (4.5 % apart)
    #: Segments shorter than this fraction of the image diagonal are ignored.
    min_length: float = 0.04
    #: A segment points at a vanishing point when the line from its midpoint to it is within
    #: this angle.
    inlier_deg: float = 1.5
    hypotheses: int = 200  #: Manhattan frames drawn per frame (the same for every focal length)
    #: A frame informs the focal length when its best score beats the better of the grid's two
    #: ends by this factor.
    min_peak: float = 1.1
    #: Focal lengths scoring within this share of the best are as good (see :func:`frame_focal`).
    plateau: float = 0.02
    min_segments: int = 12
    max_frames: int = 20  #: frames of a drive used, evenly spread over it
    seed: int = 0


@dataclass
class FocalEstimate:
    """The drive's focal length from its edges (:func:`edge_focal`)."""

    focal_px: float | None  #: None when too few frames informed it
    frames_used: int  #: frames whose edges peaked at one focal length
    frames_tried: int


@dataclass
class _Segments:
    """A frame's segments about the image centre (pixels): ends (N, 4), unit directions (N, 2),
    midpoints (N, 2), lengths (N,)."""

    ends: np.ndarray
    unit: np.ndarray
    mid: np.ndarray
    length: np.ndarray


def _segments(grey: np.ndarray, cfg: FocalConfig) -> _Segments | None:
    h, w = grey.shape
    seg = detect_segments(grey, cfg.min_length * np.hypot(w, h)).astype(np.float64)
    if len(seg) < cfg.min_segments:
        return None
    ends = seg - np.array([w / 2.0, h / 2.0, w / 2.0, h / 2.0])
    length = np.hypot(*(ends[:, 2:] - ends[:, :2]).T)
    return _Segments(ends, (ends[:, 2:] - ends[:, :2]) / length[:, None], (ends[:, :2] + ends[:, 2:]) / 2, length)


def _manhattan_vps(s: _Segments, f: float, triples: tuple[np.ndarray, np.ndarray, np.ndarray]) -> np.ndarray:
    """(H, 3, 3) homogeneous vanishing points (pixels about the centre) of the Manhattan frames
    that segments a, b (one direction) and k (the second) give at focal length ``f``; frames
    the segments leave undetermined are zeros."""
    n = len(s.length)
    rays = np.concatenate([np.c_[s.ends[:, :2], np.full(n, f)], np.c_[s.ends[:, 2:], np.full(n, f)]])
    normals = np.cross(rays[:n], rays[n:])  # interpretation planes, camera frame
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    a, b, k = triples
    d1 = np.cross(normals[a], normals[b])
    d2 = np.cross(normals[k], d1)
    dirs = np.stack([d1, d2, np.cross(d1, d2)], axis=1)
    norm = np.linalg.norm(dirs, axis=2, keepdims=True)
    dirs = np.where(norm > 1e-9, dirs / np.maximum(norm, 1e-300), 0.0)
    return np.concatenate([dirs[:, :, :2] * f, dirs[:, :, 2:]], axis=2)  # (f dx, f dy, dz)


def frame_focal_scores(grey: np.ndarray, cfg: FocalConfig = FocalConfig()) -> tuple[np.ndarray, np.ndarray] | None:
    """A (H, W) uint8 grey image's Manhattan score per focal length of the grid.

    Returns:
        (focal lengths in pixels (G,), best score per focal length (G,): the summed length in
        pixels of the segments that point at one of the best Manhattan frame's vanishing points),
        or None with fewer than ``cfg.min_segments`` segments.
    """
    s = _segments(grey, cfg)
    if s is None:
        return None
    focals = grey.shape[1] * np.geomspace(cfg.min_focal, cfg.max_focal, cfg.grid)
    rng = np.random.default_rng(cfg.seed)
    p = s.length / s.length.sum()
    a, b, k = (rng.choice(len(s.length), cfg.hypotheses, p=p) for _ in range(3))
    ok = (a != b) & (a != k) & (b != k)
    triples = (a[ok], b[ok], k[ok])
    sin_thr = np.sin(np.radians(cfg.inlier_deg))
    scores = np.zeros(len(focals))
    for g, f in enumerate(focals):
        vps = _manhattan_vps(s, f, triples)
        valid = np.any(vps != 0, axis=2)  # (H, 3)
        pointing = segments_agree(vps.reshape(-1, 3), s.unit, s.mid, sin_thr).reshape(len(vps), 3, -1)
        agree = (pointing & valid[:, :, None]).any(axis=1)
        scores[g] = float((agree @ s.length).max())
    return focals, scores


def frame_focal(grey: np.ndarray, cfg: FocalConfig = FocalConfig()) -> float | None:
    """A frame's focal length in pixels from its edges: the middle (in log focal length) of the
    run of the grid's focal lengths around the best (:func:`frame_focal_scores`) that score
    within ``cfg.plateau`` of it (exact edges fit a range of focal lengths within the inlier
    angle equally well); None when the scores do not peak inside the grid by ``cfg.min_peak``
    (edges parallel in the image, too few of them)."""
    found = frame_focal_scores(grey, cfg)
    if found is None:
        return None
    focals, scores = found
    g = int(np.argmax(scores))
    if g in (0, len(scores) - 1) or scores[g] < cfg.min_peak * max(scores[0], scores[-1]):
        return None
    high = scores >= (1 - cfg.plateau) * scores[g]
    lo, hi = g, g
    while lo > 0 and high[lo - 1]:
        lo -= 1
    while hi < len(scores) - 1 and high[hi + 1]:
        hi += 1
    return float(np.sqrt(focals[lo] * focals[hi]))


def edge_focal(greys: list[np.ndarray], cfg: FocalConfig = FocalConfig()) -> FocalEstimate:
    """The focal length (pixels) that the frames' edges agree on: the median of the informative
    frames' (:func:`frame_focal`); frames of one camera and size."""
    found = [f for f in (frame_focal(g, cfg) for g in greys) if f is not None]
    return FocalEstimate(float(np.median(found)) if found else None, len(found), len(greys))
