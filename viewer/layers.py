"""What the map layers draw: colours by RGB / label / confidence, the label filter, the scale bar
and the legend (the level of detail is :mod:`backend.lod`'s)."""

from __future__ import annotations

import cv2
import numpy as np

from perception.labels import LABEL_COLORS, Label
from reconstruction.fusion import MAP_LABELS

COLOR_MODES = ("rgb", "label", "confidence")
#: Layer names, in the order the panel lists them.
LAYERS = ("mesh", "point cloud", "sparse points", "camera path", "frustums", "annotations")


def vertex_colors(mode: str, rgb: np.ndarray, labels: np.ndarray, confidence: np.ndarray) -> np.ndarray:
    """(N, 3) uint8 colours of N vertices for a colour mode.

    Args:
        rgb: (N, 3) uint8 fused colour; labels: (N,) uint8 :class:`Label`; confidence: (N,) in [0, 1].
    """
    if mode == "rgb":
        return np.ascontiguousarray(rgb, np.uint8)
    if mode == "label":
        table = np.zeros((256, 3), np.uint8)
        for lab, colour in LABEL_COLORS.items():
            table[int(lab)] = colour
        return table[labels]
    if mode == "confidence":
        grey = np.clip(np.asarray(confidence, np.float32) * 255, 0, 255).astype(np.uint8)
        return cv2.applyColorMap(grey.reshape(-1, 1), cv2.COLORMAP_VIRIDIS).reshape(-1, 3)[:, ::-1].copy()
    raise ValueError(f"unknown colour mode {mode!r}; choose one of {', '.join(COLOR_MODES)}")


def label_mask(labels: np.ndarray, shown: set[Label]) -> np.ndarray:
    """(N,) bool: the vertices whose label is shown."""
    return np.isin(labels, [int(x) for x in shown])


def nice_length(extent_m: float) -> float:
    """A round scale-bar length (1, 2 or 5 × 10^k metres) about a fifth of ``extent_m``."""
    target = max(extent_m / 5, 1e-3)
    base = 10 ** np.floor(np.log10(target))
    for step in (5, 2, 1):
        if step * base <= target:
            return float(step * base)
    return float(base)


def legend_html(mode: str = "label") -> str:
    """A small HTML legend for colour mode ``mode`` (:data:`COLOR_MODES`): the label colours, the
    confidence's colour ramp with its numbers, or a note that the colours are the scan's own."""
    if mode == "confidence":  # the ramp vertex_colors draws, with its numbers
        values = np.linspace(0, 1, 11)
        ramp = vertex_colors("confidence", np.zeros((11, 3), np.uint8), np.zeros(11, np.uint8), values)
        stops = ", ".join(f"rgb({r},{g},{b}) {100 * v:.0f}%" for (r, g, b), v in zip(ramp.tolist(), values))
        ticks = "".join(f'<span style="position:absolute;left:{100 * v:.0f}%;transform:translateX(-{100 * v:.0f}%)">'
                        f'{v:g}</span>' for v in (0, 0.25, 0.5, 0.75, 1))
        return ('<div style="font-size:0.8em">label confidence (the frames\' vote share)'
                f'<div style="height:10px;margin-top:2px;background:linear-gradient(to right, {stops})"></div>'
                f'<div style="position:relative;height:1.2em">{ticks}</div></div>')
    if mode == "rgb":
        return '<div style="font-size:0.8em">the scan\'s own colours</div>'
    items = "".join(
        f'<span style="display:inline-block;margin-right:10px"><span style="display:inline-block;width:11px;'
        f'height:11px;background:rgb{LABEL_COLORS[lab]};margin-right:4px"></span>{lab.name.lower()}</span>'
        for lab in MAP_LABELS)
    return f'<div style="font-size:0.8em">{items}</div>'
