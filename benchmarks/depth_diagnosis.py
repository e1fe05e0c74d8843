"""Where a real sequence's fused map goes wrong: the depth maps, or the cameras.

Runs ``mapreview eval fusion`` on SEQUENCE_DIR (the same function, with a kept work folder so
that a second call with other stereo or fusion settings reruns only depth and fuse) and prints
its figures with two diagnoses:

- ``depth``: our depth maps' stereo pixels (``kept``) against the sequence's depth, sampled
  along each map's own rays (:func:`backend.evaluate_fusion.truth_in_camera`), in metres by the
  camera alignment's scale: the median ratio ours / truth over all pixels (a ratio off 1 says
  the depths and the trajectory disagree in scale), the median |ratio - 1| after dividing each
  frame by its own median ratio (``abs_rel_frame_scaled``: the maps' own noise, whatever the
  alignment), and the share of pixels within 5 cm and within 2.5 % after that;
- ``cameras``: our cameras' orientations against the truth's after a Sim(3) of the camera centres
  alone and after the centres and axes (``eval fusion``'s alignment): the median angle per frame,
  the mean rotation between them (``constant_deg``: a whole-map turn, or a rotation between our
  camera and the one the true poses belong to) and the median left after taking it out.

    .venv/bin/python benchmarks/depth_diagnosis.py ../shared/data/7scenes-redkitchen --stride 2 \\
        --work /tmp/kd [--intrinsics 585,585,320,240] [--camera-model RADIAL] \\
        [--stereo '{"min_agree": 2}'] [--fusion '{"measured_weight": 2}']

``--camera-model`` refines the intrinsics with that COLMAP model, starting from the given K.
Prints one JSON object (``eval_fusion``'s keys, ``depth``, ``cameras``).
"""

from __future__ import annotations

import argparse
import json
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from backend.depth import DepthConfig, read_depth_png, read_filled  # noqa: E402
from backend.evaluate import read_sequence  # noqa: E402
from backend.evaluate_fusion import (  # noqa: E402
    REFERENCE_DEPTH_MAX_M,
    SITE,
    VERSION,
    camera_turns,
    eval_fusion,
    truth_frames,
    truth_in_camera,
)
from backend.fuse import FuseConfig  # noqa: E402
from backend.pose import PoseConfig  # noqa: E402
from backend.workspace import Workspace  # noqa: E402
from reconstruction.align import camera_centers  # noqa: E402
from reconstruction.depth import StereoConfig  # noqa: E402
from reconstruction.fusion import FusionConfig  # noqa: E402
from reconstruction.pose_metrics import camera_alignment, rotation_angle_deg, umeyama  # noqa: E402
from reconstruction.sfm import with_intrinsics  # noqa: E402


def depth_figures(ws: Workspace, seq, s: float) -> dict:
    """The ``depth`` diagnosis of the version's depth maps; ``s``: metres per map unit."""
    with ws.store().reader() as con:
        vid = ws.store().require_version(con, SITE, VERSION)
        rows = con.execute("SELECT frame_idx, depth_path, depth_unit, K, width, height FROM depth_maps "
                           "WHERE version_id = ? ORDER BY frame_idx", [vid]).fetchall()
    folder = ws.version_dir(SITE, VERSION)
    gt = truth_frames(seq, (rows[0][4], rows[0][5]))
    ratios, errors = [], []
    for idx, path, unit, K, w, h in rows:
        depth = read_depth_png(folder / path, unit) * s
        filled = read_filled(folder / path)
        truth = np.where(gt[idx].depth <= REFERENCE_DEPTH_MAX_M, gt[idx].depth, np.nan)
        truth = truth_in_camera(truth, gt[idx].K, np.asarray(K, float).reshape(3, 3), (w, h))
        keep = np.isfinite(depth) & np.isfinite(truth)
        if filled is not None:
            keep &= ~filled
        if keep.sum() >= 50:
            ratios.append(depth[keep] / truth[keep])
            errors.append(np.abs(depth[keep] - truth[keep]))
    r, e = np.concatenate(ratios), np.concatenate(errors)
    scaled = np.concatenate([np.abs(x / np.median(x) - 1) for x in ratios])
    return {"pixels": int(len(r)), "ratio_median": float(np.median(r)),
            "ratio_p5_p95": [float(v) for v in np.percentile(r, [5, 95])],
            "frame_ratio_p5_p95": [float(v) for v in np.percentile([np.median(x) for x in ratios], [5, 95])],
            "within_5cm": float(np.mean(e < 0.05)), "abs_rel_frame_scaled": float(np.median(scaled)),
            "within_2_5pct_frame_scaled": float(np.mean(scaled < 0.025))}


def camera_figures(cams: np.ndarray, truth: np.ndarray) -> dict:
    """The ``cameras`` diagnosis: (N, 3, 4) our cam_from_world against (N, 4, 4) true world_from_cam."""
    from scipy.spatial.transform import Rotation

    out = {}
    for name, (_, R, _) in (("centres", umeyama(camera_centers(cams), truth[:, :3, 3])),
                            ("centres_and_axes", camera_alignment(cams, truth))):
        offset = camera_turns(cams, truth, R)
        mean = Rotation.from_matrix(offset).mean()
        rest = mean.as_matrix().T @ offset
        out[name] = {"median_deg": float(np.median(rotation_angle_deg(offset))),
                     "constant_deg": float(np.degrees(mean.magnitude())),
                     "left_median_deg": float(np.median(rotation_angle_deg(rest)))}
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("sequence", type=Path)
    ap.add_argument("--work", type=Path, required=True, help="kept work folder (reused by a later call)")
    ap.add_argument("--stride", type=int, default=1)
    ap.add_argument("--intrinsics", help="FX,FY,CX,CY (default: the sequence's)")
    ap.add_argument("--camera-model", help="refine the intrinsics with this COLMAP model (e.g. RADIAL)")
    ap.add_argument("--stereo", default="{}", help="StereoConfig fields as JSON")
    ap.add_argument("--fusion", default="{}", help="FusionConfig fields as JSON")
    args = ap.parse_args()
    seq = read_sequence(args.sequence.resolve(), args.stride, None)
    pose = PoseConfig()
    K = tuple(float(v) for v in args.intrinsics.split(",")) if args.intrinsics else seq.intrinsics
    sfm = replace(pose.sfm, refine_intrinsics=True if args.camera_model else None)
    sfm = with_intrinsics(sfm, K)
    if args.camera_model:
        sfm = replace(sfm, camera_model=args.camera_model)
    args.work.mkdir(parents=True, exist_ok=True)
    result = eval_fusion(args.sequence.resolve(), stride=args.stride, pose=replace(pose, sfm=sfm),
                         depth=DepthConfig(stereo=StereoConfig(**json.loads(args.stereo))),
                         fuse=replace(FuseConfig(), fusion=FusionConfig(**json.loads(args.fusion))), work_dir=args.work)
    ws = Workspace(args.work / "workspace")
    with ws.store().reader() as con:
        vid = ws.store().require_version(con, SITE, VERSION)
        frames = con.execute("SELECT idx, cam_from_world FROM frames WHERE version_id = ? AND registered "
                             "ORDER BY idx", [vid]).fetchall()
    order = [f[0] for f in frames]
    cams = np.stack([np.asarray(f[1], float).reshape(3, 4) for f in frames])
    result |= {"depth": depth_figures(ws, seq, result["sim3_scale"]),
               "cameras": camera_figures(cams, seq.world_from_cam[order]),
               "settings": {"intrinsics": K, "camera_model": args.camera_model, "stereo": json.loads(args.stereo),
                            "fusion": json.loads(args.fusion)}}
    print(json.dumps(result, indent=1))


if __name__ == "__main__":
    main()
