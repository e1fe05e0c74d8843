"""The minimap: the map's floor plan seen from above (floor, walls, obstacles by label colour),
the drive's camera path, where the browser's camera is and looks, and the frame selected in the
inspector; with a north arrow for the world's +y and a scale bar. For finding places in large
sites.

Conventions: world frame Z up, metres; the plan's image has +x to the right and +y up.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from perception.labels import LABEL_COLORS, Label
from viewer.layers import nice_length

#: Plan colours (RGB) by label, lighter than the map's so the marks drawn on them stand out.
PLAN_COLORS = {Label.FLOOR: (200, 232, 200), Label.WALL: (70, 130, 220), Label.OBSTACLE: (230, 120, 110),
               Label.OTHER: (190, 190, 190)}
BACKGROUND = (250, 250, 250)
CAMERA_COLOR = (200, 0, 200)
FRAME_COLOR = LABEL_COLORS[Label.PICTURE]
PATH_COLOR = (250, 160, 30)


@dataclass
class Plan:
    """A floor plan image and where the world lies in it.

    ``image`` (H, W, 3) uint8 RGB; a world point (x, y) is at pixel
    ``((x - origin[0]) * px_per_m, H - 1 - (y - origin[1]) * px_per_m)``."""

    image: np.ndarray
    origin: np.ndarray  #: (2,) world x, y of the image's bottom-left corner, metres
    px_per_m: float
    metric: bool = True

    def pixel(self, xy: np.ndarray) -> np.ndarray:
        """(N, 2) int pixel columns and rows of world points (N, 2+)."""
        p = (np.asarray(xy, float)[:, :2] - self.origin) * self.px_per_m
        return np.c_[p[:, 0], self.image.shape[0] - 1 - p[:, 1]].round().astype(np.int32)


def floor_plan(xyz: np.ndarray, labels: np.ndarray, path_xy: np.ndarray, lo: np.ndarray, hi: np.ndarray,
               size_px: int = 300, cut_m: float = 2.2, metric: bool = True) -> Plan:
    """The plan of a map's vertices (N, 3) with their labels (N,), below ``cut_m``, inside the box
    ``lo``..``hi`` (world x, y; metres) with a margin, its longer side ``size_px``; walls drawn over
    obstacles over floor. The camera path (M, 2+) is drawn on it."""
    lo, hi = np.asarray(lo, float)[:2], np.asarray(hi, float)[:2]
    margin = 0.05 * float(max(hi - lo)) + 0.2
    origin, span = lo - margin, (hi - lo) + 2 * margin
    px_per_m = (size_px - 1) / float(max(span.max(), 1e-6))
    h = int(np.ceil(span[1] * px_per_m)) + 1
    w = int(np.ceil(span[0] * px_per_m)) + 1
    # A raster of codes, 0 empty and then by drawing priority: walls over obstacles over floor.
    order = (Label.OTHER, Label.FLOOR, Label.OBSTACLE, Label.WALL)
    codes = np.zeros((h, w), np.uint8)
    probe = Plan(codes, origin, px_per_m, metric)
    keep = xyz[:, 2] < cut_m
    for code, lab in enumerate(order, start=1):
        sel = keep & (labels == lab)
        if sel.any():
            uv = probe.pixel(xyz[sel])
            ok = (uv[:, 0] >= 0) & (uv[:, 0] < w) & (uv[:, 1] >= 0) & (uv[:, 1] < h)
            codes[uv[ok, 1], uv[ok, 0]] = np.maximum(codes[uv[ok, 1], uv[ok, 0]], code)
    # Close the one-pixel gaps between vertices: a plan, not a scatter.
    codes = np.where(codes == 0, cv2.dilate(codes, np.ones((3, 3), np.uint8)), codes)
    lut = np.array([BACKGROUND] + [PLAN_COLORS[lab] for lab in order], np.uint8)
    plan = Plan(lut[codes], origin, px_per_m, metric)
    img = plan.image
    if len(path_xy) > 1:
        cv2.polylines(img, [plan.pixel(path_xy)], False, PATH_COLOR, 2, cv2.LINE_8)
    _north_and_scale(plan, span)
    return plan


def _north_and_scale(plan: Plan, span: np.ndarray) -> None:
    img = plan.image
    h, w = img.shape[:2]
    x, y = w - 16, 28
    cv2.arrowedLine(img, (x, y), (x, y - 18), (30, 30, 30), 2, cv2.LINE_AA, tipLength=0.4)
    cv2.putText(img, "+y", (x - 9, y + 14), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (30, 30, 30), 1, cv2.LINE_AA)
    length = nice_length(float(span.max()))
    n = int(round(length * plan.px_per_m))
    cv2.line(img, (8, h - 10), (8 + n, h - 10), (30, 30, 30), 2)
    text = (f"{length:g} m" if length >= 1 else f"{length * 100:g} cm") if plan.metric else f"{length:g} units"
    cv2.putText(img, text, (8, h - 15), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (30, 30, 30), 1, cv2.LINE_AA)


def draw_views(plan: Plan, camera: tuple[np.ndarray, np.ndarray] | None,
               frame: tuple[np.ndarray, np.ndarray] | None, fov_rad: float = 1.0) -> np.ndarray:
    """A copy of the plan with the browser's camera (position (3,), look direction (3,)) as a
    wedge of its field of view and the selected frame as a dot with its heading; a view from
    outside the plan is drawn at its edge."""
    img = plan.image.copy()
    reach = 40  # pixels
    for view, colour, wedge in ((frame, FRAME_COLOR, False), (camera, CAMERA_COLOR, True)):
        if view is None:
            continue
        pos, look = np.asarray(view[0], float), np.asarray(view[1], float)
        # A view from outside the plan (an overview from afar) is drawn at the plan's edge.
        c = np.clip(plan.pixel(pos[None])[0], 6, np.array(img.shape[1::-1]) - 7)
        heading = np.arctan2(look[1], look[0])
        if np.linalg.norm(look[:2]) > 1e-6 * np.linalg.norm(look):
            if wedge:
                pts = [c] + [c + reach * np.array([np.cos(a), -np.sin(a)])
                             for a in np.linspace(heading - fov_rad / 2, heading + fov_rad / 2, 9)]
                overlay = img.copy()
                cv2.fillPoly(overlay, [np.round(pts).astype(np.int32)], colour, cv2.LINE_AA)
                img[:] = cv2.addWeighted(overlay, 0.35, img, 0.65, 0)
            tip = np.round(c + 0.5 * reach * np.array([np.cos(heading), -np.sin(heading)])).astype(int)
            cv2.line(img, tuple(int(v) for v in c), tuple(int(v) for v in tip), colour, 2, cv2.LINE_AA)
        cv2.circle(img, tuple(int(v) for v in c), 5, (30, 30, 30), -1, cv2.LINE_AA)
        cv2.circle(img, tuple(int(v) for v in c), 4, colour, -1, cv2.LINE_AA)
    return img
