"""Dense depth: plane sweep on the demo drive's exact poses, consistency, hole filling, and a
model's relative depth fitted to SfM points."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from reconstruction.depth import (
    StereoConfig,
    Track,
    consistency,
    fill_planar,
    fit_to_points,
    index_homography,
    plane_sweep,
    refine_depth,
    scale_intrinsics,
    select_neighbours,
)


def _frame(drive, i):
    img = cv2.imread(str(drive / f"frame-{i:06d}.color.png"))
    depth = cv2.imread(str(drive / f"frame-{i:06d}.depth.png"), cv2.IMREAD_UNCHANGED).astype(np.float32) / 1000
    pose = np.linalg.inv(np.loadtxt(drive / f"frame-{i:06d}.pose.txt"))[:3]
    return cv2.cvtColor(img, cv2.COLOR_BGR2GRAY).astype(np.float32), cv2.cvtColor(img, cv2.COLOR_BGR2RGB), depth, pose


def _stereo_scene(small_drive) -> tuple:
    """K, frames 2-11 of the 320x240 demo drive (as :func:`_frame`), their poses, and frame 6's
    stereo neighbours."""
    drive = small_drive / "v1"
    frames = {i: _frame(drive, i) for i in range(2, 12)}
    poses = {i: f[3] for i, f in frames.items()}
    return np.loadtxt(drive / "camera-intrinsics.txt"), frames, poses, select_neighbours(6, poses, 3.0, StereoConfig())


def test_plane_sweep_recovers_the_demo_drives_depth(small_drive):
    K, frames, poses, nb = _stereo_scene(small_drive)
    cfg = StereoConfig()
    i = 6
    assert nb[:2] == [5, 7] and len(nb) == cfg.neighbours  # nearest first, before and after
    grey, rgb, truth, pose = frames[i]
    depth, score = plane_sweep(grey, K, pose, [frames[j][0] for j in nb], [poses[j] for j in nb], 0.4, 10.0, cfg)
    ok = np.isfinite(depth) & (truth > 0)
    err = np.abs(depth[ok] - truth[ok]) / truth[ok]
    assert ok.mean() > 0.5 and np.median(err) < 0.03  # half the pixels, within 3 % (measured: 0.8, 1.7 %)
    assert np.all(score[np.isfinite(depth)] >= cfg.min_score) and np.all(score[~np.isfinite(depth)] == 0)
    # Neighbours' true depths agree with the true depth; a depth 10 % off agrees with none.
    others = [frames[j][2] for j in nb]
    good, looked = consistency(truth, K, pose, others, [poses[j] for j in nb], 0.02)
    bad, looked_bad = consistency(truth * 1.1, K, pose, others, [poses[j] for j in nb], 0.02)
    assert np.median(good[truth > 0]) >= 3 and np.mean(bad[truth > 0] > 0) < 0.05
    assert np.all(good <= looked) and np.median(looked_bad[truth > 0]) >= 3  # they looked, and disagreed
    # Holes filled from segment planes land on the true surfaces.
    holed = depth.copy()
    holed[::2, ::2] = np.nan
    filled, conf = fill_planar(holed, np.where(np.isfinite(holed), score, 0), rgb, K, cfg)
    new = ~np.isfinite(holed) & np.isfinite(filled) & (truth > 0)
    assert new.sum() > 0.4 * (~np.isfinite(holed)).sum()  # measured: half
    assert np.median(np.abs(filled[new] - truth[new]) / truth[new]) < 0.03
    assert np.all(conf[new] <= cfg.fill_confidence)


def test_refinement_at_the_images_resolution_sharpens_far_depth(small_drive):
    # Swept at half the images' resolution (160x120), refined at 320x240 against the true depth.
    K, frames, poses, nb = _stereo_scene(small_drive)
    cfg = StereoConfig()
    grey, _, truth, pose = frames[6]

    def half(img):
        return cv2.resize(img, (160, 120), interpolation=cv2.INTER_AREA)

    K_half = scale_intrinsics(K, 0.5)
    depth, _ = plane_sweep(half(grey), K_half, pose, [half(frames[j][0]) for j in nb], [poses[j] for j in nb],
                           0.4, 10.0, cfg)
    step = (1 / 0.4 - 1 / 10.0) / (cfg.planes - 1)
    refined = refine_depth(depth, K_half, grey, K, pose, [frames[j][0] for j in nb], [poses[j] for j in nb],
                           step, cfg)
    assert np.array_equal(np.isfinite(refined), np.isfinite(depth))  # refines; never adds or drops
    true_half = half(truth)
    # Measured: median error 2.01 -> 1.67 % within 2 m, 1.87 -> 1.57 % beyond.
    for lo, hi, gain in ((0.0, 2.0, 0.9), (2.0, 10.0, 0.9)):
        sel = np.isfinite(depth) & (true_half > lo) & (true_half <= hi)
        before, after = (np.median(np.abs(d[sel] - true_half[sel]) / true_half[sel]) for d in (depth, refined))
        assert after < gain * before


def test_scale_intrinsics_keeps_pixel_centres():
    K = np.array([[500.0, 0, 320.0], [0, 500.0, 240.0], [0, 0, 1]])  # the optical axis through a 640x480 image's centre
    half = scale_intrinsics(K, 0.5)
    assert half[0, 0] == 250 and half[0, 2] == pytest.approx(160.0) and half[1, 2] == pytest.approx(120.0)
    # A warp by index_homography moves what lies at pixel coordinates (u, v) to H (u, v): the
    # pixel whose centre is at (10.5, 20.5) under a shift by (2, 3) lands at index (12, 23).
    img = np.zeros((40, 40), np.float32)
    img[20, 10] = 1.0
    H = np.array([[1.0, 0, 2.0], [0, 1.0, 3.0], [0, 0, 1]])
    moved = cv2.warpPerspective(img, np.linalg.inv(index_homography(H)), (40, 40), flags=cv2.WARP_INVERSE_MAP)
    assert moved[23, 12] == 1.0
    # A zoom about the image centre (pixel coordinates 20, 20) keeps the centre where it is.
    Z = np.array([[2.0, 0, -20.0], [0, 2.0, -20.0], [0, 0, 1]])
    img[:] = 0
    img[19:21, 19:21] = 1.0  # the four pixels around the centre
    zoomed = cv2.warpPerspective(img, np.linalg.inv(index_homography(Z)), (40, 40), flags=cv2.WARP_INVERSE_MAP)
    assert zoomed[18:22, 18:22].sum() == pytest.approx(16.0) and zoomed.sum() == pytest.approx(16.0)


def test_fit_to_points_recovers_scale_and_shift_despite_outliers():
    rng = np.random.default_rng(0)
    truth = rng.uniform(0.5, 6.0, (60, 80)).astype(np.float32)
    pred = (1.0 / truth - 0.1) / 0.7  # relative inverse depth: 1/z = 0.7 pred + 0.1
    uv = np.c_[rng.uniform(0, 80, 200), rng.uniform(0, 60, 200)]
    z = truth[uv[:, 1].astype(int), uv[:, 0].astype(int)].copy()
    z[:30] *= rng.uniform(1.5, 3.0, 30)  # SfM outliers
    depth = fit_to_points(pred, uv, z, inverse=True)
    assert np.nanmedian(np.abs(depth - truth) / truth) < 0.01
    assert fit_to_points(pred, uv[:5], z[:5], inverse=True) is None  # too few points


def test_the_first_frame_gets_depth_where_fewer_than_best_of_neighbours_see(small_drive):
    # Frame 0 has neighbours ahead only: much of what it sees leaves their view. Pixels seen by
    # one of them are scored by that one (measured: 70 % of the rows between the top and bottom
    # tenths get depth, at 2.4 % median error; 50 % at 3.0 % when two had to see every pixel).
    drive = small_drive / "v1"
    frames = {i: _frame(drive, i) for i in range(5)}
    poses = {i: f[3] for i, f in frames.items()}
    nb = select_neighbours(0, poses, 3.0, StereoConfig())
    assert nb == [1, 2, 3, 4]
    grey, _, truth, pose = frames[0]
    depth, _ = plane_sweep(grey, np.loadtxt(drive / "camera-intrinsics.txt"), pose, [frames[j][0] for j in nb],
                           [poses[j] for j in nb], 0.4, 10.0, StereoConfig())
    band = np.s_[24:216]
    ok = np.isfinite(depth[band]) & (truth[band] > 0)
    assert ok.mean() > 0.62 and np.median(np.abs(depth[band][ok] - truth[band][ok]) / truth[band][ok]) < 0.03


def test_holes_on_the_floor_are_filled_with_the_floor_itself(small_drive):
    # Frame 6's true depth with 1 % noise and every other pixel a hole: a floor segment's holes
    # get the depth of the plane fitted to its noisy depths (measured: 0.09 % median error), or
    # with the pose the floor's own depth (0.02 %: the rendering's own rounding).
    K, frames, _, _ = _stereo_scene(small_drive)
    _, rgb, truth, pose = frames[6]
    cfg = StereoConfig()
    rays = np.linalg.inv(K) @ np.stack([*np.meshgrid(np.arange(320) + 0.5, np.arange(240) + 0.5), np.ones((240, 320))
                                        ]).reshape(3, -1)
    height = (pose[:, :3].T @ (rays * truth.ravel()) + (-(pose[:, :3].T @ pose[:, 3]))[:, None])[2].reshape(240, 320)
    floor = (truth > 0) & (np.abs(height) < 0.005)
    noisy = np.where(truth > 0, truth * (1 + 0.01 * np.random.default_rng(1).standard_normal(truth.shape)), np.nan)
    holed = noisy.astype(np.float32)
    holed[::2, 1::2] = holed[1::2, ::2] = np.nan
    conf = np.where(np.isfinite(holed), 1.0, 0.0).astype(np.float32)
    new = floor & ~np.isfinite(holed)

    def error(filled):
        got = new & np.isfinite(filled)
        return got.sum() / new.sum(), float(np.median(np.abs(filled[got] - truth[got]) / truth[got]))

    share_fit, err_fit = error(fill_planar(holed, conf, rgb, K, cfg)[0])
    share_floor, err_floor = error(fill_planar(holed, conf, rgb, K, cfg, pose)[0])
    assert share_floor >= share_fit > 0.5 and err_floor < 0.0005 and err_floor < 0.5 * err_fit


def test_best_of_averages_the_best_neighbours_that_see_each_pixel():
    from reconstruction.depth import _best_of

    nan = np.nan
    # Four neighbours' scores at four pixels: all see; one does not; only one sees; none sees.
    scores = np.array([[0.2, nan, nan, nan],
                       [0.9, 0.4, 0.7, nan],
                       [0.5, 0.8, nan, nan],
                       [0.7, 0.1, nan, nan]], np.float32)[:, None, :]
    got = _best_of(scores, 2)[0]
    np.testing.assert_allclose(got[:3], [0.8, 0.6, 0.7], rtol=1e-6)
    assert np.isnan(got[3])
    np.testing.assert_allclose(_best_of(scores, 1)[0, :3], [0.9, 0.8, 0.7], rtol=1e-6)
    np.testing.assert_allclose(_best_of(scores, 4)[0, :3], [0.575, 1.3 / 3, 0.7], rtol=1e-6)


def _wall_views(texture: np.ndarray, gains: list[tuple[float, float]], seed: int = 0,
                noise: float = 0.5) -> tuple:
    """A camera 1 m high looking along +x at a wall 2.5 m away (world Z up, floor z = 0), and
    neighbours 0.12 m to either side: 160x120 grey images rendered exactly from ``texture``
    (laid on the wall, 4 x 3 m), each neighbour's with the gain and offset of ``gains`` (an
    exposure change) and sensor noise. Returns K, the images, their poses and the true depth."""
    from data.demo_drive import camera_pose

    rng = np.random.default_rng(seed)
    K = np.array([[120.0, 0, 80], [0, 120.0, 60], [0, 0, 1]])
    offsets = [0.0, -0.12, 0.12]
    poses = [camera_pose(np.array([0.0, dy]), 0.0, 1.0, 0.0, 0.0)[:3] for dy in offsets]
    v, u = np.mgrid[0:120, 0:160].astype(np.float64)
    rays = np.stack([(u + 0.5 - 80) / 120, (v + 0.5 - 60) / 120, np.ones_like(u)])
    images = []
    for pose, (gain, offset) in zip(poses, [(1.0, 0.0), *gains]):
        R, t = pose[:, :3], pose[:, 3]
        d = np.einsum("ij,jhw->ihw", R.T, rays)  # world ray directions
        c = -R.T @ t
        s = (2.5 - c[0]) / d[0]  # to the wall x = 2.5
        y, z = c[1] + s * d[1], c[2] + s * d[2]
        ty = ((y + 2.0) / 4.0 * (texture.shape[1] - 1)).astype(np.float32)
        tz = ((3.0 - z) / 3.0 * (texture.shape[0] - 1)).astype(np.float32)
        img = cv2.remap(texture, ty, tz, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)
        images.append(np.clip(gain * img + offset + rng.normal(0, noise, img.shape), 0, 255).astype(np.float32))
    return K, images, poses, np.full((120, 160), 2.5, np.float32)


def _texture(seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return cv2.resize(rng.uniform(0, 255, (60, 80)).astype(np.float32), (800, 600), interpolation=cv2.INTER_CUBIC)


def test_plane_sweep_holds_through_an_exposure_change():
    """ZNCC is blind to gain and offset: neighbours exposed 1.6x brighter and 0.7x darker give
    the wall's depth as the same exposure does."""
    cfg = StereoConfig()
    for gains in ([(1.0, 0.0), (1.0, 0.0)], [(1.6, 20.0), (0.7, -10.0)]):
        K, images, poses, truth = _wall_views(_texture(), gains)
        depth, _ = plane_sweep(images[0], K, poses[0], images[1:], poses[1:], 1.0, 6.0, cfg)
        ok = np.isfinite(depth)
        assert ok.mean() > 0.8
        assert np.median(np.abs(depth[ok] - truth[ok]) / truth[ok]) < 0.01  # measured: 0.08 %, 0.5 %


def test_a_blank_wall_gets_no_invented_depth():
    """A wall with no texture (grey, sensor noise only) matches at every depth alike: stereo
    must leave it unknown rather than pick a plane (without the texture rule, noise alone gives
    half a percent of the pixels a depth)."""
    K, images, poses, _ = _wall_views(np.full((600, 800), 128, np.float32), [(1.0, 0.0), (1.0, 0.0)])
    depth, score = plane_sweep(images[0], K, poses[0], images[1:], poses[1:], 1.0, 6.0, StereoConfig())
    assert not np.isfinite(depth).any() and not score.any()


def test_neighbours_by_tracks_trade_overlap_for_triangulation_angle():
    """Cameras 5 cm apart on a line, looking at a wall 3 m ahead, each seeing the wall's points
    within 1 m of its own x: by drive order the nearest frames past the least baseline are taken;
    by the SfM points they share, those where shared points times the angle (capped at 8 deg)
    peaks: 9 frames away (8 deg at 3 m would be 42 cm, but the median shared point lies off the
    axis, farther than 3 m), two on each side."""
    rng = np.random.default_rng(0)
    wall = np.c_[rng.uniform(-1, 3.5, 4000), np.full(4000, 3.0), rng.uniform(-1, 1, 4000)]
    poses, tracks = {}, {}
    for i in range(50):
        x = 0.05 * i
        R = np.array([[1.0, 0, 0], [0, 0, -1], [0, 1, 0]])  # looking along +y, z up
        poses[i] = np.c_[R, -R @ np.array([x, 0.0, 0.0])]
        ids = np.flatnonzero(np.abs(wall[:, 0] - x) < 1.0)
        tracks[i] = Track(ids, wall[ids])
    cfg = StereoConfig()
    assert select_neighbours(25, poses, 3.0, cfg) == [22, 28, 21, 29]  # past 0.04 x 3 m = 12 cm
    chosen = select_neighbours(25, poses, 3.0, cfg, tracks)
    assert len(chosen) == 4 and sum(j < 25 for j in chosen) == 2
    assert all(8 <= abs(j - 25) <= 10 for j in chosen)
    assert chosen[:2] == [16, 34]  # the best of each side first, the earlier side first
    assert select_neighbours(25, poses, 3.0, cfg, {}) == [22, 28, 21, 29]  # no tracks for the frame: drive order
