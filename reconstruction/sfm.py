"""Structure from motion of a drive with pycolmap: SIFT, matching suited to a forward-moving
robot, incremental (or global) mapping, and a diagnosis of every frame that did not register.

Pairs are chosen for a drive, not for a photo collection: each frame is matched with its
``overlap`` successors (``match_sequential``), and *loop-closure* pairs are added between frames
far apart in time that look alike. Those are found without a pretrained vocabulary tree (none
can be downloaded here): a visual vocabulary is fitted on the drive's own SIFT descriptors
(k-means), frames become tf-idf histograms, and each frame's most similar distant frames are
matched and verified geometrically. Small drives are matched exhaustively.

A camera of unknown intrinsics is calibrated by the mapper's bundle adjustment, starting from
COLMAP's guess (focal length 1.2 × the image's longer side) and with the matches verified as an
uncalibrated camera's (fundamental matrices). Mapped once, the drive bends: on the demo drive
without its intrinsics the camera's height sagged from 0.30 to 0.27-0.28 m by the end and the
scale was 2 % off, though the focal length came out within 0.2 %. So the drive is mapped a
second time from the camera the first pass found, its matches verified again as a calibrated
camera's (essential matrices), the bundle adjustment still refining it: the heights stay within
5 mm of 0.30 m, as with a given K. (On 7-Scenes and SUN3D, hand-held, it changes nothing.) It
costs one more mapping, and is kept only when it poses as many frames: on a poor robot video the
first pass's calibration was wrong enough for the second to pose 13 frames of 49 against 27.

Outputs are in pycolmap's arbitrary SfM frame; :mod:`reconstruction.align` makes them metric
and Z up.
"""

from __future__ import annotations

import os
import shutil
import time
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Literal

import cv2
import numpy as np
import pycolmap

#: The environment variable that makes :attr:`SfmConfig.deterministic` the default.
DETERMINISTIC_ENV = "MAPREVIEW_DETERMINISTIC"


class SfmError(RuntimeError):
    """The drive could not be posed; the message says why and what to try."""


@dataclass(frozen=True)
class SfmConfig:
    """Settings of feature extraction, matching and mapping."""

    #: ``auto``: exhaustive matching below ``exhaustive_below`` frames, else sequential + loops.
    matcher: Literal["auto", "sequential", "exhaustive"] = "auto"
    exhaustive_below: int = 25
    #: Successors each frame is matched with (sequential matching).
    overlap: int = 10
    #: Loop-closure candidates per frame (0 disables), among frames at least ``overlap`` apart.
    loop_candidates: int = 3
    mapper: Literal["incremental", "global"] = "incremental"
    #: Smallest triangulation angle of the initial pair (COLMAP's default is 16 degrees). A slow
    #: drive has no pair that wide among its matched pairs; COLMAP then relaxes its constraints
    #: and picked a poor pair in 2 of 3 runs on 7-Scenes (ATE 7.5 and 10.7 cm instead of 2.3);
    #: at 8 degrees the first search succeeds (2.30 cm in 3 of 3 runs, 4 degrees likewise).
    init_min_tri_angle_deg: float = 8.0
    #: Global bundle adjustment leaves out the points that frames with many others already
    #: constrain (COLMAP's ``ba_global_ignore_redundant_points3D``; off in COLMAP): on a slow
    #: drive every point is seen by many frames, and global BA was most of the mapping time.
    ba_global_skip_redundant: bool = True
    #: Global BA runs when the model has grown by this ratio in frames or points since the last
    #: (COLMAP's ``ba_global_frames_ratio`` / ``points_ratio``, 1.1); local BA runs at every frame.
    ba_global_growth: float = 1.25
    #: COLMAP camera model shared by all frames of the drive.
    camera_model: str = "SIMPLE_RADIAL"
    #: Known pinhole intrinsics (fx, fy, cx, cy) in pixels; None: estimated (self-calibration).
    intrinsics: tuple[float, float, float, float] | None = None
    #: Refine the intrinsics in bundle adjustment; None: only when they were not given (on
    #: 7-Scenes, fixing the given K gives 2.3 cm ATE against 3.2 cm self-calibrated).
    refine_intrinsics: bool | None = None
    #: Self-calibrating (no ``intrinsics``), map a second time, from the camera the first pass
    #: found, its matches verified again as a calibrated camera's (module doc).
    map_again_calibrated: bool = True
    #: Images are downscaled for SIFT so that their longer side is at most this (pixels).
    max_image_size: int = 1600
    max_num_features: int = 8192
    #: Seed of the loop-closure vocabulary, and of pycolmap's RANSAC and mapper when ``deterministic``.
    seed: int = 0
    #: The same poses from the same frames on every run: pycolmap single-threaded and seeded with
    #: ``seed`` (extraction, matching, verification, mapping). Multi-threaded, its RANSAC and the
    #: order in which threads finish vary, and a frame at a turn may register on one run and not
    #: the next. Off by default: mapping is 2.8x slower on 7-Scenes. The default comes from the
    #: environment variable ``MAPREVIEW_DETERMINISTIC=1`` (the test suite sets it).
    deterministic: bool = field(default_factory=lambda: os.environ.get(DETERMINISTIC_ENV) == "1")


def with_intrinsics(cfg: SfmConfig, intrinsics: tuple[float, float, float, float]) -> SfmConfig:
    """``cfg`` for a camera of known intrinsics (fx, fy, cx, cy; pixels). Kept fixed (the default)
    they are a PINHOLE camera; refined (``refine_intrinsics``), the lens's radial distortion is
    refined with them: SIMPLE_RADIAL for square pixels, else OPENCV. (A camera whose K needs
    refining usually has a lens that is not pinhole either; 7-Scenes' colour camera converges to
    k = -0.04, a 2.8 % shift at the image corners.)"""
    fx, fy = intrinsics[:2]
    model = "PINHOLE" if not cfg.refine_intrinsics else "SIMPLE_RADIAL" if abs(fx - fy) <= 1e-3 * fx else "OPENCV"
    return replace(cfg, intrinsics=tuple(intrinsics), camera_model=model)


@dataclass
class SparseModel:
    """A posed drive in pycolmap's SfM frame (arbitrary scale and orientation).

    ``cam_from_world`` maps SfM-frame points to OpenCV camera coordinates. Point tracks are
    flat arrays: observation k says point ``track_point[k]`` was seen in frame
    ``track_frame[k]`` at pixel ``track_uv[k]`` (COLMAP convention, pixel centres at +0.5).
    """

    names: list[str]  #: every input frame, in drive order
    cam_from_world: dict[int, np.ndarray]  #: frame index -> (3, 4), registered frames only
    unregistered: dict[int, str]  #: frame index -> reason
    camera_model: str
    camera_params: list[float]
    width: int
    height: int
    points: np.ndarray  #: (N, 3) float64, SfM frame
    colors: np.ndarray  #: (N, 3) uint8 RGB
    point_error: np.ndarray  #: (N,) mean reprojection error in pixels
    track_point: np.ndarray  #: (M,) int64 row in ``points``
    track_frame: np.ndarray  #: (M,) int64 frame index
    track_uv: np.ndarray  #: (M, 2) float32 pixels
    frame_error: dict[int, float]  #: frame index -> mean reprojection error (px) of its points
    other_models: list[dict] = field(default_factory=list)  #: smaller models: frames, points
    timings: dict[str, float] = field(default_factory=dict)
    pairs: dict[str, int] = field(default_factory=dict)  #: pairs matched by kind
    folder: Path | None = None  #: where it is stored in COLMAP's format (what :func:`reregister` reads)
    database: Path | None = None  #: the database it was mapped from (:func:`reregister` reads it too)
    #: Self-calibrated: whether the second mapping, from the first one's calibration, was kept
    #: (False: it posed fewer frames); None: not tried (module doc).
    mapped_again: bool | None = None


def configure_logging(log_prefix: Path | None) -> None:
    """Send pycolmap's (glog) messages to files ``log_prefix`` + date-time + pid instead of the
    terminal (only a fatal one still reaches it: its ERROR lines, such as "Failed to create any
    sparse model", stay in the log, which the pose stage's own error names); None: drop them."""
    pycolmap.logging.alsologtostderr = False
    pycolmap.logging.logtostderr = False
    pycolmap.logging.stderrthreshold = 3
    if log_prefix is not None:
        log_prefix.parent.mkdir(parents=True, exist_ok=True)
    # The INFO file holds every level; no separate WARNING / ERROR files.
    pycolmap.logging.set_log_destination(pycolmap.logging.INFO, str(log_prefix) if log_prefix else "")
    pycolmap.logging.set_log_destination(pycolmap.logging.WARNING, "")
    pycolmap.logging.set_log_destination(pycolmap.logging.ERROR, "")


def _reader_options(cfg: SfmConfig) -> pycolmap.ImageReaderOptions:
    reader = pycolmap.ImageReaderOptions()
    reader.camera_model = cfg.camera_model
    if cfg.intrinsics is not None:
        fx, fy, cx, cy = cfg.intrinsics
        params = {
            "SIMPLE_PINHOLE": [fx, cx, cy], "PINHOLE": [fx, fy, cx, cy], "SIMPLE_RADIAL": [fx, cx, cy, 0.0],
            "RADIAL": [fx, cx, cy, 0.0, 0.0], "OPENCV": [fx, fy, cx, cy, 0.0, 0.0, 0.0, 0.0],
        }.get(cfg.camera_model)
        if params is None:
            raise ValueError(f"known intrinsics are supported for SIMPLE_PINHOLE, PINHOLE, SIMPLE_RADIAL, RADIAL "
                             f"and OPENCV, not {cfg.camera_model}")
        reader.camera_params = ",".join(f"{p:.6f}" for p in params)
    return reader


def _image_ids(db_path: Path) -> dict[str, int]:
    with pycolmap.Database.open(db_path) as db:
        return {im.name: im.image_id for im in db.read_all_images()}


def _loop_pairs(db_path: Path, names: list[str], cfg: SfmConfig) -> list[tuple[str, str]]:
    """Loop-closure candidates: tf-idf similarity over a vocabulary fitted on this drive."""
    from sklearn.cluster import MiniBatchKMeans

    ids = _image_ids(db_path)
    n = len(names)
    if cfg.loop_candidates <= 0 or n <= 2 * cfg.overlap:
        return []
    rng = np.random.default_rng(cfg.seed)
    with pycolmap.Database.open(db_path) as db:
        descriptors = [db.read_descriptors(ids[name]).data.astype(np.float32) for name in names]
    sample = np.concatenate([d[rng.choice(len(d), min(len(d), 200), replace=False)] for d in descriptors if len(d)])
    if len(sample) < 1000:
        return []
    # 256 words fit in ~1.5 s for 50 frames on 2 cores; enough to rank frames for verification.
    words = min(256, len(sample) // 20)
    kmeans = MiniBatchKMeans(words, random_state=cfg.seed, n_init=1, batch_size=2048, max_iter=20).fit(sample)
    hist = np.zeros((n, words), np.float32)
    for i, d in enumerate(descriptors):
        if len(d):
            np.add.at(hist[i], kmeans.predict(d), 1.0)
    idf = np.log(n / (1.0 + (hist > 0).sum(axis=0)))
    tfidf = hist * idf
    tfidf /= np.linalg.norm(tfidf, axis=1, keepdims=True) + 1e-9
    sim = tfidf @ tfidf.T
    pairs = set()
    for i in range(n):
        far = np.abs(np.arange(n) - i) > cfg.overlap
        candidates = np.flatnonzero(far)
        for j in candidates[np.argsort(-sim[i, candidates])[: cfg.loop_candidates]]:
            pairs.add((min(i, int(j)), max(i, int(j))))
    return [(names[i], names[j]) for i, j in sorted(pairs)]


def run_sfm(image_dir: Path, names: list[str], work_dir: Path, cfg: SfmConfig | None = None,
            progress: Callable[[str, int, int], None] | None = None) -> SparseModel:
    """Pose the frames ``names`` (files in ``image_dir``, in drive order).

    Work files (``database.db``, ``sparse/``) go to ``work_dir``; features and matches already
    in its database are reused when ``work_dir/config.txt`` shows the same settings.

    Args:
        progress: called as ``progress(step, done, total)`` while mapping (frames registered).
    Raises:
        SfmError: when almost nothing registers, with the reason and what to try.
    """
    cfg = cfg or SfmConfig()
    work_dir.mkdir(parents=True, exist_ok=True)
    stamp = work_dir / "config.txt"
    key = f"{cfg!r}\n{names!r}"
    if not stamp.exists() or stamp.read_text() != key:
        (work_dir / "database.db").unlink(missing_ok=True)
        stamp.unlink(missing_ok=True)
    db_path = work_dir / "database.db"
    timings: dict[str, float] = {}
    pairs: dict[str, int] = {}
    t0 = time.perf_counter()
    if not db_path.exists():
        extraction = pycolmap.FeatureExtractionOptions()
        extraction.max_image_size = cfg.max_image_size
        extraction.sift.max_num_features = cfg.max_num_features
        extraction.num_threads = _threads(cfg)
        if progress:
            progress("features", 0, len(names))
        pycolmap.extract_features(db_path, image_dir, image_names=names, camera_mode=pycolmap.CameraMode.SINGLE,
                                  reader_options=_reader_options(cfg), extraction_options=extraction,
                                  device=pycolmap.Device.cpu)
        timings["extract_s"] = time.perf_counter() - t0
        t1 = time.perf_counter()
        exhaustive = cfg.matcher == "exhaustive" or (cfg.matcher == "auto" and len(names) < cfg.exhaustive_below)
        if progress:
            progress("matching", 0, len(names))
        if exhaustive:
            pycolmap.match_exhaustive(db_path, matching_options=_matching_options(cfg),
                                      verification_options=_verification_options(cfg), device=pycolmap.Device.cpu)
            pairs["exhaustive"] = len(names) * (len(names) - 1) // 2
        else:
            seq = pycolmap.SequentialPairingOptions()
            seq.overlap = cfg.overlap
            seq.quadratic_overlap = True
            pycolmap.match_sequential(db_path, matching_options=_matching_options(cfg), pairing_options=seq,
                                      verification_options=_verification_options(cfg), device=pycolmap.Device.cpu)
            loops = _loop_pairs(db_path, names, cfg)
            if loops:
                pair_file = work_dir / "loop_pairs.txt"
                pair_file.write_text("".join(f"{a} {b}\n" for a, b in loops))
                imported = pycolmap.ImportedPairingOptions()
                imported.match_list_path = str(pair_file)
                pycolmap.match_image_pairs(db_path, matching_options=_matching_options(cfg), pairing_options=imported,
                                           verification_options=_verification_options(cfg),
                                           device=pycolmap.Device.cpu)
            pairs["loop_candidates"] = len(loops)
        timings["match_s"] = time.perf_counter() - t1
        stamp.write_text(key)
    t2 = time.perf_counter()
    models = _map(db_path, image_dir, work_dir / "sparse", cfg, names, progress)
    models = _complete(db_path, image_dir, work_dir / "sparse", models, len(names), cfg)
    timings["map_s"] = time.perf_counter() - t2
    mapped_again = None
    if models and cfg.intrinsics is None and cfg.map_again_calibrated and cfg.mapper == "incremental":
        t3 = time.perf_counter()
        if progress:
            progress("verifying the matches with that calibration", 0, len(names))
        calibrated = _with_prior_camera(db_path, work_dir / CALIBRATED_DATABASE, _largest(models), cfg)
        progress_again = (lambda step, done, total: progress(f"{step} again", done, total)) if progress else None
        again = _map(calibrated, image_dir, work_dir / "sparse-again", cfg, names, progress_again)
        again = _complete(calibrated, image_dir, work_dir / "sparse-again", again, len(names), cfg)
        # Poor footage can calibrate badly and mislead the second pass: it must pose as many frames.
        mapped_again = bool(again) and _largest(again).num_reg_images() >= _largest(models).num_reg_images()
        if mapped_again:
            models, db_path = again, calibrated
        timings["map_again_s"] = time.perf_counter() - t3
    model = _to_sparse_model(db_path, image_dir, names, models, work_dir / "model")
    model.timings, model.pairs, model.folder, model.database = timings, pairs, work_dir / "model", db_path
    model.mapped_again = mapped_again
    return model


def reregister(image_dir: Path, work_dir: Path, cfg: SfmConfig, model: SparseModel, frames: list[int]
               ) -> SparseModel:
    """Take ``frames`` (frame indices) out of ``model`` (a :func:`run_sfm` or :func:`reregister`
    result of ``work_dir``), and register them again against the rest of it.

    For frames the mapper posed wrongly: on a short, straight drive it sometimes starts from a
    pair of frames with little parallax at one end, and the first frames keep a pose off the
    drive even after bundle adjustment. Without them (and their points) the rest of the drive
    is right, and registered again against it they fit (the 14-frame test drive: 4 frames
    1.7 m up, all back on the path). They are the hard frames (a turn), so the relaxed pose
    thresholds of :func:`_relaxed_options` apply (with COLMAP's own, a 320x240 drive with its
    second half 0.41 m up got 1 of 25 frames back). Frames it cannot register again stay
    unregistered.

    Returns:
        The new model (written to ``work_dir/model-again-{a,b}``, never over ``model``'s own
        folder, so the caller may try again from ``model``); its timings add ``reregister_s``.
    Raises:
        SfmError: when the rest poses too little of the drive.
    """
    if model.folder is None:
        raise ValueError("reregister needs a model stored by run_sfm or reregister")
    rec = pycolmap.Reconstruction(model.folder)
    drop = {model.names[i] for i in frames}
    for im in list(rec.images.values()):
        if im.name in drop and im.has_pose:
            rec.deregister_frame(im.frame_id)
    start, out = work_dir / "reregister-start", work_dir / "reregister"
    for d in (start, out):
        shutil.rmtree(d, ignore_errors=True)
        d.mkdir()
    rec.write(start)
    opts = _relaxed_options(cfg)
    db_path = model.database or work_dir / "database.db"
    t0 = time.perf_counter()
    models = pycolmap.incremental_mapping(db_path, image_dir, out, opts, input_path=start) or {0: rec}
    best = _largest(models)
    folder = work_dir / ("model-again-b" if model.folder.name == "model-again-a" else "model-again-a")
    result = _to_sparse_model(db_path, image_dir, model.names, {0: best}, folder)
    spent = model.timings.get("reregister_s", 0.0) + time.perf_counter() - t0  # all rounds
    result.timings = {**model.timings, "reregister_s": spent}
    result.pairs, result.other_models, result.folder = model.pairs, model.other_models, folder
    result.database, result.mapped_again = db_path, model.mapped_again
    for i in result.unregistered.keys() & model.unregistered.keys():  # the first diagnosis knew the other models
        result.unregistered[i] = model.unregistered[i]
    return result


def _map(db_path: Path, image_dir: Path, out: Path, cfg: SfmConfig, names: list[str],
         progress: Callable[[str, int, int], None] | None) -> dict[int, pycolmap.Reconstruction]:
    shutil.rmtree(out, ignore_errors=True)
    out.mkdir(parents=True)
    if cfg.mapper == "global":
        opts = pycolmap.GlobalPipelineOptions()
        opts.num_threads, opts.random_seed = _threads(cfg), _seed(cfg)
        if progress:
            progress("mapping (global)", 0, len(names))
        return pycolmap.global_mapping(db_path, image_dir, out, opts)
    opts = _incremental_options(cfg)
    registered = [0]

    def next_image() -> None:
        registered[0] += 1
        if progress:
            progress("mapping", registered[0], len(names))

    return pycolmap.incremental_mapping(db_path, image_dir, out, opts, initial_image_pair_callback=next_image,
                                        next_image_callback=next_image)


def _incremental_options(cfg: SfmConfig) -> pycolmap.IncrementalPipelineOptions:
    """The incremental mapper's options for ``cfg`` (initial pair, intrinsics refinement)."""
    opts = pycolmap.IncrementalPipelineOptions()
    refine = cfg.intrinsics is None if cfg.refine_intrinsics is None else cfg.refine_intrinsics
    opts.mapper.init_min_tri_angle = cfg.init_min_tri_angle_deg
    opts.mapper.ba_global_ignore_redundant_points3D = cfg.ba_global_skip_redundant
    opts.ba_global_frames_ratio = opts.ba_global_points_ratio = cfg.ba_global_growth
    opts.ba_refine_focal_length = refine
    opts.ba_refine_extra_params = refine
    opts.num_threads, opts.random_seed = _threads(cfg), _seed(cfg)
    return opts


def _threads(cfg: SfmConfig) -> int:
    """pycolmap's thread count: 1 when deterministic, else all cores (-1)."""
    return 1 if cfg.deterministic else -1


def _seed(cfg: SfmConfig) -> int:
    """pycolmap's random seed: ``cfg.seed`` when deterministic, else -1 (a seed from the clock)."""
    return cfg.seed if cfg.deterministic else -1


def _matching_options(cfg: SfmConfig) -> pycolmap.FeatureMatchingOptions:
    opts = pycolmap.FeatureMatchingOptions()
    opts.num_threads = _threads(cfg)
    return opts


def _verification_options(cfg: SfmConfig) -> pycolmap.TwoViewGeometryOptions:
    opts = pycolmap.TwoViewGeometryOptions()
    opts.ransac.random_seed = _seed(cfg)
    return opts


def _relaxed_options(cfg: SfmConfig) -> pycolmap.IncrementalPipelineOptions:
    """The mapper's options for continuing one model with frames its strict test left out:
    poses accepted with 15 inliers at a 15 % ratio (COLMAP: 30 and 25 %)."""
    opts = _incremental_options(cfg)
    opts.multiple_models = False
    opts.mapper.abs_pose_min_num_inliers = 15
    opts.mapper.abs_pose_min_inlier_ratio = 0.15
    return opts


def _complete(db_path: Path, image_dir: Path, sparse: Path, models: dict[int, pycolmap.Reconstruction],
              n_frames: int, cfg: SfmConfig) -> dict[int, pycolmap.Reconstruction]:
    """Register what the mapper left out into its largest model (``models``, as written to the
    folder ``sparse`` by :func:`_map`), with relaxed pose thresholds.

    The mapper starts a new model when a frame fails its (strict) registration test, and the
    drive splits into parts that overlap but never join. Continuing from the largest model,
    accepting poses with 15 inliers at a 15 % ratio, joins them (the demo drive's v2 at
    320x240: 43 + 25 frames became 48 of 48 in 1 s). Kept only when it registers more.
    """
    if not models:
        return models
    best_key = max(models, key=lambda k: models[k].num_reg_images())
    if models[best_key].num_reg_images() == n_frames:
        return models
    opts = _relaxed_options(cfg)
    out = sparse.with_name(sparse.name + "-completed")
    shutil.rmtree(out, ignore_errors=True)
    out.mkdir()
    completed = pycolmap.incremental_mapping(db_path, image_dir, out, opts, input_path=sparse / str(best_key))
    if not completed:
        return models
    joined = _largest(completed)
    if joined.num_reg_images() <= models[best_key].num_reg_images():
        return models
    return {**models, best_key: joined}  # the joined model replaces the largest


#: The copy of the database that a self-calibrated drive is mapped again from (module doc).
CALIBRATED_DATABASE = "database-calibrated.db"


def _largest(models: dict[int, pycolmap.Reconstruction]) -> pycolmap.Reconstruction:
    """The model with the most registered frames."""
    return max(models.values(), key=lambda m: m.num_reg_images())


def _with_prior_camera(db_path: Path, out: Path, model: pycolmap.Reconstruction, cfg: SfmConfig) -> Path:
    """A copy of the database at ``out`` whose camera starts from ``model``'s (refined) one:
    its parameters become the prior the mapper initialises and refines from, and the matches
    are verified again with it (as calibrated pairs: essential rather than fundamental matrices)."""
    shutil.copyfile(db_path, out)
    (camera,) = model.cameras.values()  # one camera per drive (CameraMode.SINGLE)
    with pycolmap.Database.open(out) as db:
        prior = db.read_camera(camera.camera_id)
        prior.params = camera.params
        prior.has_prior_focal_length = True
        db.update_camera(prior)
        db.clear_two_view_geometries()
    verifier = pycolmap.GeometricVerifierOptions()
    verifier.num_threads = _threads(cfg)
    pycolmap.geometric_verification(out, verifier_options=verifier, two_view_geometry_options=_verification_options(cfg))
    return out


def _diagnose(db_path: Path, image_dir: Path, names: list[str], in_other: dict[str, int]) -> dict[str, str]:
    """Why each frame did not register: few features, too dark, no overlap, or a smaller model."""
    ids = _image_ids(db_path)
    out = {}
    with pycolmap.Database.open(db_path) as db:
        verified: dict[int, int] = {}
        for pair_id, geometry in zip(*db.read_two_view_geometries()):
            if len(geometry.inlier_matches) < 15:
                continue
            a, b = pycolmap.pair_id_to_image_pair(pair_id)
            verified[a] = verified.get(a, 0) + 1
            verified[b] = verified.get(b, 0) + 1
        for name in names:
            iid = ids.get(name)
            if iid is None:
                out[name] = "not read by pycolmap (unreadable image)"
                continue
            n_kp = db.num_keypoints_for_image(iid)
            if name in in_other:
                out[name] = f"registered only in a separate, smaller model of {in_other[name]} frames (the drive " \
                            f"broke into disconnected parts there)"
            elif n_kp < 100:
                grey = cv2.imread(str(image_dir / name), cv2.IMREAD_GRAYSCALE)
                dark = grey is not None and float(grey.mean()) < 35
                out[name] = f"too few features ({n_kp})" + (", image too dark" if dark else
                                                             ", image blurred or textureless")
            elif verified.get(iid, 0) == 0:
                out[name] = f"no verified overlap with any other frame ({n_kp} features)"
            else:
                out[name] = f"overlaps {verified[iid]} frames but its pose could not be estimated"
    return out


def _to_sparse_model(db_path: Path, image_dir: Path, names: list[str], models: dict[int, pycolmap.Reconstruction],
                     keep: Path) -> SparseModel:
    """The largest of ``models`` as a :class:`SparseModel` (also written to the folder ``keep``),
    the others counted; raises :class:`SfmError` when it poses too little of the drive."""
    index = {name: i for i, name in enumerate(names)}
    ranked = sorted(models.values(), key=lambda m: (m.num_reg_images(), m.num_points3D()), reverse=True)
    best = ranked[0] if ranked else None
    # Smaller models whose frames are all in the largest one add nothing (overlapping or joined).
    others = [m for m in ranked[1:] if any(not _has(best, im.name) for im in m.images.values())]
    in_other: dict[str, int] = {}
    for m in others:
        for im in m.images.values():
            if best is None or not _has(best, im.name):
                in_other.setdefault(im.name, m.num_reg_images())
    cam_from_world: dict[int, np.ndarray] = {}
    if best is not None:
        for im in best.images.values():
            if im.has_pose:
                cam_from_world[index[im.name]] = im.cam_from_world().matrix()
    missing = [n for n in names if index[n] not in cam_from_world]
    reasons = _diagnose(db_path, image_dir, missing, in_other) if missing else {}
    unregistered = {index[n]: reasons[n] for n in missing}
    registered_fraction = len(cam_from_world) / max(1, len(names))
    if best is None or len(cam_from_world) < 3 or registered_fraction < 0.3:
        raise SfmError(_failure_message(names, unregistered, len(cam_from_world)))
    shutil.rmtree(keep, ignore_errors=True)
    keep.mkdir(parents=True)
    best.write(keep)
    camera = next(iter(best.cameras.values()))
    pts, cols, errs, tp, tf, tuv = [], [], [], [], [], []
    frame_err: dict[int, list[float]] = {}
    name_of_image = {im.image_id: im.name for im in best.images.values()}
    keypoints = {im.image_id: np.array([p.xy for p in im.points2D]) for im in best.images.values()}
    for row, p in enumerate(best.points3D.values()):
        pts.append(p.xyz)
        cols.append(p.color)
        errs.append(p.error)
        for el in p.track.elements:
            fi = index[name_of_image[el.image_id]]
            tp.append(row)
            tf.append(fi)
            tuv.append(keypoints[el.image_id][el.point2D_idx])
            frame_err.setdefault(fi, []).append(p.error)
    return SparseModel(
        names=names, cam_from_world=cam_from_world, unregistered=unregistered, camera_model=camera.model.name,
        camera_params=[float(x) for x in camera.params], width=int(camera.width), height=int(camera.height),
        points=np.asarray(pts, np.float64).reshape(-1, 3), colors=np.asarray(cols, np.uint8).reshape(-1, 3),
        point_error=np.asarray(errs, np.float64), track_point=np.asarray(tp, np.int64),
        track_frame=np.asarray(tf, np.int64), track_uv=np.asarray(tuv, np.float32).reshape(-1, 2),
        frame_error={k: float(np.mean(v)) for k, v in frame_err.items()},
        other_models=[{"frames": m.num_reg_images(), "points": m.num_points3D()} for m in others])


def _has(model: pycolmap.Reconstruction, name: str) -> bool:
    im = model.find_image_with_name(name)
    return im is not None and im.has_pose


def _failure_message(names: list[str], unregistered: dict[int, str], n_registered: int) -> str:
    reasons = list(unregistered.values())
    few = sum("too few features" in r for r in reasons)
    dark = sum("too dark" in r for r in reasons)
    lonely = sum("no verified overlap" in r for r in reasons)
    split = sum("separate, smaller model" in r for r in reasons)
    why = []
    if dark:
        why.append(f"{dark} frames are too dark: record with more light or a longer exposure")
    if few - dark:
        why.append(f"{few - dark} frames have too few features (blur or plain surfaces): drive slower, "
                   f"avoid pointing at blank walls")
    if lonely:
        why.append(f"{lonely} frames share no verified overlap with any other: extract frames at a higher rate "
                   f"(`mapreview ingest --fps`), or turn more slowly")
    if split:
        why.append(f"{split} frames fell into separate smaller models: the drive has gaps; ingest at a higher rate")
    if not why:
        why.append("frames overlap but their poses could not be estimated: check that the frames are one drive in "
                   "order, from one camera")
    return f"only {n_registered} of {len(names)} frames could be posed. " + "; ".join(why)


def camera_matrix(model: str, params: list[float]) -> np.ndarray:
    """(3, 3) K of a COLMAP camera (distortion ignored). COLMAP's parameter order: fx, fy, cx,
    cy for the two-focal models, else f, cx, cy, ..."""
    two = model in ("PINHOLE", "OPENCV", "FULL_OPENCV", "OPENCV_FISHEYE")
    fx, fy = (params[0], params[1]) if two else (params[0], params[0])
    cx, cy = (params[2], params[3]) if two else (params[1], params[2])
    return np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])
