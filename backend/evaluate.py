"""``mapreview eval KIND DATASET``: measure a stage on a dataset with ground truth.

Datasets are *sequence folders* (``../shared/data`` README; the demo drive is written in the
same form): ``frame-N.color.{jpg,png}``, ``frame-N.pose.txt`` (4x4 camera-to-world),
``camera-intrinsics.txt`` and optionally ``gravity-direction.txt`` (unit gravity in the
poses' world frame) and ``drive.json`` (the demo drive's settings: camera height, speed).
"""

from __future__ import annotations

import json
import re
import tempfile
import time
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from backend.errors import MapreviewError
from backend.pose import PoseConfig, read_intrinsics
from reconstruction.align import camera_centers
from reconstruction.pose_metrics import ate_rmse, relative_rotation_error_deg
from reconstruction.posing import pose_drive
from reconstruction.sfm import SfmError, configure_logging, with_intrinsics

_COLOR = re.compile(r"^(frame-\d+)\.color\.(jpg|jpeg|png)$", re.IGNORECASE)


@dataclass
class Sequence:
    """A posed sequence folder, after ``stride`` / ``limit``."""

    folder: Path
    names: list[str]  #: colour frame file names
    world_from_cam: np.ndarray  #: (N, 4, 4) ground truth
    intrinsics: tuple[float, float, float, float]
    gravity: np.ndarray | None  #: unit gravity in the ground-truth world frame
    drive: dict | None  #: drive.json of the demo drive, if any


def link_frames(seq: Sequence, work: Path) -> Path:
    """``work/images/`` with a symlink to each of the sequence's colour frames (after stride and
    limit): what SfM or ingest reads."""
    images = work / "images"
    images.mkdir(parents=True, exist_ok=True)
    for name in seq.names:
        link = images / name
        if not link.exists():
            link.symlink_to((seq.folder / name).resolve())
    return images


def read_sequence(folder: Path, stride: int = 1, limit: int | None = None) -> Sequence:
    """Read a sequence folder; clear errors for missing files or malformed poses."""
    if not folder.is_dir():
        raise MapreviewError(f"{folder}: not a folder")
    names = sorted(p.name for p in folder.iterdir() if _COLOR.match(p.name))
    if not names:
        raise MapreviewError(f"{folder}: no frame-N.color.jpg/png files (not a sequence folder)")
    names = names[::stride][:limit]
    poses = []
    for name in names:
        path = folder / f"{_COLOR.match(name).group(1)}.pose.txt"
        try:
            T = np.loadtxt(path)
        except (OSError, ValueError) as exc:
            raise MapreviewError(f"{path}: cannot read the 4x4 pose: {exc}") from None
        if T.shape != (4, 4) or not np.all(np.isfinite(T)):
            raise MapreviewError(f"{path}: expected a finite 4x4 camera-to-world matrix, got shape {T.shape}")
        poses.append(T)
    k_path = folder / "camera-intrinsics.txt"
    if not k_path.exists():
        raise MapreviewError(f"{k_path}: missing (3x3 K is needed)")
    g_path = folder / "gravity-direction.txt"
    gravity = np.loadtxt(g_path).reshape(3) if g_path.exists() else None
    drive_path = folder / "drive.json"
    drive = json.loads(drive_path.read_text()) if drive_path.exists() else None
    return Sequence(folder, names, np.stack(poses), read_intrinsics(k_path),
                    gravity / np.linalg.norm(gravity) if gravity is not None else None, drive)


def eval_poses(folder: Path, cfg: PoseConfig | None = None, *, stride: int = 1, limit: int | None = None,
               work_dir: Path | None = None, self_calibrate: bool = False) -> dict:
    """Pose a sequence with the pose stage's SfM and alignment and compare with its ground truth.

    The sequence's intrinsics are given to SfM unless ``cfg`` has its own or ``self_calibrate``
    (SfM estimates them, as for a camera of unknown intrinsics); the demo drive's camera height
    is used for scale (``drive.json``).

    Returns:
        The DESIGN.md keys ``frames``, ``registered_fraction``, ``ate_rmse_m`` (after Sim(3)),
        ``rre_deg``, ``gravity_error_deg`` (median over frames of the angle between the estimated
        and the true up direction in the camera's axes), ``scale_error``, ``seconds_per_frame``,
        and details.
    """
    cfg = cfg or PoseConfig()
    seq = read_sequence(folder, stride, limit)
    if cfg.sfm.intrinsics is None and not self_calibrate:
        cfg = replace(cfg, sfm=with_intrinsics(cfg.sfm, seq.intrinsics))
    if seq.drive is not None:
        cfg = replace(cfg, align=replace(cfg.align, camera_height_m=seq.drive["config"]["camera_height_m"]))
    with tempfile.TemporaryDirectory() as tmp:
        work = work_dir or Path(tmp)
        images = link_frames(seq, work)
        configure_logging(work / "pycolmap.log.")
        t0 = time.perf_counter()
        timestamps = None
        if seq.drive is not None:
            times = {f["color"]: f["timestamp"] for f in seq.drive["frames"]}
            timestamps = [times.get(name) for name in seq.names]
        try:
            posed = pose_drive(images, seq.names, work / "sfm", cfg.sfm, cfg.align, timestamps)
        except SfmError as exc:
            raise MapreviewError(f"{folder}: {exc}") from None
        seconds = time.perf_counter() - t0
    model, alignment, order, cams = posed.model, posed.alignment, posed.registered, posed.cam_from_world
    gt_world_from_cam = seq.world_from_cam[order]
    gt_cam_from_world = np.linalg.inv(gt_world_from_cam)
    ate, (s, _, _) = ate_rmse(camera_centers(cams), gt_world_from_cam[:, :3, 3])
    length = float(np.linalg.norm(np.diff(gt_world_from_cam[:, :3, 3], axis=0), axis=1).sum())
    gravity_error = per_frame = None
    if seq.gravity is not None:
        # Per frame, in the camera's own axes (the vertical vanishing direction): independent of
        # the Sim(3) fit, whose rotation a short camera path constrains only loosely.
        up_est = cams[:, :3, :3] @ np.array([0.0, 0.0, 1.0])
        up_gt = gt_cam_from_world[:, :3, :3] @ -seq.gravity
        per_frame = np.degrees(np.arccos(np.clip(np.sum(up_est * up_gt, axis=1), -1, 1)))
        gravity_error = float(np.median(per_frame))
    metric = alignment.scale_source != "none"
    return {
        "dataset": str(folder), "frames": len(seq.names), "registered": len(order),
        "registered_fraction": len(order) / len(seq.names), "ate_rmse_m": ate,
        "ate_fraction_of_length": ate / length if length > 0 else None, "trajectory_length_m": length,
        "rre_deg": relative_rotation_error_deg(cams, gt_cam_from_world),
        "gravity_error_deg": gravity_error,
        "gravity_error_max_deg": float(per_frame.max()) if per_frame is not None else None,
        "scale_error": abs(s - 1.0) if metric else None,
        "scale_source": alignment.scale_source, "scale_uncertainty": alignment.scale_uncertainty,
        "up_source": alignment.up_source, "other_models": model.other_models,
        "alignment": {k: v for k, v in alignment.to_dict().items() if k != "world_from_sfm"},
        "warnings": alignment.warnings(),
        "unregistered": {seq.names[i]: r for i, r in model.unregistered.items()},
        "seconds_per_frame": seconds / len(seq.names), "timings": model.timings, "pairs": model.pairs,
        "config": json.loads(json.dumps(cfg, default=lambda o: o.__dict__)),
    }


def format_poses(result: dict) -> str:
    """The figures of :func:`eval_poses` as a table."""
    def f(v, fmt):
        return "n/a" if v is None else format(v, fmt)

    rows = [
        ("frames", str(result["frames"])),
        ("registered", f"{result['registered']} ({result['registered_fraction']:.1%})"),
        ("ATE RMSE after Sim(3)", f"{result['ate_rmse_m'] * 100:.2f} cm "
                                  f"({f(result['ate_fraction_of_length'], '.2%')} of {result['trajectory_length_m']:.2f} m)"),
        ("relative rotation error", f"{result['rre_deg']:.3f} deg"),
        ("up error per frame", f(result["gravity_error_deg"], ".2f") + " deg median, "
                               + f(result["gravity_error_max_deg"], ".2f") + " deg max"),
        ("up from", result["up_source"] + "".join(
            f", {name} {f(result['alignment'][key], '.2f')} deg off" for name, key in
            (("plumb edges", "lines_up_deg"), ("cameras' up", "camera_up_deg")))),
        ("scale error", f(result["scale_error"], ".2%") + f" (scale from {result['scale_source']})"),
        ("seconds per frame", f"{result['seconds_per_frame']:.2f}"),
    ]
    rows += [("warning", w) for w in result["warnings"]]
    width = max(len(k) for k, _ in rows)
    return "\n".join(f"{k:<{width}}  {v}" for k, v in rows)
