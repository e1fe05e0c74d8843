"""A drive's frames to metric, Z-up cameras and points: SfM, then alignment."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from reconstruction.align import AlignConfig, Alignment, align, transform_cameras, transform_points
from reconstruction.sfm import SfmConfig, SparseModel, run_sfm


@dataclass
class PosedDrive:
    """The SfM model and its alignment, with the registered cameras and the points in the world
    frame (metres when a scale source was found, Z up, floor at z = 0)."""

    model: SparseModel
    alignment: Alignment
    registered: list[int]  #: frame indices with a pose, in drive order
    cam_from_world: np.ndarray  #: (len(registered), 3, 4) world frame
    points: np.ndarray  #: (M, 3) world frame


def pose_drive(image_dir: Path, names: list[str], work_dir: Path, sfm: SfmConfig, alignment: AlignConfig,
               timestamps: list[float | None] | None = None,
               progress: Callable[[str, int, int], None] | None = None) -> PosedDrive:
    """Pose the frames ``names`` of ``image_dir`` (drive order) and align them to the world.

    Args:
        timestamps: seconds per frame (for scale from speed); ignored when any is None.
    Raises:
        reconstruction.sfm.SfmError: when almost nothing registers.
    """
    model = run_sfm(image_dir, names, work_dir, sfm, progress)
    order = sorted(model.cam_from_world)
    cams_sfm = np.stack([model.cam_from_world[i] for i in order])
    times = None
    if timestamps is not None and all(timestamps[i] is not None for i in order):
        times = np.array([timestamps[i] for i in order], float)
    a = align(cams_sfm, model.points, times, alignment)
    return PosedDrive(model, a, order, transform_cameras(cams_sfm, a.world_from_sfm),
                      transform_points(model.points, a.world_from_sfm))
