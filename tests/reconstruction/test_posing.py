"""The pose stage's SfM on a short straight drive: wrong registrations are registered again."""

from __future__ import annotations

import shutil

import numpy as np

from reconstruction import posing, sfm
from reconstruction.align import AlignConfig, camera_centers
from reconstruction.pose_metrics import ate_rmse
from reconstruction.sfm import SfmConfig, SparseModel, run_sfm


def _lifted_drive(small_drive, tmp_path, monkeypatch) -> tuple:
    """A 14-frame straight drive whose SfM leaves frames 0-2 1.7 m up (``posing.run_sfm``
    patched): SfM sometimes starts such a drive from two of its first frames and leaves frames
    0-3 1.7 m up for good; this stands that in, in SfM units (the drive's step is 0.295 m).
    Returns the image folder, the names and the SfM settings."""
    src = tmp_path / "drive"
    src.mkdir()
    names = [f"frame-{i:06d}.color.png" for i in range(14)]
    for n in names:
        shutil.copy(small_drive / "v1" / n, src / n)
    K = np.loadtxt(small_drive / "v1" / "camera-intrinsics.txt")
    cfg = SfmConfig(intrinsics=(K[0, 0], K[1, 1], K[0, 2], K[1, 2]), camera_model="PINHOLE")

    def lifted(image_dir, names, work_dir, sfm, progress=None) -> SparseModel:
        model = run_sfm(image_dir, names, work_dir, sfm, progress)
        centres = camera_centers(np.stack([model.cam_from_world[i] for i in sorted(model.cam_from_world)]))
        step = float(np.median(np.linalg.norm(np.diff(centres, axis=0), axis=1)))
        up = -model.cam_from_world[5][1, :3]  # the camera's -y axis, near the world's up
        for i in range(3):
            R, t = model.cam_from_world[i][:, :3], model.cam_from_world[i][:, 3]
            model.cam_from_world[i] = np.c_[R, t - R @ (up * step * 1.7 / 0.295)]  # centre moved by +up
        return model

    monkeypatch.setattr(posing, "run_sfm", lifted)
    return src, names, cfg


def test_frames_posed_off_the_path_are_registered_again(small_drive, tmp_path, monkeypatch):
    src, names, cfg = _lifted_drive(small_drive, tmp_path, monkeypatch)
    steps: list[str] = []
    posed = posing.pose_drive(src, names, tmp_path / "sfm", cfg, AlignConfig(),
                              progress=lambda step, done, total: steps.append(step))
    assert "registering again" in steps
    assert posed.registered == list(range(14)) and not posed.model.unregistered
    assert {0, 1, 2} <= set(posed.registered_again)
    centres = camera_centers(posed.cam_from_world)
    truth = np.array([np.loadtxt(small_drive / "v1" / f"frame-{i:06d}.pose.txt")[:3, 3] for i in range(14)])
    assert np.abs(centres[:, 2] - 0.3).max() < 0.03  # back at the robot's camera height
    steps_m = np.linalg.norm(np.diff(centres, axis=0), axis=1)
    assert np.abs(steps_m - np.linalg.norm(np.diff(truth, axis=0), axis=1)).max() < 0.03
    assert "reregister_s" in posed.model.timings and "extract_s" in posed.model.timings


def test_a_failed_second_registration_is_tried_again(small_drive, tmp_path, monkeypatch):
    # At a turn, registering frames again is RANSAC's luck: a round that poses no more frames
    # on the path must not end the tries. The first round here "fails" (gives the model back).
    src, names, cfg = _lifted_drive(small_drive, tmp_path, monkeypatch)
    real = posing.reregister
    calls: list[list[int]] = []

    def flaky(image_dir, work_dir, sfm, model, frames):
        calls.append(frames)
        return model if len(calls) == 1 else real(image_dir, work_dir, sfm, model, frames)

    monkeypatch.setattr(posing, "reregister", flaky)
    posed = posing.pose_drive(src, names, tmp_path / "sfm", cfg, AlignConfig())
    # The same frames twice (0-2, and 3 in the runs where SfM itself lifted it too).
    assert len(calls) == 2 and calls[0] == calls[1] and {0, 1, 2} <= set(calls[0])
    assert posed.registered == list(range(14)) and not posed.model.unregistered
    assert np.abs(camera_centers(posed.cam_from_world)[:, 2] - 0.3).max() < 0.03


def test_a_drive_of_unknown_intrinsics_is_mapped_again_from_its_calibration(small_drive, tmp_path):
    # The first 24 frames of the 320x240 drive (f = 250 px), no intrinsics given. Mapped once from
    # COLMAP's guess (f = 384 px) with uncalibrated two-view geometries, three runs gave f
    # 246.8-247.3, ATE 1.41 cm and camera heights 0.270-0.342 m; mapped again from that calibration,
    # five runs gave f 248.6-250.0, ATE 0.74-0.87 cm and heights within 0.024-0.032 m of each other.
    # SfM is seeded in tests (conftest): the seeded run poses all 24, f 250.4, ATE 0.89 cm, heights
    # within 0.021 m.
    names = [f"frame-{i:06d}.color.png" for i in range(24)]
    steps: list[str] = []
    posed = posing.pose_drive(small_drive / "v1", names, tmp_path / "sfm", SfmConfig(),
                              AlignConfig(camera_height_m=0.3), progress=lambda step, done, total: steps.append(step))
    assert len(posed.registered) == 24 and "map_again_s" in posed.model.timings
    assert steps.index("mapping") < steps.index("mapping again")  # the user sees the second pass
    assert posed.model.camera_model == "SIMPLE_RADIAL" and abs(posed.model.camera_params[0] - 250.0) < 1.0
    centres = camera_centers(posed.cam_from_world)
    assert np.ptp(centres[:, 2]) < 0.025  # the drive's floor stays level under the camera
    truth = np.array([np.loadtxt(small_drive / "v1" / f"frame-{i:06d}.pose.txt")[:3, 3] for i in posed.registered])
    ate, _ = ate_rmse(centres, truth)
    assert ate < 0.0095


def test_a_second_mapping_that_poses_fewer_frames_is_not_kept(small_drive, tmp_path, monkeypatch):
    # On a poor robot video the first calibration was wrong enough for the second mapping to pose
    # 13 frames of 49 against 27; here the second mapping poses nothing.
    real = sfm._map

    def second_fails(db, images, out, *args):
        return {} if out.name == "sparse-again" else real(db, images, out, *args)

    monkeypatch.setattr(sfm, "_map", second_fails)
    names = [f"frame-{i:06d}.color.png" for i in range(24)]
    posed = posing.pose_drive(small_drive / "v1", names, tmp_path / "sfm", SfmConfig(),
                              AlignConfig(camera_height_m=0.3))
    # The first mapping is kept (it posed 23 or 24 of the 24 frames in the runs seen; seeded, 23).
    assert posed.model.mapped_again is False and len(posed.registered) >= 23
    assert posed.model.database == tmp_path / "sfm" / "database.db"  # the first mapping's, for reregister too


def test_deterministic_sfm_gives_the_same_poses_on_every_run(small_drive, tmp_path):
    # Seeded and single-threaded, two runs from scratch (features, matches, mapping) agree to the
    # last bit; the seed is part of the settings (another seed: another, equally good, model).
    names = [f"frame-{i:06d}.color.png" for i in range(14)]
    runs = [run_sfm(small_drive / "v1", names, tmp_path / f"sfm{k}", SfmConfig(deterministic=True, seed=seed))
            for k, seed in enumerate((0, 0, 1))]
    assert runs[0].cam_from_world.keys() == runs[1].cam_from_world.keys() == set(range(14))
    assert all(np.array_equal(runs[0].cam_from_world[i], runs[1].cam_from_world[i]) for i in range(14))
    assert np.array_equal(runs[0].points, runs[1].points)
    assert not np.array_equal(runs[0].points, runs[2].points)
