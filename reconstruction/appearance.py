"""Is a removed object and an added one the same object, moved? Asked of their images.

A moved object keeps its look. The SIFT features that A's best frames of the removed object
have on it (keypoints whose depth puts them inside its box) are matched to those B's best
frames of the added object have on it (Lowe's ratio test); the matches' 3D points (from each
frame's depth, in A's world frame) must agree with one motion in the floor plane (a yaw and a
shift, RANSAC). The number of matches that agree is the evidence: two different objects (a
box removed here, a bin added there) share no features that move together.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import cv2
import numpy as np

from reconstruction.changes import ChangeObject, DepthView
from reconstruction.localise import Drive


@dataclass(frozen=True)
class AppearanceConfig:
    """Settings of :func:`same_object_matches`. Lengths in metres."""

    frames: int = 3  #: the best frames of each drive looked at, per object
    box_margin_m: float = 0.05  #: a keypoint is on the object when its 3D point is this close to its box
    ratio: float = 0.8  #: Lowe's ratio test
    tolerance_m: float = 0.08  #: a match agrees with a motion when its points land this close
    iterations: int = 300  #: RANSAC samples (pairs of matches)
    #: Objects are the same when at least this many matches agree with one motion.
    min_matches: int = 8
    seed: int = 0


@dataclass
class ObjectFeatures:
    """The features a drive's frames have on one object: (N, 128) float32 descriptors and their
    (N, 3) points in A's world frame (metres)."""

    descriptors: np.ndarray
    points: np.ndarray


def object_features(box_min: np.ndarray, box_max: np.ndarray, frames: Sequence[int], drive: Drive,
                    views: dict[int, DepthView], cfg: AppearanceConfig = AppearanceConfig()) -> ObjectFeatures:
    """The features of ``frames`` (of ``drive``) whose depth puts them in the box (A's frame).

    Args:
        views: frame index -> its depth map, posed in A's world frame.
    """
    desc, pts = [], []
    lo, hi = np.asarray(box_min) - cfg.box_margin_m, np.asarray(box_max) + cfg.box_margin_m
    for idx in list(frames)[:cfg.frames]:
        v = views.get(idx)
        if v is None:
            continue
        f = drive.features(idx)
        if not len(f.xy):
            continue
        scale = float(v.K[0, 0] / drive.K[0, 0])  # image pixels -> depth-map pixels
        u = np.floor(f.xy[:, 0] * scale).astype(int)
        w = np.floor(f.xy[:, 1] * scale).astype(int)
        h, wd = v.depth.shape
        ok = np.flatnonzero((u >= 0) & (u < wd) & (w >= 0) & (w < h))
        d = v.depth[w[ok], u[ok]]
        good = np.isfinite(d) & (d > 0)
        ok, d = ok[good], d[good]
        ray = np.c_[f.xy[ok] * scale, np.ones(len(ok))] @ np.linalg.inv(v.K).T
        cam = np.asarray(v.cam_from_world, float)
        world_from_cam = np.linalg.inv(cam if cam.shape == (4, 4) else np.vstack([cam, [0, 0, 0, 1]]))
        p = (ray * d[:, None]) @ world_from_cam[:3, :3].T + world_from_cam[:3, 3]
        inside = np.all((p >= lo) & (p <= hi), axis=1)
        desc.append(f.descriptors[ok[inside]].astype(np.float32))
        pts.append(p[inside])
    if not desc:
        return ObjectFeatures(np.zeros((0, 128), np.float32), np.zeros((0, 3)))
    return ObjectFeatures(np.vstack(desc), np.vstack(pts))


def agreeing_matches(before: ObjectFeatures, after: ObjectFeatures, cfg: AppearanceConfig = AppearanceConfig()) -> int:
    """How many of ``after``'s features match ``before``'s (ratio test) and agree with one
    motion in the floor plane (a yaw about z and a shift; heights kept)."""
    if len(before.descriptors) < 2 or len(after.descriptors) < 2:
        return 0
    pairs = [(m[0].trainIdx, m[0].queryIdx) for m in
             cv2.BFMatcher(cv2.NORM_L2).knnMatch(after.descriptors, before.descriptors, k=2)
             if len(m) == 2 and m[0].distance < cfg.ratio * m[1].distance]
    if len(pairs) < 2:
        return 0
    p = before.points[[i for i, _ in pairs]]
    q = after.points[[j for _, j in pairs]]
    level = np.abs(p[:, 2] - q[:, 2]) <= cfg.tolerance_m  # a moved object stays on the floor
    rng = np.random.default_rng(cfg.seed)
    best = 0
    for _ in range(cfg.iterations):
        i, j = rng.choice(len(pairs), 2, replace=False)
        dp, dq = p[j, :2] - p[i, :2], q[j, :2] - q[i, :2]
        if np.linalg.norm(dp) < 2 * cfg.tolerance_m:
            continue
        yaw = np.arctan2(dq[1], dq[0]) - np.arctan2(dp[1], dp[0])
        c, s = np.cos(yaw), np.sin(yaw)
        R = np.array([[c, -s], [s, c]])
        t = q[i, :2] - R @ p[i, :2]
        inl = level & (np.linalg.norm(p[:, :2] @ R.T + t - q[:, :2], axis=1) <= cfg.tolerance_m)
        best = max(best, int(inl.sum()))
    return best


class SameObject:
    """``same(removed, added)``: the agreeing matches between A's views of a removed object and
    B's views of an added one (:func:`agreeing_matches`), for :func:`~reconstruction.changes.change_objects`.

    Args:
        drive_a, drive_b: each drive's frames and features.
        views_a, views_b: each drive's depth maps, posed in A's world frame.
    """

    def __init__(self, drive_a: Drive, drive_b: Drive, views_a: Sequence[DepthView], views_b: Sequence[DepthView],
                 cfg: AppearanceConfig = AppearanceConfig()):
        self.drive_a, self.drive_b, self.cfg = drive_a, drive_b, cfg
        self.views_a = {v.idx: v for v in views_a}
        self.views_b = {v.idx: v for v in views_b}
        self._cache: dict[tuple, ObjectFeatures] = {}

    def _features(self, side: str, o: ChangeObject) -> ObjectFeatures:
        key = (side, tuple(o.box_min), tuple(o.box_max))
        if key not in self._cache:
            drive, views, frames = (self.drive_a, self.views_a, o.frames_a) if side == "a" else \
                (self.drive_b, self.views_b, o.frames_b)
            self._cache[key] = object_features(o.box_min, o.box_max, frames, drive, views, self.cfg)
        return self._cache[key]

    def __call__(self, removed: ChangeObject, added: ChangeObject) -> int:
        """The agreeing matches when there are at least ``min_matches``, else 0."""
        n = agreeing_matches(self._features("a", removed), self._features("b", added), self.cfg)
        return n if n >= self.cfg.min_matches else 0
