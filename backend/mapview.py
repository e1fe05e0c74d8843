"""What the viewer shows of a version, read from the store: the fused map with the frames that
saw each vertex, the cameras, the sparse points, and per frame its perception results.

Everything is in the map's world frame (Z up, metres, floor at z = 0); cameras are given as
``world_from_cam`` (4, 4) with OpenCV camera axes (x right, y down, z forward).
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from backend.artifacts import checked
from backend.errors import MapreviewError
from backend.plyio import PlyMap, read_ply
from backend.workspace import Workspace, inside
from perception.obstacles import LinearBoundary
from reconstruction.align import Alignment
from reconstruction.sfm import camera_matrix

#: The obstacle modules, in the order the paper fuses them.
MODULES = ("gap", "dispersion", "depth")


@dataclass(eq=False)  # compared by identity: its arrays make field-wise equality ambiguous
class FrameInfo:
    """One frame of a version, as the inspector lists it."""

    idx: int
    image: Path  #: the ingested frame (absolute)
    width: int
    height: int
    registered: bool
    unregistered_reason: str | None = None
    world_from_cam: np.ndarray | None = None  #: (4, 4), OpenCV camera axes, metres
    K: np.ndarray | None = None  #: (3, 3) pixels, at the frame's size
    overlay: Path | None = None  #: perception's overlay image (absolute), None when not perceived
    verdicts: dict[str, bool | None] = field(default_factory=dict)  #: gap, dispersion, depth, fused

    @property
    def obstacle(self) -> bool:
        return bool(self.verdicts.get("fused"))

    @property
    def disagree(self) -> bool:
        """The three obstacle modules do not all say the same."""
        got = {self.verdicts.get(m) for m in MODULES if self.verdicts.get(m) is not None}
        return len(got) > 1


@dataclass
class MapView:
    """A version's map for the viewer. ``mesh`` is None before the fuse stage."""

    site: str
    version: str
    frames: list[FrameInfo]
    mesh: PlyMap | None
    seen_ptr: np.ndarray  #: (V + 1,) int64: vertex i was seen by seen_frames[ptr[i]:ptr[i+1]]
    seen_frames: np.ndarray  #: frame indices
    sparse_xyz: np.ndarray  #: (P, 3) float32, metres
    sparse_rgb: np.ndarray  #: (P, 3) uint8
    boundaries: dict[str, dict]  #: module -> {"weight", "bias", "rule", "source"}
    voxel_m: float | None  #: the fusion's voxel size; None before the fuse stage
    map_run: int | None  #: the fuse run that made the map
    #: Up, scale and their checks (None before the pose stage); not metric: SfM units, not metres.
    alignment: Alignment | None = None

    @property
    def metric(self) -> bool:
        return self.alignment is not None and self.alignment.metric

    def __post_init__(self) -> None:
        self._by_idx = {f.idx: f for f in self.frames}

    def frame(self, idx: int) -> FrameInfo:
        if idx not in self._by_idx:
            raise MapreviewError(f"{self.site}/{self.version} has no frame {idx}")
        return self._by_idx[idx]


def list_versions(workspace: Workspace) -> dict[str, list[str]]:
    """site -> its version names (in creation order), for versions that have frames."""
    store = workspace.store()
    with store.reader() as con:
        rows = con.execute("SELECT s.name, v.name FROM versions v JOIN sites s USING (site_id) "
                           "WHERE EXISTS (SELECT 1 FROM frames f WHERE f.version_id = v.version_id) "
                           "ORDER BY s.name, v.created_at, v.name").fetchall()
    out: dict[str, list[str]] = {}
    for site, version in rows:
        out.setdefault(site, []).append(version)
    return out


def _frame_infos(con, folder: Path, vid: int) -> list[FrameInfo]:
    """The version's frames with their poses, intrinsics, verdicts and overlays (drive order)."""
    frames = con.execute("SELECT idx, image_path, width, height, registered, unregistered_reason, cam_from_world, "
                         "camera_model, camera_params FROM frames WHERE version_id = ? ORDER BY idx",
                         [vid]).fetchall()
    det = con.execute("SELECT frame_idx, module, verdict, artifact FROM detections WHERE version_id = ?",
                      [vid]).fetchall()
    by_frame: dict[int, dict] = {}
    for idx, module, verdict, artifact in det:
        by_frame.setdefault(idx, {})[module] = (verdict, artifact)
    infos = []
    for idx, image, w, h, registered, reason, pose, model, params in frames:
        info = FrameInfo(idx, inside(folder, image), w, h, bool(registered), reason)
        if registered and pose is not None:
            T = np.eye(4)
            T[:3] = np.asarray(pose, float).reshape(3, 4)
            info.world_from_cam = np.linalg.inv(T)
            info.K = camera_matrix(model, params)
        d = by_frame.get(idx, {})
        info.verdicts = {m: d[m][0] for m in (*MODULES, "fused") if m in d}
        if d.get("fused", (None, None))[1]:
            info.overlay = inside(folder, d["fused"][1])
        infos.append(info)
    return infos


def load_frames(workspace: Workspace, site: str, version: str) -> list[FrameInfo]:
    """site/version's frames (as :func:`load_map_view` has them), without reading its map."""
    with workspace.store().version_reader(site, version) as (con, vid):
        return _frame_infos(con, workspace.version_dir(site, version), vid)


def load_map_view(workspace: Workspace, site: str, version: str) -> MapView:
    """Read site/version's map, frames, sparse points and perception verdicts."""
    store = workspace.store()
    folder = workspace.version_dir(site, version)
    with store.version_reader(site, version) as (con, vid):
        infos = _frame_infos(con, folder, vid)
        row = con.execute("SELECT mesh_path, seen_path, voxel_m, run_id FROM maps WHERE version_id = ?", [vid]).fetchone()
        sparse = con.execute("SELECT x, y, z, r, g, b FROM sparse_points WHERE version_id = ? ORDER BY point_id",
                             [vid]).fetchnumpy()
        perceive = store.last_run(con, site, version, "perceive")
        alignment = store.alignment(con, vid)
        files = checked(con, int(row[3]), folder, site, version, row[0], row[1]) if row is not None else None
    mesh, ptr, seen = None, np.zeros(1, np.int64), np.zeros(0, np.int32)
    if files is not None:
        mesh_file, seen_file = files
        mesh = read_ply(mesh_file)
        with np.load(seen_file) as z:
            ptr, seen = z["ptr"].astype(np.int64), z["frames"]
    obstacles = ((perceive or {}).get("config") or {}).get("perception", {}).get("obstacles", {})
    boundaries = {}
    for m in ("gap", "dispersion"):
        b = obstacles.get(m)
        if b:
            boundaries[m] = {**b, "rule": LinearBoundary(b["weight"], b["bias"]).rule}
    return MapView(site, version, infos, mesh, ptr, seen,
                   np.c_[sparse["x"], sparse["y"], sparse["z"]].astype(np.float32),
                   np.c_[sparse["r"], sparse["g"], sparse["b"]].astype(np.uint8),
                   boundaries, row[2] if row else None, row[3] if row else None, alignment)


def map_runs(workspace: Workspace) -> dict[tuple[str, str], int]:
    """(site, version) -> the run id of the fuse stage that made its map, for every version with one."""
    with workspace.store().reader() as con:
        rows = con.execute("SELECT s.name, v.name, m.run_id FROM maps m JOIN versions v USING (version_id) "
                           "JOIN sites s USING (site_id)").fetchall()
    return {(site, version): int(run) for site, version, run in rows}


def map_run(workspace: Workspace, site: str, version: str) -> int | None:
    """The run id of the fuse stage that made site/version's map (None: no map yet)."""
    with workspace.store().version_reader(site, version) as (con, vid):
        row = con.execute("SELECT run_id FROM maps WHERE version_id = ?", [vid]).fetchone()
    return None if row is None else int(row[0])


def frame_modules(workspace: Workspace, site: str, version: str, idx: int) -> dict[str, dict]:
    """Every module's stored result for one frame: module -> {"verdict", "feature", "values"}."""
    with workspace.store().version_reader(site, version) as (con, vid):
        rows = con.execute('SELECT module, verdict, feature, "values" FROM detections '
                           "WHERE version_id = ? AND frame_idx = ?", [vid, idx]).fetchall()
    return {m: {"verdict": v, "feature": f, "values": json.loads(x) if x else {}} for m, v, f, x in rows}
