"""Posed depth maps to a labelled triangle mesh and point cloud (TSDF fusion, label fusion).

Geometry: open3d's tensor ``VoxelBlockGrid`` (the legacy ``ScalableTSDFVolume`` returns an
empty volume in open3d 0.20) integrates colour + depth frames; the mesh comes out by marching
cubes, and its vertices are the point cloud (the same zero crossings open3d's
``extract_point_cloud`` returns: one extraction and one labelling serve both). All coordinates
are world frame, metres, Z up.

**Voxel size from the scene scale**: the median depth of the frames over
:attr:`FusionConfig.depth_per_voxel` (a 2 m median depth gives 1.3 cm voxels), clipped to
``[min_voxel_m, max_voxel_m]``; the truncation distance is ``trunc_voxels`` voxels. A pixel of
a W-pixel-wide depth map with focal f covers ``depth / f``: at 320 px and a 65° field of view,
2 m deep pixels are 8 mm wide, so the voxel roughly matches what the depth resolves, and the
truncation (13 cm at 2 m) covers stereo's depth error at the far end of the range.

**Labels**: every vertex (or point) is projected into every frame; a frame *saw* it when the
vertex falls inside the image and the frame's depth there agrees with the vertex's depth
(within ``visibility_tol`` relative). Each such frame votes for its label at that pixel with its
confidence; the vertex takes the label with the most weight, its confidence is that label's
share of the weight, and the frames that saw it are kept as a CSR list (``frame_ptr`` /
``frame_idx``, what "click a point → the frames that saw it" needs).
"""

from __future__ import annotations

import time
from collections.abc import Iterable
from dataclasses import dataclass, fields, is_dataclass, replace

import numpy as np

from perception.labels import Label
from perception.walls import WallConfig, wall_points
from reconstruction.depth import pixel_rays

#: The labels a fused map keeps; everything else becomes OTHER (a picture is part of its wall).
MAP_LABELS = (Label.OTHER, Label.FLOOR, Label.WALL, Label.OBSTACLE)
_TO_MAP = {Label.OTHER: Label.OTHER, Label.FLOOR: Label.FLOOR, Label.WALL: Label.WALL,
           Label.CEILING: Label.OTHER, Label.OBSTACLE: Label.OBSTACLE, Label.PICTURE: Label.WALL}


@dataclass(frozen=True)
class FusionConfig:
    """TSDF and label-fusion settings. Lengths in metres."""

    voxel_m: float | None = None  #: None: from the scene scale (module docstring)
    depth_per_voxel: float = 150.0
    min_voxel_m: float = 0.005
    max_voxel_m: float = 0.05
    #: Truncation in voxels: stereo depth errs by ~1.5 % (6 cm at 4 m); a band narrower than
    #: that drops far surfaces (demo completeness 71 % at 4 voxels, 87 % at 10).
    trunc_voxels: float = 10.0
    depth_max_m: float = 8.0  #: depths beyond this are not integrated (metric maps)
    #: Without a metric scale, depths beyond this many times the median depth are not integrated.
    depth_max_median: float = 4.0
    #: A surface needs more than this integrated weight (about: frames whose stereo saw it) to
    #: be extracted; above 1, one frame's stray depth does not make a surface.
    weight_threshold: float = 1.25
    #: A pixel stereo measured weighs this many times one that hole filling gave (each frame's
    #: measured pixels are integrated this many times; the weight threshold counts in them):
    #: with 2, a surface two frames measured or one measured and one filled is kept, one only
    #: filled depth gave needs three frames, and where filled depth disagrees with measured it
    #: moves the surface a third as far. 1 (all alike) by measurement: 2 took the demo's
    #: completeness below 90 %, its filled planes being as right as stereo (docs/RESULTS.md).
    measured_weight: int = 1
    #: Initial size of the TSDF's hash map, in blocks of 16³ voxels (80 kB each); None: 1.2 x the
    #: blocks the frames' depth touches (:func:`blocks_touched`). The map grows past it, but each
    #: growth copies every block, and allocating far more than needed costs seconds too (40000
    #: blocks: 3.3 GB, 5-15 s, where the demo drive touches 12000).
    block_count: int | None = None
    visibility_tol: float = 0.03  #: relative depth agreement for "the frame saw this vertex"


@dataclass
class FusionFrame:
    """One frame's input to fusion, at the depth map's resolution."""

    idx: int  #: frame index in the version
    depth: np.ndarray  #: (H, W) float32 metres, NaN or 0 unknown
    color: np.ndarray  #: (H, W, 3) uint8 RGB
    K: np.ndarray  #: (3, 3) intrinsics of this resolution
    cam_from_world: np.ndarray  #: (3, 4)
    labels: np.ndarray | None = None  #: (H, W) uint8 :class:`Label`, or None
    confidence: np.ndarray | None = None  #: (H, W) float32 0..1 weight of each pixel's vote
    filled: np.ndarray | None = None  #: (H, W) bool: depth hole filling gave, not stereo; None: none


@dataclass
class FusedMap:
    """A fused map: the TSDF's surface as a triangle mesh. Its vertices (the zero crossings of
    the TSDF on voxel edges) are also the map's point cloud."""

    voxel_m: float
    trunc_m: float
    vertices: np.ndarray  #: (V, 3) float32 world metres
    faces: np.ndarray  #: (F, 3) int32
    vertex_colors: np.ndarray  #: (V, 3) uint8
    vertex_normals: np.ndarray  #: (V, 3) float32
    frames: int  #: frames integrated
    seconds: dict[str, float]  #: "integrate" (all frames) and "extract"


@dataclass
class LabelFusion:
    """Fused labels for a set of 3D positions (vertices or points), row-aligned with them."""

    labels: np.ndarray  #: (N,) uint8 :class:`Label` (one of :data:`MAP_LABELS`)
    confidence: np.ndarray  #: (N,) float32 0..1, the winning label's share of the votes
    frame_ptr: np.ndarray  #: (N + 1,) int64 CSR offsets into ``frame_idx``
    frame_idx: np.ndarray  #: (sum,) int32 frames that saw each position
    votes: np.ndarray  #: (N, len(MAP_LABELS)) float32 vote weight per map label

    def frames_of(self, i: int) -> np.ndarray:
        """Frame indices that saw position ``i``."""
        return self.frame_idx[self.frame_ptr[i]:self.frame_ptr[i + 1]]


def voxel_size(median_depth_m: float, cfg: FusionConfig) -> float:
    """The voxel edge for a scene whose frames' median depth is ``median_depth_m``."""
    if cfg.voxel_m is not None:
        return float(cfg.voxel_m)
    return float(np.clip(median_depth_m / cfg.depth_per_voxel, cfg.min_voxel_m, cfg.max_voxel_m))


def _extrinsic(cam_from_world: np.ndarray) -> np.ndarray:
    T = np.eye(4)
    T[:3] = cam_from_world
    return T


def integrate(frames: Iterable[FusionFrame], voxel_m: float, cfg: FusionConfig = FusionConfig()) -> FusedMap:
    """TSDF-fuse the frames into a mesh (world frame, metres). A frame's measured pixels weigh
    ``cfg.measured_weight`` times its filled ones (:attr:`FusionFrame.filled`; all measured where
    None).

    Raises:
        ValueError: when nothing could be fused (no valid depth in any frame).
    """
    import open3d as o3d
    import open3d.core as o3c

    frames = list(frames)
    trunc_mult, depth_max = float(cfg.trunc_voxels), float(cfg.depth_max_m)
    blocks = cfg.block_count or max(1024, int(1.2 * blocks_touched(frames, voxel_m, voxel_m * trunc_mult, depth_max)))
    vbg = o3d.t.geometry.VoxelBlockGrid(
        attr_names=("tsdf", "weight", "color"), attr_dtypes=(o3c.float32, o3c.float32, o3c.float32),
        attr_channels=((1), (1), (3)), voxel_size=voxel_m, block_resolution=16, block_count=blocks,
        device=o3c.Device("CPU:0"))
    n = 0
    clock = time.perf_counter()
    for f in frames:
        d = np.where(np.isfinite(f.depth) & (f.depth > 0) & (f.depth <= depth_max), f.depth, 0).astype(np.float32)
        if not d.any():
            continue  # open3d aborts on a frame that touches no block
        depth = o3d.t.geometry.Image(o3c.Tensor(np.ascontiguousarray(d)))
        color = o3d.t.geometry.Image(o3c.Tensor(np.ascontiguousarray(f.color.astype(np.float32) / 255.0)))
        K = o3c.Tensor(np.asarray(f.K, np.float64))
        T = o3c.Tensor(_extrinsic(np.asarray(f.cam_from_world, np.float64)))
        try:
            blocks = vbg.compute_unique_block_coordinates(depth, K, T, 1.0, depth_max, trunc_mult)
        except RuntimeError as exc:  # open3d aborts on a frame whose depth touches no block
            if "No block is touched" not in str(exc):
                raise
            continue
        vbg.integrate(blocks, depth, color, K, K, T, 1.0, depth_max, trunc_mult)
        if cfg.measured_weight > 1:  # the measured pixels again: each time their weight grows by one
            measured = depth if f.filled is None else o3d.t.geometry.Image(o3c.Tensor(np.where(f.filled, 0, d)))
            for _ in range(cfg.measured_weight - 1):
                vbg.integrate(blocks, measured, color, K, K, T, 1.0, depth_max, trunc_mult)
        n += 1
    if n == 0:
        raise ValueError("no frame has valid depth: nothing to fuse")
    seconds = {"integrate": time.perf_counter() - clock}
    clock = time.perf_counter()
    mesh = vbg.extract_triangle_mesh(weight_threshold=cfg.weight_threshold * cfg.measured_weight).to_legacy()
    mesh.compute_vertex_normals()

    def rgb(c: np.ndarray) -> np.ndarray:
        return (np.clip(c, 0, 1) * 255 + 0.5).astype(np.uint8) if len(c) else np.zeros((0, 3), np.uint8)

    return FusedMap(voxel_m, voxel_m * trunc_mult,
                    np.asarray(mesh.vertices, np.float32), np.asarray(mesh.triangles, np.int32),
                    rgb(np.asarray(mesh.vertex_colors)), np.asarray(mesh.vertex_normals, np.float32), n,
                    seconds | {"extract": time.perf_counter() - clock})


def blocks_touched(frames: list[FusionFrame], voxel_m: float, trunc_m: float, depth_max_m: float,
                   stride: int = 2) -> int:
    """About how many TSDF blocks (16³ voxels of ``voxel_m`` metres) the frames' depth touches: the
    blocks of every ``stride``-th pixel's 3D point and of the points ``trunc_m`` before and behind
    it along its ray (world frame; depths beyond ``depth_max_m`` are not fused): 0.9-1.25 x the
    blocks open3d allocates (a test room at 2 cm voxels, the demo drive at 1.26 cm)."""
    block = 16 * voxel_m
    keys = []
    for f in frames:
        o = stride // 2
        d = f.depth[o::stride, o::stride]
        ok = np.isfinite(d) & (d > 0) & (d <= depth_max_m)
        ray = pixel_rays(f.K, *f.depth.shape)[:, o::stride, o::stride][:, ok]
        pose = np.asarray(f.cam_from_world, np.float64)
        R, t = pose[:, :3], pose[:, 3:]
        step = trunc_m / np.linalg.norm(ray, axis=0)  # trunc_m along the ray, in depth units
        ijk = np.concatenate([np.floor((R.T @ (ray * (d[ok] + s * step) - t)).T / block).astype(np.int64)
                              for s in (-1.0, 0.0, 1.0)]) + (1 << 20)
        keys.append(np.unique((ijk[:, 0] << 42) | (ijk[:, 1] << 21) | ijk[:, 2]))
    return len(np.unique(np.concatenate(keys))) if keys else 0


def fuse_labels(positions: np.ndarray, frames: Iterable[FusionFrame], cfg: FusionConfig = FusionConfig()
                ) -> LabelFusion:
    """Majority label (weighted by confidence) of the frames that saw each position.

    Args:
        positions: (N, 3) world metres.
        frames: frames with ``labels`` (and optionally ``confidence``; 1 where None). Frames
            without labels still count as having seen a position.
    """
    n = len(positions)
    votes = np.zeros((n, len(Label)), np.float32)
    seen_rows: list[np.ndarray] = []
    seen_frames: list[np.ndarray] = []
    P = np.c_[positions.astype(np.float64), np.ones(n)]
    for f in frames:
        h, w = f.depth.shape
        cam = P @ _extrinsic(np.asarray(f.cam_from_world, np.float64))[:3].T
        rows = np.flatnonzero(cam[:, 2] > 1e-6)  # in front; then (elementwise: 3x faster) its pixel
        z = cam[rows, 2]
        x, y = cam[rows, 0] / z, cam[rows, 1] / z
        u = np.floor(x * f.K[0, 0] + y * f.K[0, 1] + f.K[0, 2]).astype(np.int64)
        v = np.floor(x * f.K[1, 0] + y * f.K[1, 1] + f.K[1, 2]).astype(np.int64)
        inside = (u >= 0) & (u < w) & (v >= 0) & (v < h)
        rows, z, u, v = rows[inside], z[inside], u[inside], v[inside]
        d = f.depth[v, u]
        with np.errstate(invalid="ignore"):
            ok = np.isfinite(d) & (np.abs(d - z) <= cfg.visibility_tol * z)
        rows, u, v = rows[ok], u[ok], v[ok]
        if not len(rows):
            continue
        seen_rows.append(rows)
        seen_frames.append(np.full(len(rows), f.idx, np.int32))
        if f.labels is not None:
            lab = f.labels[v, u]
            wgt = f.confidence[v, u] if f.confidence is not None else np.ones(len(rows))
            # A frame sees each position once: its (position, label) cells are distinct.
            votes.reshape(-1)[rows * len(Label) + lab.astype(np.int64)] += wgt.astype(np.float32)
    # Fold the perception labels into the map's four.
    folded = np.zeros((n, len(MAP_LABELS)), np.float32)
    for lab, target in _TO_MAP.items():
        folded[:, MAP_LABELS.index(target)] += votes[:, int(lab)]
    total = folded.sum(axis=1)
    win = np.argmax(folded, axis=1)
    labels = np.array([int(m) for m in MAP_LABELS], np.uint8)[win]
    labels[total == 0] = Label.OTHER
    confidence = np.where(total > 0, folded[np.arange(n), win] / np.maximum(total, 1e-12), 0).astype(np.float32)
    rows = np.concatenate(seen_rows) if seen_rows else np.zeros(0, np.int64)
    frm = np.concatenate(seen_frames) if seen_frames else np.zeros(0, np.int32)
    order = np.lexsort((frm, rows))
    ptr = np.zeros(n + 1, np.int64)
    ptr[1:] = np.bincount(rows, minlength=n)
    return LabelFusion(labels, confidence, np.cumsum(ptr), frm[order], folded)


@dataclass(frozen=True)
class StructureConfig:
    """Geometric label rules of :func:`refine_labels` (world Z up, floor at z = 0, metres)."""

    floor_band_m: float = 0.03  #: a floor point lies below this height (z = 0 is the floor) ...
    floor_below_m: float = 0.1  #: ... and above this depth below it
    floor_vote_band_m: float = 0.1  #: where perception's votes say floor, within this height of z = 0
    wall_normal_z: float = 0.3  #: wall candidates face sideways (|normal z| below this)
    wall_cell_m: float = 0.15  #: floor cells for the wall test
    wall_min_top_m: float = 2.0  #: a wall's cell has surface up to this height (objects end lower)
    ceiling_normal_z: float = -0.8  #: a ceiling faces down ...
    ceiling_min_z_m: float = 1.5  #: ... and lies above this
    ceiling_band_m: float = 0.15  #: surface this near below its cell's ceiling is not a wall's
    obstacle_max_z_m: float = 2.0  #: what stands on the floor below this is an obstacle
    #: A long vertical plane is a wall whatever height it was seen to (:mod:`perception.walls`;
    #: None: no plane rule): 1.5 m without a gap over 15 cm, within 3 cm of the plane (a fused
    #: surface is smooth), rising to 1.2 m (boxes and low cabinets do not).
    walls: WallConfig | None = WallConfig(tolerance_m=0.03, min_height_m=0.03, max_height_m=100.0, min_top_m=1.2,
                                          lines=24, hypotheses=1000)
    rule_confidence: float = 0.6  #: confidence of a label given by these rules alone
    #: The rules read each vertex's normal from the surface around it: a plane fitted to at most
    #: ``normal_neighbours`` points within ``normal_radius_m`` of the mesh thinned to
    #: ``normal_voxel_m`` voxels; not the mesh's own vertex normal, which follows stereo's bumps
    #: (on the demo's walls many vertices faced well up or down and failed the sideways test).
    #: None: the mesh's normals.
    normal_radius_m: float | None = 0.12
    normal_voxel_m: float = 0.04
    normal_neighbours: int = 30


def in_units(cfg, units_per_m: float):
    """A copy of a settings dataclass with its lengths (fields named ``*_m``, nested settings
    included) in map units, ``units_per_m`` of them to the metre (an unscaled map's)."""
    changes = {}
    for f in fields(cfg):
        v = getattr(cfg, f.name)
        if is_dataclass(v):
            changes[f.name] = in_units(v, units_per_m)
        elif f.name.endswith("_m") and isinstance(v, int | float):
            changes[f.name] = v * units_per_m
    return replace(cfg, **changes)


def refine_labels(positions: np.ndarray, normals: np.ndarray, fused: LabelFusion,
                  cfg: StructureConfig = StructureConfig()) -> LabelFusion:
    """The map's labels from perception's votes and the map's geometry.

    Perception labels floor and the obstacles in the driving path; it says nothing of walls,
    and a frame sees most objects only off its path. The aligned map knows more: the floor is
    z = 0 (what lies within ``floor_band_m`` above and ``floor_below_m`` below it, or is voted
    floor below ``floor_vote_band_m``); walls face sideways where the surface above the same
    floor cell reaches wall height (not counting what lies near that cell's ceiling), or lie on
    a long vertical plane (:func:`perception.walls.wall_points`: a low camera rarely sees a wall's top); the
    ceiling faces down from above; anything else standing below ``obstacle_max_z_m`` is an
    obstacle (a picture on a wall is part of the wall). Walls take precedence, then the floor,
    the ceiling, perception's obstacle votes, and what stands on the floor. Confidence: the final
    label's share of the frames' votes, at least ``rule_confidence`` where a rule gave the label.

    Args:
        positions: (N, 3), normals: (N, 3) world frame (the mesh's; smoothed here, see
            ``normal_radius_m``).
    """
    labels = fused.labels.copy()
    by_rule = np.zeros(len(labels), bool)
    if cfg.normal_radius_m is not None:
        normals = surface_normals(positions, normals, cfg.normal_voxel_m, cfg.normal_radius_m, cfg.normal_neighbours)
    nz = normals[:, 2]
    z = positions[:, 2]
    # Within the band of the floor plane (sideways-facing there only where it is a wall's foot),
    # or just below it (floor noise); farther below lie only phantoms (reflections in a glossy
    # floor seen by stereo), which stay "other".
    floor = (z <= cfg.floor_band_m) & (z >= -cfg.floor_below_m)
    ceiling = (nz <= cfg.ceiling_normal_z) & (z >= cfg.ceiling_min_z_m)
    # Walls: sideways-facing surface in a floor cell whose surface reaches wall height. Objects
    # end lower; a wall is seen to its top from farther back along the drive.
    side = (np.abs(nz) < cfg.wall_normal_z) & (z > cfg.floor_band_m) & ~ceiling
    cell = np.floor(positions[:, :2] / cfg.wall_cell_m).astype(np.int64)
    if len(cell):
        cell -= cell.min(axis=0)
    # One integer per cell, in (x, y) order: a row-wise unique's cells, 20x faster on 2 M points.
    _, col = np.unique(cell[:, 0] * (cell[:, 1].max(initial=0) + 1) + cell[:, 1], return_inverse=True)
    col = col.ravel()
    cells = col.max() + 1 if len(col) else 0
    # The ceiling of each cell (mean height of its down-facing surface): what lies near it is
    # ceiling, whatever its normal (a noisy ceiling has sideways-facing patches too), so it makes
    # no wall of the cell below (a desk in a hall had 7 % of its surface called wall so).
    ceil_sum, ceil_n = np.zeros(cells), np.zeros(cells)
    np.add.at(ceil_sum, col[ceiling], z[ceiling])
    np.add.at(ceil_n, col[ceiling], 1)
    ceil_z = np.where(ceil_n > 0, ceil_sum / np.maximum(ceil_n, 1), np.inf)
    below = ~ceiling & (z < ceil_z[col] - cfg.ceiling_band_m)
    top = np.full(cells, -np.inf)
    np.maximum.at(top, col[below], z[below])
    wall = side & (top[col] >= cfg.wall_min_top_m)
    if cfg.walls is not None:
        wall |= side & wall_points(np.where(side[:, None], positions, np.nan), cfg.walls, normals=normals)
    perceived_obstacle = labels == Label.OBSTACLE
    perceived_floor = (labels == Label.FLOOR) & (np.abs(z) <= cfg.floor_vote_band_m)  # noisy far floor
    labels[:] = Label.OTHER
    standing = (z > cfg.floor_band_m) & (z < cfg.obstacle_max_z_m) & ~ceiling
    for mask, lab in ((standing, Label.OBSTACLE), (perceived_obstacle, Label.OBSTACLE), (ceiling, Label.OTHER),
                      (perceived_floor, Label.FLOOR), (floor, Label.FLOOR), (wall, Label.WALL)):
        labels[mask] = lab  # later rules take precedence
        by_rule |= mask
    share = _vote_share(fused, labels)
    confidence = np.where(by_rule, np.maximum(share, cfg.rule_confidence), share).astype(np.float32)
    return LabelFusion(labels, confidence, fused.frame_ptr, fused.frame_idx, fused.votes)


def surface_normals(positions: np.ndarray, normals: np.ndarray, voxel: float, radius: float,
                    neighbours: int) -> np.ndarray:
    """(N, 3) unit normals of the surface around each of the (N, 3) ``positions``: the planes
    fitted to the points within ``radius`` (at most ``neighbours``) of the positions thinned to
    ``voxel`` cubes, each position taking its nearest thinned point's; turned to the side of the
    given (N, 3) ``normals`` (a plane has no side of its own; a ceiling faces down)."""
    if not len(positions):
        return normals
    import open3d as o3d
    from scipy.spatial import cKDTree

    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(positions, np.float64)))
    thin = cloud.voxel_down_sample(voxel)
    thin.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=radius, max_nn=neighbours))
    _, nearest = cKDTree(np.asarray(thin.points)).query(positions, workers=-1)
    fitted = np.asarray(thin.normals, np.float32)[nearest]
    fitted[np.einsum("ij,ij->i", fitted, np.asarray(normals, np.float32)) < 0] *= -1
    return fitted


def _vote_share(fused: LabelFusion, labels: np.ndarray) -> np.ndarray:
    total = fused.votes.sum(axis=1)
    lookup = np.zeros(len(Label), np.int64)
    for i, lab in enumerate(MAP_LABELS):
        lookup[int(lab)] = i
    col = lookup[labels]
    return np.where(total > 0, fused.votes[np.arange(len(labels)), col] / np.maximum(total, 1e-12), 0.0)
