"""The ``compare`` stage: register version B of a site into version A's world frame, find
what changed (visibility-aware), and store the comparison and its change objects.

Registration: ICP on floor and walls (:mod:`reconstruction.register`), refined by localising
B's frames in A's sparse model (:mod:`reconstruction.localise`, features from each version's
SfM database). Changes: :mod:`reconstruction.changes`; moves paired by the objects' images
(:mod:`reconstruction.appearance`).

Recorded as a run of B's stage ``compare`` whose config names the reference A. Writes
``B/compare-A-XXXXXXXX/states.npz`` (per analysed point of each map: position in A's frame,
label, state, distance to the other map) and one ``comparisons`` row with its
``change_objects``, in one transaction. A refused registration is stored too (status
``refused`` with its reason), so the viewer and ``eval`` can say why.
"""

from __future__ import annotations

import json
import time
from collections.abc import Iterator
from contextlib import ExitStack, contextmanager
from dataclasses import dataclass, field
from pathlib import Path

import duckdb
import numpy as np
import pycolmap
from scipy.spatial import cKDTree

from backend.artifacts import checked
from backend.depth import read_depth_png
from backend.errors import MapreviewError
from backend.plyio import PlyMap, read_ply
from backend.stage import Stage, StageContext, config_dict, run_folder
from backend.workspace import Workspace
from perception.labels import Label
from reconstruction.appearance import AppearanceConfig, SameObject
from reconstruction.changes import (
    Analysis,
    ChangeConfig,
    ChangeObject,
    DepthView,
    analyse,
    change_objects,
    downsample,
)
from reconstruction.localise import Drive, FrameFeatures, LocaliseConfig, localise
from reconstruction.register import RegisterConfig, Registration, assess, register
from reconstruction.sfm import camera_matrix

COMPARE_PREFIX = "compare-"
#: What the registration fits: the surfaces that rarely move.
STRUCTURE = (Label.FLOOR, Label.WALL)


@dataclass(frozen=True)
class CompareConfig:
    """Settings of the compare stage; ``reference`` is version A (the stage runs for B)."""

    reference: str = ""
    register: RegisterConfig = field(default_factory=RegisterConfig)
    #: Refine the ICP's registration by localising B's frames in A's sparse model (None: don't).
    localise: LocaliseConfig | None = field(default_factory=LocaliseConfig)
    changes: ChangeConfig = field(default_factory=ChangeConfig)
    #: Pair removed and added objects as moves by their images (None: by label, size and colour).
    appearance: AppearanceConfig | None = field(default_factory=AppearanceConfig)


@dataclass
class Comparison:
    """A stored comparison of site/B against site/A (everything in A's world frame)."""

    site: str
    version_a: str
    version_b: str
    status: str  #: "registered" or "refused"
    a_from_b: np.ndarray  #: (4, 4)
    registration: dict
    reason: str | None
    changes: list[ChangeObject]
    states_path: Path | None  #: absolute, None when refused
    summary: dict

    def states(self) -> dict[str, dict[str, np.ndarray]]:
        """``{"a": ..., "b": ...}``, each ``xyz`` (N, 3) A's frame, ``labels``, ``state``, ``distance_m``."""
        if self.states_path is None:
            raise MapreviewError(f"{self.site}: {self.version_b} was not registered to {self.version_a}: {self.reason}")
        with np.load(self.states_path) as z:
            return {s: {k: z[f"{s}_{k}"] for k in ("xyz", "labels", "state", "distance_m")} for s in ("a", "b")}


def _map_row(con: duckdb.DuckDBPyConnection, store, workspace: Workspace, site: str,
             version: str) -> tuple[int, int, Path]:
    """site/version's id, its map's run and its mesh file (checked: :func:`backend.artifacts.checked`)."""
    vid = store.require_version(con, site, version)
    row = con.execute("SELECT run_id, mesh_path FROM maps WHERE version_id = ?", [vid]).fetchone()
    if row is None:
        raise MapreviewError(f"{site}/{version} has no fused map yet; run `mapreview process {site} {version}` first")
    (mesh,) = checked(con, int(row[0]), workspace.version_dir(site, version), site, version, row[1])
    return vid, int(row[0]), mesh


def _views(workspace: Workspace, con: duckdb.DuckDBPyConnection, site: str, version: str, vid: int,
           world_from_own: np.ndarray) -> list[DepthView]:
    rows = con.execute("SELECT d.frame_idx, d.depth_path, d.depth_unit, d.K, f.cam_from_world FROM depth_maps d "
                       "JOIN frames f ON f.version_id = d.version_id AND f.idx = d.frame_idx "
                       "WHERE d.version_id = ? AND f.registered ORDER BY d.frame_idx", [vid]).fetchall()
    folder = workspace.version_dir(site, version)
    own_from_world = np.linalg.inv(world_from_own)
    views = []
    for idx, path, unit, K, pose in rows:
        T = np.eye(4)
        T[:3] = np.asarray(pose, float).reshape(3, 4)
        views.append(DepthView(int(idx), read_depth_png(folder / path, unit), np.asarray(K, float).reshape(3, 3),
                               T @ own_from_world))
    return views


@contextmanager
def open_drive(workspace: Workspace, site: str, version: str, vid: int | None = None) -> Iterator[Drive | None]:
    """The version's posed frames and their SIFT features (from its SfM database) for
    :func:`~reconstruction.localise.localise`; None when the database is gone or unreadable."""
    folder = workspace.version_dir(site, version)
    db_path = folder / "colmap" / "database.db"
    store = workspace.store()
    with store.reader() as con:
        vid = store.require_version(con, site, version) if vid is None else vid
        rows = con.execute("SELECT idx, image_path, cam_from_world, camera_model, camera_params FROM frames "
                           "WHERE version_id = ? AND registered ORDER BY idx", [vid]).fetchall()
        tracks = con.execute("SELECT t.frame_idx, t.u, t.v, p.x, p.y, p.z FROM point_tracks t JOIN sparse_points p "
                             "USING (version_id, point_id) WHERE t.version_id = ? ORDER BY t.frame_idx",
                             [vid]).fetchnumpy()
    if not db_path.exists() or not rows:
        yield None
        return
    poses, names = {}, {}
    for idx, image, pose, _model, _params in rows:
        T = np.eye(4)
        T[:3] = np.asarray(pose, float).reshape(3, 4)
        poses[int(idx)], names[int(idx)] = np.linalg.inv(T), Path(image).name
    K = camera_matrix(rows[0][3], rows[0][4])
    fi = tracks["frame_idx"]
    try:
        opened = pycolmap.Database.open(db_path)
    except Exception:  # noqa: BLE001 -- a damaged database: compare without features (the ICP's fit, moves by size)
        yield None
        return
    with opened as db:
        ids = {im.name: im.image_id for im in db.read_all_images()}

        def features(idx: int) -> FrameFeatures:
            iid = ids.get(names[idx])
            if iid is None:
                return FrameFeatures(np.zeros((0, 2)), np.zeros((0, 128), np.uint8), np.zeros((0, 3)))
            xy = np.asarray(db.read_keypoints(iid))[:, :2]
            desc = np.asarray(db.read_descriptors(iid).data)
            points = np.full((len(xy), 3), np.nan)
            lo, hi = np.searchsorted(fi, idx), np.searchsorted(fi, idx, side="right")
            if hi > lo and len(xy):
                d, k = cKDTree(xy).query(np.c_[tracks["u"][lo:hi], tracks["v"][lo:hi]])
                ok = d < 0.01  # a track's pixel is its keypoint's, exactly
                points[k[ok]] = np.c_[tracks["x"][lo:hi], tracks["y"][lo:hi], tracks["z"][lo:hi]][ok]
            return FrameFeatures(xy, desc, points)

        yield Drive(poses, K, features)


def _localised(drives: tuple[Drive | None, Drive | None], struct: tuple[np.ndarray, np.ndarray], reg: Registration,
               cfg: CompareConfig) -> tuple[Registration, dict]:
    """The ICP's registration ``reg`` refined by localising B's frames in A's model, when that
    localises enough frames and fits the structure as well (within 5 points of inlier share);
    when the ICP was refused, B's frames are localised without it (matched to the frames of A
    they share the most features with: drives whose surfaces overlap too little for the ICP
    still see the same things), and that registration is assessed alike."""
    a, b = drives
    if a is None or b is None:
        return reg, {"used": False, "reason": "no features: a version's colmap database is unreadable"}
    loc = localise(a, b, reg.a_from_b if reg.accepted else None, cfg.localise)
    if loc is None:
        return reg, {"used": False, "reason": "too few frames localised", "global": not reg.accepted}
    cand = assess(*struct, loc.a_from_b, "features", cfg.register)
    info = {"frames": loc.frames, "tried": loc.tried, "centre_rms_m": loc.centre_rms_m,
            "inlier_share": cand.inlier_share, "residual_m": cand.residual_m, "global": not reg.accepted}
    if cand.accepted and (not reg.accepted or cand.inlier_share >= reg.inlier_share - 0.05):
        return cand, {**info, "used": True, "icp": reg.to_dict()}
    return reg, {**info, "used": False, "reason": cand.reason or "fits the floor and walls worse than the ICP"}


def _analysis(map_a: PlyMap, map_b: PlyMap, views_a: list[DepthView], views_b: list[DepthView], a_from_b: np.ndarray,
              cfg: ChangeConfig) -> Analysis:
    """Both maps voxel-downsampled (B mapped into A's frame first) and analysed against the
    other drive's views."""
    ka = downsample(map_a.xyz, cfg.voxel_m)
    b_in_a = map_b.xyz @ a_from_b[:3, :3].T + a_from_b[:3, 3]
    kb = downsample(b_in_a, cfg.voxel_m)
    return analyse((map_a.xyz[ka], map_a.labels[ka], map_a.rgb[ka]), (b_in_a[kb], map_b.labels[kb], map_b.rgb[kb]),
                   views_a, views_b, cfg)


def load_views(workspace: Workspace, site: str, version_a: str, version_b: str, a_from_b: np.ndarray
               ) -> tuple[list[DepthView], list[DepthView]]:
    """Both versions' depth maps, posed in A's world frame (B's by ``a_from_b`` (4, 4))."""
    store = workspace.store()
    with store.reader() as con:
        vid_a = store.require_version(con, site, version_a)
        vid_b = store.require_version(con, site, version_b)
        return (_views(workspace, con, site, version_a, vid_a, np.eye(4)),
                _views(workspace, con, site, version_b, vid_b, a_from_b))


def load_analysis(workspace: Workspace, site: str, version_a: str, version_b: str, a_from_b: np.ndarray,
                  cfg: ChangeConfig = ChangeConfig()) -> Analysis:
    """The per-point analysis of site/B against site/A under a registration ``a_from_b`` (4, 4),
    as the compare stage makes it (for measuring change-object settings without re-running it)."""
    store = workspace.store()
    with store.reader() as con:
        _, _, mesh_a = _map_row(con, store, workspace, site, version_a)
        _, _, mesh_b = _map_row(con, store, workspace, site, version_b)
    views_a, views_b = load_views(workspace, site, version_a, version_b, a_from_b)
    return _analysis(read_ply(mesh_a), read_ply(mesh_b), views_a, views_b, a_from_b, cfg)


def is_done(ctx: StageContext) -> bool:
    store = ctx.store
    with store.reader() as con:
        last = store.last_run(con, ctx.site, ctx.version, "compare")
        fuses = [store.last_run(con, ctx.site, v, "fuse") for v in (ctx.config.reference, ctx.version)]
        if last is None or last["config"] != config_dict(ctx.config):
            return False
        if any(f is None or f["run_id"] > last["run_id"] for f in fuses):
            return False
        vid_a = store.version_id(con, ctx.site, ctx.config.reference)
        vid_b = store.version_id(con, ctx.site, ctx.version)
        return con.execute("SELECT 1 FROM comparisons WHERE version_a = ? AND version_b = ? AND run_id = ?",
                           [vid_a, vid_b, last["run_id"]]).fetchone() is not None


def run(ctx: StageContext) -> dict:
    cfg: CompareConfig = ctx.config
    site, name_a, name_b = ctx.site, cfg.reference, ctx.version
    if name_a == name_b:
        raise MapreviewError(f"{site}/{name_b}: a version cannot be compared with itself; name another version of {site}")
    store, ws = ctx.store, ctx.workspace
    t0 = time.perf_counter()
    with store.reader() as con:
        vid_a, _, mesh_a = _map_row(con, store, ws, site, name_a)
        vid_b, _, mesh_b = _map_row(con, store, ws, site, name_b)
        unscaled = [v for v, vid in ((name_a, vid_a), (name_b, vid_b)) if not store.is_metric(con, vid)]
    map_a, map_b = read_ply(mesh_a), read_ply(mesh_b)
    bar = ctx.progress(3, f"compare with {name_a}", unit="step")
    with ExitStack() as stack:
        stack.callback(bar.close)
        drives = (stack.enter_context(open_drive(ws, site, name_a, vid_a)),
                  stack.enter_context(open_drive(ws, site, name_b, vid_b)))
        bar.set_description(f"{site}/{name_b} compare: registering to {name_a}")
        struct = (map_a.xyz[np.isin(map_a.labels, STRUCTURE)], map_b.xyz[np.isin(map_b.labels, STRUCTURE)])
        reg = register(*struct, cfg.register) if not unscaled else Registration.refused(
            f"{' and '.join(unscaled)} {'is' if len(unscaled) == 1 else 'are'} unscaled (SfM units): changes are "
            f"measured in metres; process {'it' if len(unscaled) == 1 else 'them'} again with --camera-height, "
            f"--speed or --scale-factor")
        features = {"used": False, "reason": "not tried"}
        if cfg.localise is not None and not unscaled:
            reg, features = _localised(drives, struct, reg, cfg)
        bar.update()
        seconds = {"register": time.perf_counter() - t0}
        objects: list[ChangeObject] = []
        states = None
        if reg.accepted:
            bar.set_description(f"{site}/{name_b} compare: visibility")
            t1 = time.perf_counter()
            views_a, views_b = load_views(ws, site, name_a, name_b, reg.a_from_b)
            analysis = _analysis(map_a, map_b, views_a, views_b, reg.a_from_b, cfg.changes)
            bar.update()
            seconds["visibility"] = time.perf_counter() - t1
            bar.set_description(f"{site}/{name_b} compare: change objects")
            t2 = time.perf_counter()
            same = SameObject(*drives, views_a, views_b, cfg.appearance) \
                if cfg.appearance is not None and None not in drives else None
            objects = change_objects(analysis, cfg.changes, same)
            seconds["objects"] = time.perf_counter() - t2
            states = (analysis.a, analysis.b)
        bar.update()
    seconds["total"] = time.perf_counter() - t0
    kinds = {k: sum(o.kind == k for o in objects) for k in ("added", "removed", "moved")}
    summary = {"reference": name_a, "status": "registered" if reg.accepted else "refused", "reason": reg.reason,
               "registration": reg.to_dict(), "features": features, "changes": kinds, "seconds": seconds}
    if states is not None:
        summary["unobserved_share"] = {s: float((st.state == 2).mean()) for s, st in zip("ab", states)}
    if not reg.accepted:
        ctx.note(f"{name_b} not registered to {name_a}: {reg.reason}")
    with run_folder(ctx.version_dir, f"{COMPARE_PREFIX}{name_a}-",
                    stale=lambda p: p.name.startswith(f"{COMPARE_PREFIX}{name_a}-")) as out:
        states_rel = None
        if states is not None:
            np.savez_compressed(out / "states.npz", **{f"{s}_{k}": getattr(st, k) for s, st in zip("ab", states)
                                                       for k in ("xyz", "labels", "state", "distance_m")})
            states_rel = f"{out.name}/states.npz"

        def write(con: duckdb.DuckDBPyConnection, run_id: int) -> None:
            con.execute("DELETE FROM comparisons WHERE version_a = ? AND version_b = ?", [vid_a, vid_b])
            con.execute("DELETE FROM change_objects WHERE version_a = ? AND version_b = ?", [vid_a, vid_b])
            con.execute("INSERT INTO comparisons VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?)",
                        [vid_a, vid_b, run_id, summary["status"], reg.a_from_b.ravel().tolist(), reg.inlier_share,
                         reg.residual_m if np.isfinite(reg.residual_m) else None, reg.reason, states_rel,
                         json.dumps(reg.to_dict()), json.dumps(summary)])
            for k, o in enumerate(objects, start=1):
                con.execute("INSERT INTO change_objects VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?)",
                            [vid_a, vid_b, k, o.kind, o.label, o.box_min.tolist(), o.box_max.tolist(),
                             None if o.from_min is None else o.from_min.tolist(),
                             None if o.from_max is None else o.from_max.tolist(), o.distance_m, o.volume_m3,
                             o.points, o.frames_a, o.frames_b, json.dumps(o.outline.tolist())])

        ctx.commit(write, summary, files=out)
    return summary


COMPARE = Stage("compare", CompareConfig, run, is_done)


def previous_version(workspace: Workspace, site: str, version: str) -> str | None:
    """The newest version of ``site`` created before ``version`` that has a fused map, or None."""
    with workspace.store().version_reader(site, version) as (con, vid):
        row = con.execute(
            "SELECT v.name FROM versions v JOIN versions me ON me.site_id = v.site_id AND me.version_id = ? "
            "JOIN maps m ON m.version_id = v.version_id WHERE v.version_id <> me.version_id AND "
            "(v.created_at, v.version_id) < (me.created_at, me.version_id) ORDER BY v.created_at DESC, v.version_id DESC "
            "LIMIT 1", [vid]).fetchone()
    return None if row is None else row[0]


def compare_versions(workspace: Workspace, site: str, version_a: str, version_b: str, *, force: bool = False,
                     config: CompareConfig | None = None) -> dict | None:
    """Run the compare stage for site/B against site/A (skipped when current; None then).

    Raises:
        MapreviewError: a version is missing or not fused, A is B, or the stage failed.
    """
    from dataclasses import replace

    from backend.stage import run_stage
    from backend.workspace import check_name

    check_name("site", site)
    if version_a == version_b:
        raise MapreviewError(f"{site}/{version_b}: a version cannot be compared with itself; name two versions")
    store = workspace.store()
    with store.reader() as con:
        for v in (version_a, version_b):  # both exist, then both are fused
            store.require_version(con, site, v)
        for v in (version_a, version_b):
            _map_row(con, store, workspace, site, v)
    cfg = replace(config or CompareConfig(), reference=version_a)
    return run_stage(StageContext(workspace, site, version_b, "compare", cfg, force=force), COMPARE)


def load_comparison(workspace: Workspace, site: str, version_a: str, version_b: str) -> Comparison | None:
    """The stored comparison of site/B against site/A, or None when they were not compared."""
    store = workspace.store()
    with store.reader() as con:
        vid_a = store.require_version(con, site, version_a)
        vid_b = store.require_version(con, site, version_b)
        row = con.execute("SELECT status, a_from_b, registration, reason, states_path, summary FROM comparisons "
                          "WHERE version_a = ? AND version_b = ?", [vid_a, vid_b]).fetchone()
        if row is None:
            return None
        objs = con.execute("SELECT kind, label, box_min, box_max, volume_m3, points, frames_a, frames_b, from_min, "
                           "from_max, distance_m, outline FROM change_objects WHERE version_a = ? AND version_b = ? "
                           "ORDER BY change_id", [vid_a, vid_b]).fetchall()
    changes = [ChangeObject(k, lab, np.asarray(lo), np.asarray(hi), vol, n, list(fa), list(fb),
                            None if f0 is None else np.asarray(f0), None if f1 is None else np.asarray(f1), d,
                            np.asarray(json.loads(out), float).reshape(-1, 2))
               for k, lab, lo, hi, vol, n, fa, fb, f0, f1, d, out in objs]
    status, T, reg, reason, states, summary = row
    path = workspace.version_dir(site, version_b) / states if states else None
    return Comparison(site, version_a, version_b, status, np.asarray(T, float).reshape(4, 4), json.loads(reg), reason,
                      changes, path, json.loads(summary))


def format_comparison(c: Comparison) -> str:
    """A readable report of a comparison: the registration, then one line per change object."""
    reg = c.registration
    lines = [f"{c.site}: {c.version_b} against {c.version_a}: {c.status}"
             + (f" ({c.reason})" if c.reason else ""),
             f"  registration: {reg['inlier_share']:.0%} of the floor and walls within "
             f"{RegisterConfig().inlier_distance_m * 100:.0f} cm, residual {reg['residual_m'] * 100:.1f} cm, "
             f"yaw {reg['yaw_deg']:.2f} deg, tilt {reg['tilt_deg']:.2f} deg, shift {reg['translation_m']:.3f} m "
             f"(from {reg['start']})"]
    if c.status == "registered":
        lines.append(f"  {len(c.changes)} change objects; {c.summary['seconds']['total']:.1f} s")
        lines.append(f"  {'#':>3}  {'change':<8} {'label':<9} {'centre x, y (m)':>16} {'size (m)':>17} {'m3':>6}  "
                     f"{'moved':>6}  frames A / B")
        for k, o in enumerate(c.changes, start=1):
            cx, cy = o.centre[:2]
            sx, sy, sz = o.size
            moved = f"{o.distance_m:5.2f}m" if o.distance_m is not None else ""
            lines.append(f"  {k:>3}  {o.kind:<8} {o.label:<9} {cx:7.2f}, {cy:7.2f} {sx:5.2f}x{sy:4.2f}x{sz:4.2f} "
                         f"{o.volume_m3:6.3f}  {moved:>6}  {o.frames_a[:1]} / {o.frames_b[:1]}")
    return "\n".join(lines)
