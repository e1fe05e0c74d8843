"""Level of detail for maps: voxel clustering that thins a point cloud or a triangle mesh of any
size to a budget, evenly (dense areas first), each kept vertex one of the originals (so it keeps
its own colour, label and confidence). The viewer sends browsers such clouds and meshes; the
export writes such meshes for tools that cannot take the full one."""

from __future__ import annotations

import numpy as np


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
