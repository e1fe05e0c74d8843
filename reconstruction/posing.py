"""A drive's frames to metric, Z-up cameras and points: SfM, then alignment."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from reconstruction.align import (
    AlignConfig,
    Alignment,
    align,
    camera_centers,
    check_focal,
    transform_cameras,
    transform_points,
)
from reconstruction.focal import FocalConfig, FocalEstimate, edge_focal
from reconstruction.lens import Lens
from reconstruction.sfm import SfmConfig, SfmError, SparseModel, reregister, run_sfm
from reconstruction.vertical import FrameLines, frame_lines


@dataclass
class PosedDrive:
    """The SfM model and its alignment, with the registered cameras and the points in the world
    frame (metres when a scale source was found, Z up, floor at z = 0)."""

    model: SparseModel
    alignment: Alignment
    registered: list[int]  #: frame indices with a pose, in drive order
    cam_from_world: np.ndarray  #: (len(registered), 3, 4) world frame
    points: np.ndarray  #: (M, 3) world frame
    #: Frames SfM first posed off the path that a second registration posed on it.
    registered_again: list[int] = field(default_factory=list)


#: At most this many rounds of registering wrongly posed frames again (about 0.2 s each on the
#: demo drive); a round is kept when it poses more frames on the path than the model before.
REREGISTER_ROUNDS = 4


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
    lines = drive_lines(image_dir, names, model, alignment, progress)
    wrong, aligned = _wrong_registrations(model, timestamps, alignment, lines)
    flagged = set(wrong)  # every frame found off the path in a model kept
    for _ in range(REREGISTER_ROUNDS):
        if not wrong:
            break
        # Register them again against the rest of the drive; keep that when it poses more right.
        if progress:
            progress("registering again", 0, len(wrong))
        try:
            again = reregister(image_dir, work_dir, sfm, model, sorted(wrong))
        except SfmError:  # the rest of the drive alone poses too little: keep the model
            break
        still, again_aligned = _wrong_registrations(again, timestamps, alignment, lines)
        if len(again.cam_from_world) - len(still) > len(model.cam_from_world) - len(wrong):
            for i, why in wrong.items():
                if i not in again.cam_from_world:
                    again.unregistered[i] = f"its pose was off the drive's path ({why}); it did not register again"
            model, wrong, aligned = again, still, again_aligned
            flagged |= set(still)
        # else: registration at a turn is a matter of RANSAC's luck: another round may succeed
    for i, why in wrong.items():  # a wrong registration is worse than none: its depth would land elsewhere
        del model.cam_from_world[i]
        model.unregistered[i] = f"its pose is off the drive's path ({why})"
    order = sorted(model.cam_from_world)
    tested, a, cams = aligned
    if order != tested:  # frames the test aligned with were then found off the path
        a, cams = _aligned(model, order, timestamps, alignment, lines)
    if sfm.intrinsics is None and order:  # self-calibrated: the scene's edges check its focal length
        a = check_focal(a, model.camera_params[0], drive_focal(image_dir, names, order, alignment.focal), alignment)
    return PosedDrive(model, a, order, cams, transform_points(model.points, a.world_from_sfm),
                      sorted(flagged & set(order)))


def drive_lines(image_dir: Path, names: list[str], model: SparseModel, alignment: AlignConfig,
                progress: Callable[[str, int, int], None] | None = None) -> dict[int, FrameLines]:
    """Candidate plumb edges (:func:`reconstruction.vertical.frame_lines`) of up to
    ``alignment.vertical.max_frames`` registered frames spread evenly over the drive, by frame
    index; an unreadable image gives none."""
    pick = _evenly(sorted(model.cam_from_world), alignment.vertical.max_frames)
    lens = Lens(model.camera_model, model.camera_params, model.width, model.height)
    out = {}
    for k, i in enumerate(pick):
        if progress:
            progress("finding plumb edges", k, len(pick))
        grey = cv2.imread(str(image_dir / names[i]), cv2.IMREAD_GRAYSCALE)
        out[i] = FrameLines.empty() if grey is None else frame_lines(grey, lens, alignment.vertical)
    return out


def drive_focal(image_dir: Path, names: list[str], frames: list[int], cfg: FocalConfig) -> FocalEstimate:
    """The focal length (pixels) the edges of up to ``cfg.max_frames`` of ``frames`` (indices
    into ``names``, spread evenly over them) give (:func:`reconstruction.focal.edge_focal`); an
    unreadable image is left out."""
    greys = [cv2.imread(str(image_dir / names[i]), cv2.IMREAD_GRAYSCALE) for i in _evenly(frames, cfg.max_frames)]
    return edge_focal([g for g in greys if g is not None], cfg)


def _evenly(frames: list[int], n: int) -> list[int]:
    """Up to ``n`` of ``frames``, spread evenly over them (the first and the last included)."""
    if not frames:
        return []
    return [frames[k] for k in np.unique(np.linspace(0, len(frames) - 1, min(len(frames), n)).round().astype(int))]


def _aligned(model: SparseModel, order: list[int], timestamps: list[float | None] | None, alignment: AlignConfig,
             lines: dict[int, FrameLines]) -> tuple[Alignment, np.ndarray]:
    """The alignment of ``model``'s cameras ``order`` (timestamps used when each of them has
    one; ``lines``: frames' plumb edges, see :func:`drive_lines`) and their (len(order), 3, 4)
    world poses."""
    cams_sfm = np.stack([model.cam_from_world[i] for i in order])
    times = None
    if timestamps is not None and all(timestamps[i] is not None for i in order):
        times = np.array([timestamps[i] for i in order], float)
    a = align(cams_sfm, model.points, times, alignment, [lines.get(i, FrameLines.empty()) for i in order])
    return a, transform_cameras(cams_sfm, a.world_from_sfm)


def _wrong_registrations(model: SparseModel, timestamps: list[float | None] | None, alignment: AlignConfig,
                         lines: dict[int, FrameLines]) -> tuple[dict[int, str], tuple[list[int], Alignment, np.ndarray]]:
    """Frames of ``model`` whose pose is off the drive's path, with why: a jump off the path
    (:func:`off_path`), a run of frames a jump away from the rest (:func:`detached_runs`), and on
    a robot drive (scale from the camera height) a climb or drop no robot makes
    (:func:`steep_segments`, on the cameras left by the first two tests). Also the
    frames left by the first test with their alignment (:func:`_aligned`): the drive's, when
    the second finds none."""
    order = sorted(model.cam_from_world)
    centres = camera_centers(np.stack([model.cam_from_world[i] for i in order]))
    wrong = {i: f"{jump:.0f} steps from its neighbours" for i, jump in zip(order, off_path(centres, np.array(order)))
             if jump is not None}
    for i, why in zip(order, detached_runs(centres, np.array(order), viewing_depth(model))):
        if why is not None:
            wrong.setdefault(i, why)
    order = [i for i in order if i not in wrong]
    a, cams = _aligned(model, order, timestamps, alignment, lines)
    if a.scale_source == "camera_height":  # a robot's fixed mount: the camera cannot climb or drop steeply
        for i, why in zip(order, steep_segments(camera_centers(cams), alignment.camera_height_m)):
            if why is not None:
                wrong[i] = why
    return wrong, (order, a, cams)


def off_path(centres: np.ndarray, idx: np.ndarray, max_steps: float = 3.0) -> list[float | None]:
    """Cameras whose position jumps off the drive's path (a wrong registration).

    A robot moves smoothly: each camera lies near the median of its (up to) two neighbours on
    each side. One farther from it than ``max_steps`` times the drive's median step per frame
    (times the frames between, where frames are missing) is off the path. Units need not be
    metric.

    Args:
        centres: (N, 3) camera centres in drive order; idx: (N,) their frame indices.
    Returns:
        Per camera, None, or its distance from its neighbours' median in median steps.
    """
    n = len(centres)
    if n < 5:
        return [None] * n
    step = _median_step(centres, idx)
    if step <= 0:
        return [None] * n
    out: list[float | None] = []
    for k in range(n):
        nb = [j for j in range(max(0, k - 2), min(n, k + 3)) if j != k]
        if len(nb) < 2:
            out.append(None)
            continue
        gap = float(np.linalg.norm(centres[k] - np.median(centres[nb], axis=0)))
        frames = max(float(np.median(np.abs(idx[nb] - idx[k]))), 1.0)
        out.append(gap / step if gap > max_steps * step * frames else None)
    return out


def steep_segments(centres: np.ndarray, camera_height: float, max_grade: float = 0.35) -> list[str | None]:
    """Cameras of a robot drive (fixed camera height) cut off from the drive by a step no robot
    makes: a climb or drop steeper than ``max_grade`` (35 %: car-park ramps have 10-20 %) by
    more than a third of the camera height (:func:`_cut_off`: one bad camera between two good
    runs leaves both).

    Args:
        centres: (N, 3) camera centres in drive order, metres, Z up.
    Returns:
        Per camera, None, or why it is off the path.
    """
    def steep(a: int, b: int) -> str | None:
        rise = abs(float(centres[b, 2] - centres[a, 2]))
        run = float(np.linalg.norm(centres[b, :2] - centres[a, :2]))
        if rise > camera_height / 3 and rise > max_grade * run:
            return (f"{rise:.2f} m higher or lower than the drive's camera {abs(b - a)} frame(s) away: steeper "
                    f"than a robot drives")
        return None

    return _cut_off(len(centres), steep)


def _median_step(centres: np.ndarray, idx: np.ndarray) -> float:
    """The drive's median step between consecutive cameras (N, 3), per frame of ``idx`` between."""
    return float(np.median(np.linalg.norm(np.diff(centres, axis=0), axis=1) / np.maximum(np.diff(idx), 1)))


def detached_runs(centres: np.ndarray, idx: np.ndarray, depth: float | None = None, max_steps: float = 2.5,
                  min_depth_share: float = 0.2) -> list[str | None]:
    """Cameras cut off from the drive by a jump: a step between consecutive cameras longer than
    ``max_steps`` times the drive's median step per frame (times the frames between) and, given
    the drive's viewing ``depth`` (:func:`viewing_depth`), longer than ``min_depth_share`` of it.
    Several frames posed wrongly together (the last frames of a drive that ends in a turn: 0.9 m
    off and 23 degrees turned, each consistent with the other) escape :func:`off_path`, which
    compares a camera with its neighbours; here they are one run a jump away from the rest
    (:func:`_cut_off`). A wrong registration puts a camera somewhere else, a good share of the
    distance to what it sees away (that drive: 3 median steps, a third of it); a model bent by
    a poor self-calibration steps as far in median steps where a hand-held camera films at 30 Hz
    (the 7-Scenes kitchen), a hundredth of that distance: a map off by that much is better than
    none.

    Args:
        centres: (N, 3) camera centres in drive order (any units); idx: (N,) their frame indices;
        depth: the drive's viewing depth, in the units of ``centres`` (None: steps alone).
    Returns:
        Per camera, None, or why it is off the path.
    """
    n = len(centres)
    if n < 5:
        return [None] * n
    step = _median_step(centres, idx)
    least = min_depth_share * depth if depth is not None else 0.0

    def jump(a: int, b: int) -> str | None:
        frames = max(abs(int(idx[b]) - int(idx[a])), 1)
        length = float(np.linalg.norm(centres[b] - centres[a]))
        if step > 0 and length > max_steps * step * frames and length > least:
            far = f", {length / depth:.0%} of the distance to what it sees" if depth else ""
            return f"{length / step:.1f} steps from the drive's camera {frames} frame(s) away{far}"
        return None

    return _cut_off(n, jump)


def viewing_depth(model: SparseModel) -> float | None:
    """The drive's viewing depth: the median depth of its sparse points in the registered frames
    that see them (SfM units); None without such observations."""
    frames = np.array(sorted(model.cam_from_world))
    seen = np.isin(model.track_frame, frames)
    if not seen.any():
        return None
    cams = np.stack([model.cam_from_world[i] for i in frames])
    rows = np.searchsorted(frames, model.track_frame[seen])
    points = model.points[model.track_point[seen]]
    depth = np.einsum("nj,nj->n", cams[rows, 2, :3], points) + cams[rows, 2, 3]
    return float(np.median(depth))


def _cut_off(n: int, broken: Callable[[int, int], str | None]) -> list[str | None]:
    """Cameras 0..n-1 (drive order) cut off from the drive where ``broken(a, b)`` says why the
    step from camera a to camera b cannot be driven. The broken steps between consecutive cameras
    split the drive into runs; the longest is the drive, and walking out from it, a run whose
    nearest camera can be reached from the last camera kept is kept too (one bad camera between
    two good runs leaves both); the others are cut off, each with the reason."""
    out: list[str | None] = [None] * n
    if n < 3:
        return out
    cuts = [k for k in range(1, n) if broken(k - 1, k) is not None]
    if not cuts:
        return out
    runs = [(a, b) for a, b in zip([0, *cuts], [*cuts, n])]
    main = max(range(len(runs)), key=lambda r: runs[r][1] - runs[r][0])
    for direction in (-1, 1):
        last = runs[main][0] if direction < 0 else runs[main][1] - 1
        r = main + direction
        while 0 <= r < len(runs):
            a, b = runs[r]
            near = b - 1 if direction < 0 else a
            why = broken(last, near)
            if why is None:
                last = a if direction < 0 else b - 1
            else:
                for k in range(a, b):
                    out[k] = why
            r += direction
    return out
