"""Segmentation backends: an image in, a partition into segments out.

Every backend returns a label map (each pixel belongs to exactly one segment), so the floor
and obstacle modules do not care whether the segments came from a classical
over-segmentation or from a SAM-family "segment everything" model (whose overlapping masks
are painted into a partition, larger masks first).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import cv2
import numpy as np

from perception.image import resize_to_width


@dataclass
class Segments:
    """A partition of an image into ``count`` segments, and their adjacency."""

    labels: np.ndarray  #: (H, W) int32, 0..count-1

    @property
    def count(self) -> int:
        return int(self.labels.max()) + 1

    def areas(self) -> np.ndarray:
        """(count,) pixels per segment."""
        return np.bincount(self.labels.ravel(), minlength=self.count)

    def mean(self, values: np.ndarray) -> np.ndarray:
        """(count, C) mean of (H, W, C) or (H, W) ``values`` over each segment (NaN ignored)."""
        v = values.reshape(self.labels.size, -1).astype(np.float64)
        ok = np.isfinite(v)
        lab = self.labels.ravel()
        out = np.empty((self.count, v.shape[1]))
        for c in range(v.shape[1]):
            s = np.bincount(lab, np.where(ok[:, c], v[:, c], 0), self.count)
            n = np.bincount(lab, ok[:, c].astype(np.float64), self.count)
            out[:, c] = np.where(n > 0, s / np.maximum(n, 1), np.nan)
        return out

    def boundaries(self, strength: np.ndarray, depth: np.ndarray | None = None
                   ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Adjacent segment pairs, their shared boundary length, mean ``strength`` across it and
        mean depth step across it.

        Args:
            strength: (H, W) float, e.g. gradient magnitude; averaged over both pixels of each
                4-neighbour pair that straddles the boundary.
            depth: (H, W) float, larger = farther, NaN / 0 unknown; the step of a pixel pair is
                ``|log d1 - log d2|``, infinite where either depth is unknown.
        Returns:
            pairs (P, 2) int (a < b), length (P,) pixel pairs, mean strength (P,), mean depth
            step (P,) (inf where more than half the pairs have no depth; zeros without depth).
        """
        lab = self.labels
        n = self.count
        h_cut, v_cut = (slice(None), slice(None, -1)), (slice(None, -1), slice(None))
        h_nb, v_nb = (slice(None), slice(1, None)), (slice(1, None), slice(None))

        def pairs_of(x):
            return np.concatenate([x[h_cut].ravel(), x[v_cut].ravel()]), \
                np.concatenate([x[h_nb].ravel(), x[v_nb].ravel()])

        a, b = pairs_of(lab)
        s1, s2 = pairs_of(strength)
        cut = a != b
        lo = np.minimum(a[cut], b[cut]).astype(np.int64)
        hi = np.maximum(a[cut], b[cut]).astype(np.int64)
        uniq, inverse, counts = np.unique(lo * n + hi, return_inverse=True, return_counts=True)
        mean_strength = np.bincount(inverse, ((s1 + s2) / 2)[cut], len(uniq)) / counts
        step = np.zeros(len(uniq))
        if depth is not None:
            with np.errstate(divide="ignore", invalid="ignore"):
                log_d = np.log(np.where(depth > 0, depth, np.nan))
            d1, d2 = pairs_of(log_d)
            diff = np.abs(d1 - d2)[cut]
            ok = np.isfinite(diff)
            n_ok = np.bincount(inverse, ok.astype(float), len(uniq))
            step = np.bincount(inverse, np.where(ok, diff, 0), len(uniq)) / np.maximum(n_ok, 1)
            step[n_ok < counts / 2] = np.inf
        return np.c_[uniq // n, uniq % n], counts, mean_strength, step

class Segmenter(Protocol):
    """A segmentation backend."""

    def segment(self, rgb: np.ndarray) -> Segments:
        """Partition of the (H, W, 3) uint8 RGB image."""
        ...


@dataclass(frozen=True)
class FelzenszwalbSegmenter:
    """Classical, weight-free default: Felzenszwalb-Huttenlocher graph segmentation on Lab
    colour (scikit-image), run at ``width`` pixels across and scaled back.

    ``scale`` is relative to a 320-px-wide image (scikit-image's is in pixels of the input).
    """

    scale: float = 120.0
    sigma: float = 0.8
    min_size: int = 40
    width: int = 320

    def segment(self, rgb: np.ndarray) -> Segments:
        from skimage.segmentation import felzenszwalb

        h, w = rgb.shape[:2]
        small = resize_to_width(rgb, self.width)
        labels = felzenszwalb(small, scale=self.scale, sigma=self.sigma, min_size=self.min_size).astype(np.int32)
        if labels.shape != (h, w):
            labels = cv2.resize(labels, (w, h), interpolation=cv2.INTER_NEAREST)
        return Segments(_compact(labels))


def _compact(labels: np.ndarray) -> np.ndarray:
    """Renumber labels to 0..n-1 (no gaps)."""
    uniq, inverse = np.unique(labels, return_inverse=True)
    return inverse.reshape(labels.shape).astype(np.int32)


def masks_to_segments(masks: list[np.ndarray], shape: tuple[int, int], min_area: float = 0.0005) -> Segments:
    """Paint overlapping boolean masks into a partition: larger masks first, smaller on top.
    Pixels no mask covers become segments of their own, one per connected component, except
    slivers (mask borders: gone after a 5x5 erosion, or smaller than ``min_area`` of the image),
    which join the segment they touch most."""
    labels = np.full(shape, -1, np.int32)
    for i, m in enumerate(sorted(masks, key=lambda m: -int(m.sum()))):
        labels[m] = i
    rest = labels < 0
    if rest.any():
        n, comp, stats, _ = cv2.connectedComponentsWithStats(rest.astype(np.uint8), connectivity=4)
        for c in range(1, n):
            part = comp == c
            ring = cv2.dilate(part.astype(np.uint8), np.ones((3, 3), np.uint8)).astype(bool) & ~part
            touching = labels[ring & (labels >= 0)]
            thin = not cv2.erode(part.astype(np.uint8), np.ones((5, 5), np.uint8)).any()
            if (thin or stats[c, cv2.CC_STAT_AREA] < min_area * labels.size) and len(touching):
                labels[part] = np.bincount(touching).argmax()
            else:
                labels[part] = len(masks) + c
    return Segments(_compact(labels))
