"""Synthetic images with known answers for the perception tests."""

from __future__ import annotations

import cv2
import numpy as np


def corridor(vp=(352.0, 200.0), size=(640, 480), seed=0, box: tuple[int, int, int, int] | None = None):
    """A one-point-perspective corridor drawn towards ``vp``: (rgb, floor mask).

    The far wall is the image border shrunk towards the VP, so the four trapezoids between the
    two (floor, walls, ceiling) have edges through the VP, as do the floor tiles' seams. ``box``
    (x0, y0, x1, y1) draws a brown box standing on the floor (its pixels are not floor).
    """
    w, h = size
    rng = np.random.default_rng(seed)
    vx, vy = vp
    s = 0.25  # the far wall: the image border shrunk towards the VP by this factor
    corners = np.array([[0, 0], [w, 0], [w, h], [0, h]], float)
    far = np.asarray(vp) + s * (corners - np.asarray(vp))
    (fx0, fy0), (fx1, fy1) = far[0], far[2]
    img = np.zeros((h, w, 3), np.uint8)
    colours = {"ceiling": (225, 225, 230), "right": (150, 160, 200), "floor": (120, 95, 70), "left": (150, 160, 200)}
    quads = {"ceiling": (0, 1), "right": (1, 2), "floor": (2, 3), "left": (3, 0)}
    floor = np.zeros((h, w), np.uint8)
    for name, (a, b) in quads.items():
        poly = np.array([corners[a], corners[b], far[b], far[a]], np.int32)
        cv2.fillPoly(img, [poly], colours[name])
        if name == "floor":
            cv2.fillPoly(floor, [poly], 1)
    cv2.rectangle(img, (int(fx0), int(fy0)), (int(fx1), int(fy1)), (90, 110, 90), -1)
    for x in np.linspace(-w, 2 * w, 13):  # tile seams towards the VP
        cv2.line(img, (int(x), h), (int(vx), int(vy)), (100, 80, 60), 1, cv2.LINE_AA)
    for name, (a, b) in quads.items():
        if name != "floor":
            poly = np.array([corners[a], corners[b], far[b], far[a]], np.int32)
            cv2.fillPoly(img, [poly], colours[name])
    cv2.rectangle(img, (int(fx0), int(fy0)), (int(fx1), int(fy1)), (90, 110, 90), -1)
    mask = floor.astype(bool)
    mask[int(fy0):int(fy1) + 1, int(fx0):int(fx1) + 1] = False  # the far wall covers the floor's far edge
    if box is not None:
        x0, y0, x1, y1 = box
        cv2.rectangle(img, (x0, y0), (x1, y1), (40, 60, 150), -1)
        mask[y0:y1 + 1, x0:x1 + 1] = False
    noisy = img.astype(np.int16) + rng.normal(0, 3, img.shape).astype(np.int16)
    return np.clip(noisy, 0, 255).astype(np.uint8), mask
