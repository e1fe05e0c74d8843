"""What the map layers draw: colours by RGB / label / confidence, the label filter, and the
voxel-decimated level of detail that keeps a point cloud of any size within a point budget."""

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


def voxel_clusters(xyz: np.ndarray, budget: int) -> tuple[np.ndarray, np.ndarray]:
    """Group (N, 3) points by the finest voxel grid that leaves at most ``budget`` occupied
    voxels, so a cloud or mesh thins evenly (dense areas first).

    Returns:
        ``(first, cluster)``: (M,) int64 index of the first point in each voxel (M <= budget)
        and (N,) int64 the voxel (0..M-1) of each point. All points keep their own voxel when
        N <= budget.
    """
    n = len(xyz)
    if n <= budget:
        return np.arange(n), np.arange(n)
    if budget <= 0:
        return np.zeros(0, np.int64), np.zeros(n, np.int64)
    lo = xyz.min(axis=0)
    extent = np.maximum(xyz.max(axis=0) - lo, 1e-6)

    def group(voxel: float) -> tuple[np.ndarray, np.ndarray]:
        keys = np.floor((xyz - lo) / voxel).astype(np.int64)
        dims = keys.max(axis=0) + 1
        flat = (keys[:, 0] * dims[1] + keys[:, 1]) * dims[2] + keys[:, 2]
        _, first, cluster = np.unique(flat, return_index=True, return_inverse=True)
        return first, cluster.ravel()

    # Bisect the voxel size (in log scale) around the one that would give ``budget`` cells on
    # the bounding box's surface, for the finest grid within the budget (to 90 % of it).
    area = 2 * (extent[0] * extent[1] + extent[1] * extent[2] + extent[0] * extent[2])
    guess = float(np.sqrt(area / budget))
    small, large = guess / 4, guess * 4
    while len(group(large)[0]) > budget:
        small, large = large, large * 4
    best = group(large)
    for _ in range(24):
        voxel = float(np.sqrt(small * large))
        first, cluster = group(voxel)
        if len(first) <= budget:
            large, best = voxel, (first, cluster)
            if len(first) >= 0.9 * budget:
                break
        else:
            small = voxel
    return best


def decimate(xyz: np.ndarray, budget: int) -> np.ndarray:
    """(M,) sorted indices of at most ``budget`` of the (N, 3) points, one per voxel
    (:func:`voxel_clusters`); all indices when N <= budget."""
    return np.sort(voxel_clusters(xyz, budget)[0])


def simplify_mesh(xyz: np.ndarray, faces: np.ndarray, budget: int) -> tuple[np.ndarray, np.ndarray]:
    """Vertex clustering of a triangle mesh to at most ``budget`` vertices: each voxel's first
    vertex stands for the voxel (so it keeps its own colour, label and confidence) and faces
    that collapse are dropped.

    Args:
        xyz: (N, 3) vertices; faces: (F, 3) indices into them.
    Returns:
        ``(keep, new_faces)``: (M,) indices of the kept vertices, (F', 3) int32 faces into ``keep``.
    """
    first, cluster = voxel_clusters(xyz, budget)
    f = cluster[faces]
    ok = (f[:, 0] != f[:, 1]) & (f[:, 1] != f[:, 2]) & (f[:, 0] != f[:, 2])
    return first, f[ok].astype(np.int32)


def nice_length(extent_m: float) -> float:
    """A round scale-bar length (1, 2 or 5 × 10^k metres) about a fifth of ``extent_m``."""
    target = max(extent_m / 5, 1e-3)
    base = 10 ** np.floor(np.log10(target))
    for step in (5, 2, 1):
        if step * base <= target:
            return float(step * base)
    return float(base)


def legend_html() -> str:
    """The label colours as a small HTML legend."""
    items = "".join(
        f'<span style="display:inline-block;margin-right:10px"><span style="display:inline-block;width:11px;'
        f'height:11px;background:rgb{LABEL_COLORS[lab]};margin-right:4px"></span>{lab.name.lower()}</span>'
        for lab in MAP_LABELS)
    return f'<div style="font-size:0.8em">{items}</div>'
