"""``mapreview eval fusion SEQUENCE_DIR``: the fused map against ground truth.

The sequence (``frame-N.color.*``, ``frame-N.depth.png`` in millimetres, ``frame-N.pose.txt``
camera-to-world, ``camera-intrinsics.txt``; the demo drive adds ``drive.json`` with its meshes
and ``frame-N.label.png``) runs through the whole pipeline in a scratch workspace: our poses,
our depth, our labels, no ground-truth depth. Our map is brought into the ground truth's frame
by the Sim(3) (Umeyama) of the cameras (their centres and points along their axes:
:func:`reconstruction.pose_metrics.camera_alignment`), then:

- ``accuracy_median_m``: median distance from our mesh vertices to the reference surface: the
  demo's exact meshes, else a mesh fused by our TSDF from the ground-truth depth and poses;
- ``completeness_5cm``: share of the ground-truth visible surface (every frame's ground-truth
  depth back-projected, thinned to 2 cm) within 5 cm of our mesh;
- ``accuracy_icp_median_m``, ``completeness_icp_5cm``: the same after the camera alignment is
  refined by ICP of our mesh onto the reference (with scale; ``icp_scale``, ``icp_rotation_deg``
  say how far it moved): what is left is the surfaces' own error, not the trajectory's drift;
- ``camera_rotation_error_deg``: median angle between our cameras' orientations, brought over by
  the camera alignment, and the true ones: the share of the map's error that its poses carry (a
  map turned by 3 degrees is 10 cm off at 2 m, whatever its depth);
- ``fusion_check_median_m``: the ground-truth depth through our fusion, against the exact
  meshes (demo) or the raw back-projected depth (checks the fusion alone);
- ``label_accuracy``: per map label, the share of our vertices whose nearest ground-truth visible
  point (within 5 cm) has that label and that we labelled so (null without label images);
- ``depth_maps``: the depth stage's maps themselves against the sequence's depth (sampled along
  each map's own pixel rays, nearest: its K is our camera's, which SfM may have calibrated or
  refined; both within the reference's depth limit), pixels kept by stereo and pixels
  hole filling gave apart (``kept``, ``filled``): ``coverage`` (share of the ground truth's valid
  pixels given a depth), ``abs_rel_median`` (median |ours - truth| / truth) and ``within_5cm``
  (ours in metres by the camera alignment's scale). A real sequence's depth camera is not the
  colour camera (7-Scenes': a few centimetres and a degree apart), which these figures include.
"""

from __future__ import annotations

import json
import tempfile
import time
from dataclasses import dataclass, replace
from pathlib import Path

import cv2
import numpy as np

from backend.depth import DepthConfig, read_depth_png, read_filled
from backend.errors import MapreviewError
from backend.evaluate import link_frames, read_sequence
from backend.fuse import FuseConfig
from backend.perceive import PerceiveConfig
from backend.plyio import read_ply
from backend.pose import PoseConfig
from backend.workspace import Workspace
from perception.labels import Label
from reconstruction.depth import pixel_rays, scale_intrinsics
from reconstruction.fusion import (
    _TO_MAP,
    MAP_LABELS,
    FusionConfig,
    FusionFrame,
    integrate,
    voxel_size,
)
from reconstruction.pose_metrics import camera_alignment, rotation_angle_deg
from reconstruction.sfm import with_intrinsics

SITE, VERSION = "eval", "sequence"
#: The ground-truth visible surface: what some frame sees within this depth (the fusion's default
#: cut-off, fixed so that fusion settings under test do not change the reference).
REFERENCE_DEPTH_MAX_M = FusionConfig().depth_max_m


def truth_frames(seq, size: tuple[int, int]) -> list[FusionFrame]:
    """The sequence's ground-truth frames (:func:`_gt_frames`) at ``size`` (W, H), with the
    sequence's K scaled to it (its principal point taken at the centre of its own image)."""
    fx, fy, cx, cy = seq.intrinsics
    K_full = np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1.0]])
    w0 = int(round(2 * cx)) or size[0]
    return _gt_frames(seq, seq.names, tuple(size), scale_intrinsics(K_full, size[0] / w0))


def camera_turns(cam_from_world: np.ndarray, gt_world_from_cam: np.ndarray, R: np.ndarray) -> np.ndarray:
    """(N, 3, 3) rotations true camera from ours, of our (N, 3, 4) cameras brought over by the
    alignment's rotation ``R`` (gt ~ s R ours + t) against the truth's (N, 4, 4)."""
    return np.transpose(gt_world_from_cam[:, :3, :3], (0, 2, 1)) @ R @ np.transpose(cam_from_world[:, :, :3], (0, 2, 1))


def _gt_frames(seq, names: list[str], size: tuple[int, int], K: np.ndarray) -> list[FusionFrame]:
    """Ground-truth depth (resized to ``size``), colour and labels of the sequence's frames."""
    out = []
    for i, name in enumerate(names):
        stem = name.split(".color.")[0]
        d = cv2.imread(str(seq.folder / f"{stem}.depth.png"), cv2.IMREAD_UNCHANGED)
        if d is None:
            raise MapreviewError(f"{seq.folder / (stem + '.depth.png')}: missing or unreadable ground-truth depth")
        depth = cv2.resize(d, size, interpolation=cv2.INTER_NEAREST).astype(np.float32) / 1000.0
        depth[depth <= 0] = np.nan
        rgb = cv2.cvtColor(cv2.resize(cv2.imread(str(seq.folder / name)), size, interpolation=cv2.INTER_AREA),
                           cv2.COLOR_BGR2RGB)
        lab_path = seq.folder / f"{stem}.label.png"
        lab = cv2.imread(str(lab_path), cv2.IMREAD_UNCHANGED) if lab_path.exists() else None
        lab = cv2.resize(lab, size, interpolation=cv2.INTER_NEAREST) if lab is not None else None
        out.append(FusionFrame(i, depth, rgb, K, np.linalg.inv(seq.world_from_cam[i])[:3], lab))
    return out


@dataclass(frozen=True)
class OurDepth:
    """One of the depth stage's maps, read back for :func:`_depth_error`."""

    depth: np.ndarray  #: (H, W) float32 map units along our camera's optical axis, NaN unknown
    filled: np.ndarray | None  #: (H, W) bool, the pixels hole filling gave; None: none recorded
    K: np.ndarray  #: (3, 3) our camera's intrinsics at the map's size (pixel centres at +0.5)


def truth_in_camera(truth: np.ndarray, K_truth: np.ndarray, K: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """The sequence's depth ``truth`` (h, w metres, NaN unknown; intrinsics ``K_truth``) along the
    rays of a camera of the same pose with intrinsics ``K`` and ``size`` (W, H): nearest sample,
    NaN where a ray leaves the truth's image. Depth along the optical axis is the same for both:
    only where each pixel looks differs (a self-calibrated or refined K is not the sequence's)."""
    w, h = size
    rays = pixel_rays(K, h, w)
    x = np.einsum("ij,jhw->ihw", K_truth, rays)
    u, v = np.floor(x[0] / x[2]).astype(np.int64), np.floor(x[1] / x[2]).astype(np.int64)
    inside = (u >= 0) & (u < truth.shape[1]) & (v >= 0) & (v < truth.shape[0])
    out = np.full((h, w), np.nan, np.float32)
    out[inside] = truth[v[inside], u[inside]]
    return out


def _depth_error(ours: dict[int, OurDepth], gt: list[FusionFrame], scale: float
                 ) -> dict[str, dict[str, float | None]]:
    """The ``depth_maps`` figures (module docstring) of our depth maps (frame index -> map)
    against the ground-truth frames (indexed alike), the truth seen through each map's own camera
    (:func:`truth_in_camera`); ``scale``: metres per map unit."""
    err, truth, n_valid = {"kept": [], "filled": []}, {"kept": [], "filled": []}, 0
    for idx, ourdepth in ours.items():
        depth, filled = ourdepth.depth, ourdepth.filled
        g = truth_in_camera(gt[idx].depth, gt[idx].K, ourdepth.K, depth.shape[::-1])
        valid = np.isfinite(g) & (g <= REFERENCE_DEPTH_MAX_M)
        n_valid += int(valid.sum())
        d = depth * scale
        has = valid & np.isfinite(d)
        fill = np.zeros_like(has) if filled is None else filled
        for kind, mask in (("kept", has & ~fill), ("filled", has & fill)):
            err[kind].append(np.abs(d[mask] - g[mask]))
            truth[kind].append(g[mask])
    out = {}
    for kind in err:
        e, t = np.concatenate(err[kind]), np.concatenate(truth[kind])
        out[kind] = {"coverage": len(e) / max(n_valid, 1),
                     "abs_rel_median": float(np.median(e / t)) if len(e) else None,
                     "within_5cm": float(np.mean(e < 0.05)) if len(e) else None}
    return out


def _backproject(frames: list[FusionFrame], depth_max: float) -> tuple[np.ndarray, np.ndarray | None]:
    """(N, 3) world points of every valid ground-truth pixel and (N,) their map labels."""
    pts, labs = [], []
    for f in frames:
        v, u = np.nonzero(np.isfinite(f.depth) & (f.depth <= depth_max))
        z = f.depth[v, u].astype(np.float64)
        cam = pixel_rays(f.K, *f.depth.shape)[:, v, u] * z
        pts.append((f.cam_from_world[:, :3].T @ (cam - f.cam_from_world[:, 3:4])).T)
        if f.labels is not None:
            labs.append(f.labels[v, u])
    labels = np.concatenate(labs) if len(labs) == len(frames) else None
    return np.vstack(pts), labels


def _thin(points: np.ndarray, labels: np.ndarray | None, cell: float) -> tuple[np.ndarray, np.ndarray | None]:
    """One point per ``cell``-sized voxel (uniform over the surface, not over pixels)."""
    _, first = np.unique(np.floor(points / cell).astype(np.int64), axis=0, return_index=True)
    return points[first], (labels[first] if labels is not None else None)


def _distances(points: np.ndarray, vertices: np.ndarray | None = None, faces: np.ndarray | None = None,
               meshes: list | None = None) -> np.ndarray:
    """Distance of each point to a triangle mesh (or to several open3d meshes)."""
    import open3d as o3d

    scene = o3d.t.geometry.RaycastingScene()
    if meshes is not None:
        for m in meshes:
            scene.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(m))
    else:
        scene.add_triangles(o3d.core.Tensor(vertices.astype(np.float32)), o3d.core.Tensor(faces.astype(np.uint32)))
    return scene.compute_distance(o3d.core.Tensor(points.astype(np.float32))).numpy()


def _icp_sim3(source: np.ndarray, target: np.ndarray) -> np.ndarray:
    """(4, 4) Sim(3) that moves the points ``source`` (N, 3) onto ``target`` (M, 3), metres:
    point-to-point ICP with scale on 2 cm voxels, from 20 to 5 cm of correspondence distance."""
    import open3d as o3d
    reg = o3d.pipelines.registration
    src = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(source)).voxel_down_sample(0.02)
    dst = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(target)).voxel_down_sample(0.02)
    T = np.eye(4)
    for dist in (0.2, 0.1, 0.05):
        T = reg.registration_icp(src, dst, dist, T, reg.TransformationEstimationPointToPoint(with_scaling=True),
                                 reg.ICPConvergenceCriteria(max_iteration=50)).transformation
    return T


def eval_fusion(folder: Path, *, stride: int = 1, limit: int | None = None, depth: DepthConfig = DepthConfig(),
                pose: PoseConfig | None = None, perceive: PerceiveConfig = PerceiveConfig(),
                fuse: FuseConfig = FuseConfig(), work_dir: Path | None = None, self_calibrate: bool = False) -> dict:
    """Run the pipeline on the sequence and measure its map (module docstring). Returns the
    DESIGN.md keys ``frames``, ``accuracy_median_m``, ``completeness_5cm``, ``label_accuracy``
    and details. ``fuse`` serves the fuse stage and the reference fused from the ground truth;
    with a ``work_dir`` kept from an earlier call only the stages whose settings changed run.
    SfM is given the sequence's intrinsics unless ``self_calibrate`` (it estimates them, as for
    a camera of unknown intrinsics) or ``pose.sfm`` has intrinsics of its own (``--intrinsics``);
    the reference is back-projected with the sequence's either way."""
    fusion = fuse.fusion
    pose = pose or PoseConfig()
    import open3d as o3d
    from scipy.spatial import cKDTree

    from backend.ingest import INGEST, IngestConfig
    from backend.pipeline import process
    from backend.stage import StageContext, run_stage

    seq = read_sequence(folder, stride, limit)
    height = seq.drive["config"]["camera_height_m"] if seq.drive else None
    keep = self_calibrate or pose.sfm.intrinsics is not None  # self-calibrated, or given (--intrinsics)
    pose = replace(pose, sfm=pose.sfm if keep else with_intrinsics(pose.sfm, seq.intrinsics),
                   align=replace(pose.align, camera_height_m=height))
    with tempfile.TemporaryDirectory() as tmp:
        work = Path(work_dir or tmp)
        images = link_frames(seq, work)
        ws = Workspace(work / "workspace")
        t0 = time.perf_counter()
        ctx = StageContext(ws, SITE, VERSION, "ingest", IngestConfig(source=str(images), fps=0.0))
        if not INGEST.is_done(ctx):
            run_stage(ctx, INGEST)
        process(ws, SITE, VERSION, configs={"pose": pose, "depth": depth, "perceive": perceive, "fuse": fuse})
        seconds = time.perf_counter() - t0
        store = ws.store()
        with store.reader() as con:
            vid = store.require_version(con, SITE, VERSION)
            mesh_path, summary = con.execute("SELECT mesh_path, summary FROM maps WHERE version_id = ?",
                                             [vid]).fetchone()
            frames = con.execute("SELECT idx, cam_from_world FROM frames WHERE version_id = ? AND registered "
                                 "ORDER BY idx", [vid]).fetchall()
            size = con.execute("SELECT width, height FROM depth_maps WHERE version_id = ? LIMIT 1", [vid]).fetchone()
            depth_rows = con.execute("SELECT frame_idx, depth_path, depth_unit, K FROM depth_maps WHERE version_id = ? "
                                     "ORDER BY frame_idx", [vid]).fetchall()
            runs = {r[0]: json.loads(r[1]) for r in con.execute(
                "SELECT stage, summary FROM runs WHERE site = ? AND version = ? AND status = 'done'",
                [SITE, VERSION]).fetchall()}
        ours = read_ply(ws.version_dir(SITE, VERSION) / mesh_path)
        folder = ws.version_dir(SITE, VERSION)
        depth_maps = {idx: OurDepth(read_depth_png(folder / path, unit), read_filled(folder / path),
                                    np.asarray(K, float).reshape(3, 3)) for idx, path, unit, K in depth_rows}
    summary = json.loads(summary)
    order = [f[0] for f in frames]
    cams = np.stack([np.asarray(f[1], float).reshape(3, 4) for f in frames])
    s, R, t = camera_alignment(cams, seq.world_from_cam[order])
    vertices = (s * ours.xyz.astype(np.float64) @ R.T + t)
    turned = camera_turns(cams, seq.world_from_cam[order], R)

    gt = truth_frames(seq, tuple(size))
    depth_figures = _depth_error(depth_maps, gt, s)
    raw, raw_labels = _backproject(gt, REFERENCE_DEPTH_MAX_M)
    visible, visible_labels = _thin(raw, raw_labels, 0.02)

    voxel = voxel_size(float(np.nanmedian(np.concatenate([f.depth.ravel() for f in gt]))), fusion)
    reference = integrate(gt, voxel, fusion)  # the ground-truth depth through our fusion
    if seq.drive and all("mesh" in o for o in seq.drive.get("objects", [])):
        meshes = [o3d.io.read_triangle_mesh(str(seq.folder / o["mesh"])) for o in seq.drive["objects"]]
        surface = {"meshes": meshes}  # what _distances measures against
        check = _distances(reference.vertices, **surface)
        reference_kind = "ground-truth meshes"
    else:
        surface = {"vertices": reference.vertices, "faces": reference.faces}
        check, _ = cKDTree(_thin(raw, None, voxel / 2)[0]).query(reference.vertices, distance_upper_bound=1.0)
        reference_kind = "ground-truth depth fused by our TSDF"
    acc = _distances(vertices, **surface)
    comp = _distances(visible, vertices, ours.faces)
    icp = _icp_sim3(vertices, reference.vertices)
    icp_scale = float(np.cbrt(np.linalg.det(icp[:3, :3])))
    refined = vertices @ icp[:3, :3].T + icp[:3, 3]
    acc_icp = _distances(refined, **surface)
    comp_icp = _distances(visible, refined, ours.faces)

    label_accuracy = completeness_by_label = None
    if visible_labels is not None:
        folded = np.array([int(_TO_MAP.get(Label(int(v)), Label.OTHER)) if v < len(Label) else 0
                           for v in range(256)], np.uint8)[visible_labels]
        completeness_by_label = {Label(int(v)).name.lower(): float(np.mean(comp[visible_labels == v] < 0.05))
                                 for v in np.unique(visible_labels) if v < len(Label)}
        dist, nearest = cKDTree(visible).query(vertices, distance_upper_bound=0.05)
        near = np.isfinite(dist)
        truth = folded[nearest[near]]
        ours_near = ours.labels[near]
        label_accuracy = {lab.name.lower(): (float(np.mean(ours_near[truth == lab] == lab))
                                             if np.any(truth == lab) else None) for lab in MAP_LABELS}
        label_accuracy["overall"] = float(np.mean(ours_near == truth))
    return {
        "dataset": str(folder), "frames": len(seq.names), "registered": len(order),
        "accuracy_median_m": float(np.median(acc)), "accuracy_p90_m": float(np.percentile(acc, 90)),
        "completeness_5cm": float(np.mean(comp < 0.05)), "completeness_2cm": float(np.mean(comp < 0.02)),
        "accuracy_icp_median_m": float(np.median(acc_icp)), "completeness_icp_5cm": float(np.mean(comp_icp < 0.05)),
        "icp_scale": icp_scale, "icp_rotation_deg": float(rotation_angle_deg(icp[:3, :3] / icp_scale)),
        "camera_rotation_error_deg": float(np.median(rotation_angle_deg(turned))),
        "completeness_5cm_by_label": completeness_by_label,
        "fusion_check_median_m": float(np.median(check[np.isfinite(check)])), "reference": reference_kind,
        "label_accuracy": label_accuracy, "sim3_scale": float(s), "depth_maps": depth_figures,
        "voxel_m": summary["voxel_m"], "voxel_gt_m": float(s) * summary["voxel_m"],  # map units; ground truth's metres
        "vertices": summary["vertices"], "depth_valid_fraction": runs["depth"]["valid_fraction"],
        "depth_ms_per_frame": 1000 * runs["depth"]["seconds_per_frame"],
        "integrate_ms_per_frame": summary["ms_per_frame_integrate"], "pipeline_seconds": seconds,
        "seconds_per_frame": seconds / len(seq.names),
    }


def format_fusion(r: dict) -> str:
    """The figures of :func:`eval_fusion` as a table."""
    lab = r["label_accuracy"]
    rows = [
        ("frames", f"{r['frames']} ({r['registered']} registered)"),
        ("accuracy (median, p90)", f"{r['accuracy_median_m'] * 100:.2f} cm, {r['accuracy_p90_m'] * 100:.2f} cm "
                                   f"to the {r['reference']}"),
        ("completeness", f"{r['completeness_5cm']:.1%} within 5 cm, {r['completeness_2cm']:.1%} within 2 cm"),
        ("after ICP refinement", (f"{r['accuracy_icp_median_m'] * 100:.2f} cm median, {r['completeness_icp_5cm']:.1%} "
                                  f"within 5 cm (moved {r['icp_rotation_deg']:.1f} deg, scale {r['icp_scale']:.3f})")),
        ("cameras after alignment", f"{r['camera_rotation_error_deg']:.2f} deg median from the true orientations"),
        ("fusion alone (GT depth)", f"{r['fusion_check_median_m'] * 100:.2f} cm median"),
        ("label accuracy", "n/a" if lab is None else ", ".join(
            f"{k} {v:.1%}" for k, v in lab.items() if v is not None)),
        ("depth", f"{r['depth_ms_per_frame']:.0f} ms/frame, {r['depth_valid_fraction']:.1%} of pixels"),
        *[(f"depth maps, {kind}", "none" if f["abs_rel_median"] is None else
           f"{f['coverage']:.1%} of the true depth's pixels, AbsRel {f['abs_rel_median']:.3f} median, "
           f"{f['within_5cm']:.1%} within 5 cm") for kind, f in r["depth_maps"].items()],
        ("integration", f"{r['integrate_ms_per_frame']:.0f} ms/frame (voxel {r['voxel_gt_m'] * 100:.2f} cm)"),
        ("pipeline", f"{r['seconds_per_frame']:.2f} s/frame end to end"),
    ]
    width = max(len(k) for k, _ in rows)
    return "\n".join(f"{k:<{width}}  {v}" for k, v in rows)
