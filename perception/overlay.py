"""An image with what perception found drawn on it, for engineers judging a verdict."""

from __future__ import annotations

import cv2
import numpy as np

from perception.labels import LABEL_COLORS, Label
from perception.pipeline import Perception


def draw_overlay(rgb: np.ndarray, p: Perception) -> np.ndarray:
    """(h, w, 3) uint8 RGB at the analysis size: floor in green, obstacle masks in red (nearest
    the most opaque), the horizon, the edge (blue), depth (yellow) and fused (red) VPs, the ROI
    and the three module verdicts with their features."""
    h, w = p.shape
    img = cv2.resize(rgb, (w, h), interpolation=cv2.INTER_AREA).astype(np.float32)
    green = np.array(LABEL_COLORS[Label.FLOOR], np.float32)
    img[p.floor.mask] = 0.55 * img[p.floor.mask] + 0.45 * green
    red = np.array(LABEL_COLORS[Label.OBSTACLE], np.float32)
    for rank, o in enumerate(p.verdicts.obstacles):
        m = p.floor.masks == o["segment"]
        a = 0.6 if rank == 0 else 0.35
        img[m] = (1 - a) * img[m] + a * red
    out = np.clip(img, 0, 255).astype(np.uint8)
    hz = int(round(p.horizon_v))
    cv2.line(out, (0, hz), (w - 1, hz), (255, 255, 255), 1, cv2.LINE_AA)
    x0, y0, x1, y1 = p.floor.roi
    cv2.rectangle(out, (x0, y0), (x1 - 1, y1 - 1), (255, 255, 255), 1)
    for pt, colour in ((p.edge_vp, (60, 120, 255)), (p.depth_vp, (255, 220, 0)), (p.fused_vp, (255, 40, 40))):
        if pt is not None and np.all(np.abs(pt) < 1e5):
            cv2.circle(out, (int(round(pt[0])), int(round(pt[1]))), 4, colour, 2, cv2.LINE_AA)
    v = p.verdicts
    text = [f"gap {v.gap_x:.3f} -> {int(v.gap)}", f"disp {v.dispersion_x:.2f} -> {int(v.dispersion)}",
            f"depth -> {int(v.depth)}", f"FUSED {int(v.fused)}"]
    for i, line in enumerate(text):
        cv2.putText(out, line, (4, 12 + 12 * i), cv2.FONT_HERSHEY_SIMPLEX, 0.38, (0, 0, 0), 3, cv2.LINE_AA)
        cv2.putText(out, line, (4, 12 + 12 * i), cv2.FONT_HERSHEY_SIMPLEX, 0.38, (255, 255, 255), 1, cv2.LINE_AA)
    return out
