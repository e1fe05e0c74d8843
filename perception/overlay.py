"""An image with what perception found drawn on it, for engineers judging a verdict."""

from __future__ import annotations

import cv2
import numpy as np

from perception.labels import LABEL_COLORS, Label
from perception.pipeline import Perception

#: VP marker colours (RGB) on the overlay.
VP_COLORS = {"edge": (60, 120, 255), "depth": (255, 220, 0), "fused": (255, 40, 40)}
#: What the overlay's marks mean, (RGB, words), for a legend beside it (the image carries no text:
#: at a panel's width it would be too small to read; the verdicts and features go in a table).
OVERLAY_LEGEND: tuple[tuple[tuple[int, int, int], str], ...] = (
    (LABEL_COLORS[Label.FLOOR], "floor"),
    (LABEL_COLORS[Label.OBSTACLE], "obstacle in the path (nearest the most opaque)"),
    ((255, 255, 255), "horizon line, floor search box"),
    (VP_COLORS["edge"], "edge VP"), (VP_COLORS["depth"], "depth VP"), (VP_COLORS["fused"], "fused VP"),
)


def draw_overlay(rgb: np.ndarray, p: Perception) -> np.ndarray:
    """(h, w, 3) uint8 RGB at the analysis size: floor in green, obstacle masks in red (nearest
    the most opaque), the horizon, the ROI and the edge, depth and fused VPs (:data:`OVERLAY_LEGEND`)."""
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
    radius = max(4, round(w / 64))  # a few pixels wide at any analysis size
    for pt, key in ((p.edge_vp, "edge"), (p.depth_vp, "depth"), (p.fused_vp, "fused")):
        if pt is not None and np.all(np.abs(pt) < 1e5):
            c = (int(round(pt[0])), int(round(pt[1])))
            cv2.circle(out, c, radius + 1, (0, 0, 0), 4, cv2.LINE_AA)  # a dark rim: visible on any background
            cv2.circle(out, c, radius + 1, VP_COLORS[key], 2, cv2.LINE_AA)
    return out
