"""Dense metric depth for posed frames: plane-sweep stereo between neighbours (the weight-free
default), or a depth model's output scaled to the frame's SfM points.

Every depth map here is (H, W) float32 **metres along the optical axis** (OpenCV camera z),
NaN where unknown; confidences are (H, W) float32 in 0..1 (0 where depth is NaN). Poses are
``cam_from_world`` (3, 4) in the aligned world frame (metres); intrinsics K (3, 3) are for the
depth map's own resolution (:func:`scale_intrinsics`).

**Plane sweep** (Collins 1996; Gallup et al. 2007 for the forward-moving case rectified stereo
cannot handle): fronto-parallel planes of the reference camera, uniform in inverse depth over
the range of the SfM points it saw; each neighbour image is warped onto the reference through
each plane's homography, matched by zero-mean normalised cross-correlation (ZNCC) over a
window, and the best ``best_of`` neighbours' scores are averaged (a pixel occluded in one
neighbour is seen by another). Winner-takes-all over the planes with a parabolic sub-plane fit,
then (:func:`refine_depth`) a local search around each depth at the images' full resolution.
A pixel keeps its depth when its best score is high and clearly above its score at distant
depths, and (:func:`consistency`) when neighbours' depth maps agree with it geometrically.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np


@dataclass(frozen=True)
class StereoConfig:
    """Plane-sweep settings. Pixels at the depth map's width ``width``."""

    width: int = 320  #: depth map width (pixels); the images are resized to it
    neighbours: int = 4  #: neighbour frames per reference frame (nearest in drive order)
    #: Smallest and largest baseline to a neighbour, as fractions of the median scene depth.
    min_baseline: float = 0.04
    max_baseline: float = 0.6
    max_view_angle_deg: float = 35.0  #: neighbours look within this angle of the reference
    #: Pick neighbours by the SfM points they share with the reference (:func:`select_neighbours`)
    #: rather than by drive order; a triangulation angle past ``good_angle_deg`` earns no more.
    by_tracks: bool = False
    good_angle_deg: float = 8.0
    planes: int = 96
    window: int = 7  #: ZNCC window side (pixels)
    #: Average the best this many neighbours' scores per plane (fewer where fewer see the pixel:
    #: demo v1 completeness 89.6 -> 90.4 %, half of it at the edges of the drive's first frames).
    best_of: int = 2
    min_score: float = 0.5  #: smallest ZNCC of the winning plane
    #: The winning score must beat the mean score over all planes by this much (a flat cost
    #: curve, as near the epipole of a forward motion or on blank walls, says nothing).
    min_margin: float = 0.25
    min_texture: float = 2.0  #: smallest grey-level standard deviation in the window
    #: Geometric consistency: a frame agrees when its raw depth at the projected pixel is within
    #: this relative difference; a pixel needs ``min_agree`` agreeing frames among ``check_views``
    #: (the stereo neighbours first, then the next suitable frames), or as many as had a depth
    #: there where fewer did (at least one). 1 % rather than 2 %: 7-Scenes' map 8.7 -> 7.8 cm
    #: median error (p90 35 -> 23 cm), the demo's 1.74 -> 1.66 cm at the same completeness; 3 %
    #: loses on both.
    agree_rel: float = 0.01
    min_agree: int = 1
    check_views: int = 4
    #: Depth range: SfM point depths' 2nd..98th percentiles widened by these factors.
    near_factor: float = 0.6
    far_factor: float = 1.6
    #: Planes parallel to the floor: this many, within +-floor_span camera heights of it.
    floor_planes: int = 9
    floor_span: float = 0.1
    #: Refine each depth at the images' own resolution (:func:`refine_depth`): samples over a
    #: span of sweep steps, and the ZNCC window there (pixels of the full image).
    refine: bool = True
    #: At most this wide (pixels), twice the sweep's: a 1920 px phone video refined at its own
    #: width would cost 9 times as much.
    refine_width: int = 640
    refine_samples: int = 9
    refine_span: float = 2.0
    refine_window: int = 9
    #: Hole filling by segment planes (:func:`fill_planar`); False keeps stereo's holes.
    fill: bool = True
    segment_scale: float = 200.0
    segment_min_size: int = 60
    plane_iterations: int = 60
    plane_tol: float = 0.02  #: relative depth
    plane_inliers: int = 30
    plane_share: float = 0.8  #: least share of a segment's depths on its plane
    plane_min_valid: float = 0.15  #: least share of a segment's pixels with depth
    fill_max_factor: float = 1.5  #: filled depth at most this times the segment's farthest depth
    fill_confidence: float = 0.5


def scale_intrinsics(K: np.ndarray, sx: float, sy: float | None = None) -> np.ndarray:
    """K for an image resized by ``sx`` (and ``sy``). Pixel coordinates here are COLMAP's (and the
    demo renderer's): pixel (i, j) covers [i, i + 1) x [j, j + 1), its centre at +0.5, so a resize
    scales them exactly. (The formula for centres at integers shifted the principal point by a
    quarter pixel at half size; with the sweep's warps also off, its floor at 2-5 m came out
    2-3.5 % short on the demo's true poses.)"""
    sy = sx if sy is None else sy
    return np.diag([sx, sy, 1.0]) @ K


#: Pixel indices (what OpenCV's warps address, centres at integers) to pixel coordinates, and back.
_INDEX_TO_PIXEL = np.array([[1.0, 0.0, 0.5], [0.0, 1.0, 0.5], [0.0, 0.0, 1.0]])
_PIXEL_TO_INDEX = np.linalg.inv(_INDEX_TO_PIXEL)


def index_homography(H: np.ndarray) -> np.ndarray:
    """(3, 3) homography ``H`` between pixel coordinates (centres at +0.5) as the map between
    pixel indices that ``cv2.warpPerspective`` applies."""
    return _PIXEL_TO_INDEX @ H @ _INDEX_TO_PIXEL


def camera_center(cam_from_world: np.ndarray) -> np.ndarray:
    """(3,) camera centre in the world frame from a (3, 4) cam_from_world."""
    return -cam_from_world[:, :3].T @ cam_from_world[:, 3]


@dataclass(frozen=True)
class Track:
    """The SfM points one frame saw: what :func:`select_neighbours` scores overlap with."""

    ids: np.ndarray  #: (N,) int64 point ids, sorted
    xyz: np.ndarray  #: (N, 3) float64 their world positions, row for row


def select_neighbours(idx: int, poses: dict[int, np.ndarray], scene_depth: float, cfg: StereoConfig,
                      tracks: dict[int, Track] | None = None) -> list[int]:
    """Up to ``cfg.neighbours`` posed frames to match frame ``idx`` against, among those within
    ``6 * cfg.neighbours`` of it in drive order whose baseline and viewing angle suit stereo.

    Without ``tracks``: the nearest in drive order, alternating before / after. With them (each
    frame's SfM points): by what the pair can triangulate, the points both saw times their median
    triangulation angle (capped at ``cfg.good_angle_deg``): depth precision grows with the angle,
    the points seen in common are the overlap; the best before and after alternately, so that a
    pixel one side occludes is seen from the other.
    """
    ref = poses[idx]
    c0, z0 = camera_center(ref), ref[2, :3]
    cos_max = np.cos(np.radians(cfg.max_view_angle_deg))
    fit = []
    for j in sorted(poses, key=lambda j: (abs(j - idx), j)):
        if j == idx:
            continue
        if abs(j - idx) > 6 * cfg.neighbours:
            break
        base = float(np.linalg.norm(camera_center(poses[j]) - c0)) / scene_depth
        if cfg.min_baseline <= base <= cfg.max_baseline and float(poses[j][2, :3] @ z0) >= cos_max:
            fit.append(j)
    if tracks is None or idx not in tracks:
        return fit[:cfg.neighbours]
    score = {j: _pair_score(tracks[idx], tracks.get(j), c0, camera_center(poses[j]), cfg.good_angle_deg) for j in fit}
    sides = [sorted((j for j in fit if (j < idx) == before and score[j] > 0), key=lambda j: (-score[j], abs(j - idx)))
             for before in (True, False)]
    out = []
    while len(out) < cfg.neighbours and any(sides):
        for side in sides:
            if side and len(out) < cfg.neighbours:
                out.append(side.pop(0))
    return out


def _pair_score(a: Track, b: Track | None, ca: np.ndarray, cb: np.ndarray, cap_deg: float) -> float:
    """Points both frames saw times their median triangulation angle (degrees, at most ``cap_deg``)."""
    if b is None:
        return 0.0
    _, ia, _ = np.intersect1d(a.ids, b.ids, assume_unique=True, return_indices=True)
    if len(ia) == 0:
        return 0.0
    ra, rb = a.xyz[ia] - ca, a.xyz[ia] - cb
    cos = np.einsum("ij,ij->i", ra, rb) / np.maximum(np.linalg.norm(ra, axis=1) * np.linalg.norm(rb, axis=1), 1e-12)
    angle = float(np.degrees(np.median(np.arccos(np.clip(cos, -1.0, 1.0)))))
    return len(ia) * min(angle, cap_deg)


def depth_range(points_depth: np.ndarray, cfg: StereoConfig) -> tuple[float, float] | None:
    """(near, far) metres for the sweep from the depths of the SfM points a frame saw."""
    z = points_depth[np.isfinite(points_depth) & (points_depth > 0)]
    if len(z) < 10:
        return None
    lo, hi = np.percentile(z, [2, 98])
    return float(lo * cfg.near_factor), float(hi * cfg.far_factor)


def _box(img: np.ndarray, k: int) -> np.ndarray:
    return cv2.boxFilter(img, cv2.CV_32F, (k, k), borderType=cv2.BORDER_REFLECT)


def _window_stats(img: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
    """(H, W) mean and variance of ``img`` over k x k windows."""
    mu = _box(img, k)
    return mu, np.maximum(_box(img * img, k) - mu * mu, 0)


def pixel_rays(K: np.ndarray, h: int, w: int, dtype: type = np.float64) -> np.ndarray:
    """(3, h, w) rays through the pixel centres, z = 1 (camera coordinates)."""
    v, u = np.indices((h, w), dtype=dtype)
    return np.einsum("ij,jhw->ihw", np.linalg.inv(K).astype(dtype), np.stack([u + 0.5, v + 0.5, np.ones_like(u)]))


def _sweep(ref: np.ndarray, mu_r: np.ndarray, var_r: np.ndarray, K: np.ndarray, others: list[np.ndarray],
           rel: list[tuple[np.ndarray, np.ndarray]], normal: np.ndarray, offsets: np.ndarray,
           cfg: StereoConfig) -> np.ndarray:
    """(P, H, W) aggregated ZNCC of the planes ``normal . X = offsets[p]`` (reference camera
    coordinates) (:func:`_best_of`); NaN where no neighbour sees the pixel on the plane."""
    h, w = ref.shape
    k = cfg.window
    K_inv = np.linalg.inv(K)
    need = min(cfg.best_of, len(others))
    cost = np.empty((len(offsets), h, w), np.float32)
    for p, d in enumerate(offsets):
        scores = np.empty((len(others), h, w), np.float32)
        for o, (img, (R, t)) in enumerate(zip(others, rel)):
            # A point X on the plane n.X = d maps to R X + t = (R + t n^T / d) X in the other camera.
            H = index_homography(K @ (R + np.outer(t, normal) / d) @ K_inv)
            warped = cv2.warpPerspective(img, H, (w, h), flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
                                         borderMode=cv2.BORDER_CONSTANT, borderValue=-1.0)
            scores[o] = _zncc(ref, mu_r, var_r, warped, k)
        cost[p] = _best_of(scores, need)
    return cost


def _zncc(ref: np.ndarray, mu_r: np.ndarray, var_r: np.ndarray, warped: np.ndarray, k: int) -> np.ndarray:
    """(H, W) ZNCC over k x k windows of ``ref`` (window means and variances given) and a
    neighbour ``warped`` onto it, -1 where it fell off the neighbour: NaN where the window
    leaves the neighbour. (Not NaN pixels in the box filters: their running sums would carry a
    NaN along the whole row.)"""
    seen = cv2.erode((warped >= 0).astype(np.uint8), np.ones((k, k), np.uint8)) > 0  # the whole window
    mu_w = _box(warped, k)
    var_w = _box(warped * warped, k) - mu_w * mu_w
    cov = _box(ref * warped, k) - mu_r * mu_w
    return np.where(seen, cov / np.sqrt(np.maximum(var_r * var_w, 1e-6)), np.nan)


def _best_of(scores: np.ndarray, need: int) -> np.ndarray:
    """(H, W) mean of the best ``need`` of (N, H, W) neighbour scores that see the pixel; where
    fewer see it, the mean of those that do (the edges of a drive's first frame are seen by one
    neighbour at most), NaN where none does. The best ``need`` are kept per pixel by inserting
    each neighbour's score into a descending list with elementwise max / min (arg-max passes
    along the neighbours took 70 % of the sweep)."""
    best = np.full((need, *scores.shape[1:]), -np.inf, np.float32)
    for score in scores:
        carry = np.where(np.isnan(score), -np.inf, score)
        for k in range(need):
            higher = np.maximum(best[k], carry)
            np.minimum(best[k], carry, out=carry)
            best[k] = higher
    total = np.zeros(scores.shape[1:], np.float32)
    count = np.zeros(scores.shape[1:], np.float32)
    for value in best:
        seen = np.isfinite(value)
        total += np.where(seen, value, 0)
        count += seen
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(count > 0, total / count, np.nan).astype(np.float32)


def _winner(cost: np.ndarray, params: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per pixel: winning score, its parameter refined by a parabola through the neighbouring
    planes' scores, and whether the winner is interior (a winner at the range's end is a
    truncated peak)."""
    filled = np.where(np.isfinite(cost), cost, -2.0)
    win = np.argmax(filled, axis=0)
    rows, cols = np.indices(win.shape)
    best = filled[win, rows, cols]
    n = len(params)
    lo, hi = np.clip(win - 1, 0, n - 1), np.clip(win + 1, 0, n - 1)
    c_lo, c_hi = filled[lo, rows, cols], filled[hi, rows, cols]
    denom = c_lo - 2 * best + c_hi
    offset = np.where(denom < 0, 0.5 * (c_lo - c_hi) / np.where(denom < 0, denom, -1.0), 0.0)
    step = (params[1] - params[0]) if n > 1 else 0.0
    value = params[win] + np.clip(offset, -0.5, 0.5) * step
    return best, value, (win > 0) & (win < n - 1)


def plane_sweep(ref: np.ndarray, K: np.ndarray, ref_pose: np.ndarray, others: list[np.ndarray],
                other_poses: list[np.ndarray], near: float, far: float, cfg: StereoConfig
                ) -> tuple[np.ndarray, np.ndarray]:
    """Depth of the reference image by sweeping planes through its neighbours: fronto-parallel
    planes (uniform in inverse depth from ``near`` to ``far``), and planes parallel to the
    floor (z = 0 of the world) close to it: a floor seen at a grazing angle from a low camera
    is warped wrongly by every fronto-parallel plane (Gallup et al. 2007's sweeping directions).

    Args:
        ref: (H, W) float32 grey reference image; ``others`` the neighbours', same size and K.
        ref_pose, other_poses: (3, 4) cam_from_world, world Z up with the floor at z = 0.
        near, far: depth range in metres.
    Returns:
        depth (H, W) float32 metres, NaN where no plane won clearly; score (H, W) float32, the
        winning aggregated ZNCC (0 where depth is NaN).
    """
    h, w = ref.shape
    mu_r, var_r = _window_stats(ref, cfg.window)
    R_r, t_r = ref_pose[:, :3], ref_pose[:, 3]
    rel = []
    for P in other_poses:
        R = P[:, :3] @ R_r.T  # other_from_ref
        rel.append((R, P[:, 3] - R @ t_r))
    rays = pixel_rays(K, h, w, np.float64)

    inv = np.linspace(1.0 / near, 1.0 / far, cfg.planes)  # fronto-parallel: n = z axis, d = depth
    fronto = _sweep(ref, mu_r, var_r, K, others, rel, np.array([0.0, 0.0, 1.0]), 1.0 / inv, cfg)
    best, q, interior = _winner(fronto, inv)
    depth = 1.0 / q
    seen = np.isfinite(fronto)
    mean = np.where(seen, fronto, 0).sum(axis=0) / np.maximum(seen.sum(axis=0), 1)

    up_cam = R_r[:, 2]  # world z in the reference camera's axes
    height = float(-(R_r.T @ t_r)[2])  # camera height above the floor
    if height > 0 and cfg.floor_planes > 1:
        span = cfg.floor_span * height
        heights = np.linspace(-span, span, cfg.floor_planes)
        normal = -up_cam  # n.X = height - h for the plane z = h below the camera
        floor = _sweep(ref, mu_r, var_r, K, others, rel, normal, height - heights, cfg)
        f_best, f_h, f_interior = _winner(floor, heights)
        along = np.einsum("i,ihw->hw", normal, rays)  # n . ray; > 0 below the horizon
        with np.errstate(divide="ignore", invalid="ignore"):
            f_depth = (height - f_h) / along  # rays have z = 1: depth along the optical axis
        take = (f_best > best) & f_interior & (along > 1e-3) & (f_depth > 0)
        best = np.where(take, f_best, best)
        depth = np.where(take, f_depth, depth)
        interior = interior | take
    ok = ((var_r >= cfg.min_texture ** 2) & (best >= cfg.min_score) & (best - mean >= cfg.min_margin)
          & interior & np.isfinite(depth))
    return (np.where(ok, depth, np.nan).astype(np.float32), np.where(ok, best, 0.0).astype(np.float32))


def refine_depth(depth: np.ndarray, K: np.ndarray, ref: np.ndarray, K_ref: np.ndarray, ref_pose: np.ndarray,
                 others: list[np.ndarray], other_poses: list[np.ndarray], step: float, cfg: StereoConfig
                 ) -> np.ndarray:
    """Refine a sweep's depth at the images' higher resolution: a local search around each pixel's
    depth, ``cfg.refine_samples`` inverse depths spanning ``cfg.refine_span`` sweep steps, each
    neighbour warped pixel by pixel through the depth map itself (so a slanted floor is warped as
    slanted) and matched by ZNCC over ``cfg.refine_window``, with the sweep's best-of
    aggregation and a parabolic fit. Disparity precision grows with resolution: far surfaces,
    which a 320 px sweep places within ~1 % (5 cm at 5 m), are where this counts.

    Args:
        depth: (h, w) float32 metres at the sweep's resolution (intrinsics ``K``), NaN unknown.
        ref: (H, W) float32 grey reference image at the higher resolution (intrinsics
            ``K_ref``); ``others`` the neighbours' at the same size.
        ref_pose, other_poses: (3, 4) cam_from_world.
        step: the sweep's step between planes in inverse depth (1/m).
    Returns:
        (h, w) float32 metres: the refined depth where the local search found an interior peak
        scoring at least ``cfg.min_score``, else ``depth``'s own value.
    """
    h, w = depth.shape
    H, W = ref.shape
    k = cfg.refine_window
    full = cv2.resize(depth, (W, H), interpolation=cv2.INTER_NEAREST)
    known = np.isfinite(full)
    if not known.any() or not others:
        return depth
    mu_r, var_r = _window_stats(ref, k)
    rays = pixel_rays(K_ref, H, W, np.float32)
    inv0 = np.where(known, 1.0 / np.where(known, full, 1.0), 0.0).astype(np.float32)
    R_r, t_r = ref_pose[:, :3], ref_pose[:, 3]
    # The point at depth z on a reference pixel's ray is at A z + b in a neighbour's pixels (homogeneous).
    proj = []
    for P in other_poses:
        R = P[:, :3] @ R_r.T
        proj.append((np.einsum("ij,jhw->ihw", (K_ref @ R).astype(np.float32), rays),
                     (K_ref @ (P[:, 3] - R @ t_r)).astype(np.float32)))
    need = min(cfg.best_of, len(others))
    offsets = np.linspace(-0.5, 0.5, cfg.refine_samples) * cfg.refine_span * step
    cost = np.empty((len(offsets), H, W), np.float32)
    for s, off in enumerate(offsets):
        with np.errstate(divide="ignore"):
            z = np.where(inv0 + off > 0, 1.0 / (inv0 + off), np.nan).astype(np.float32)  # depth of each sample
        scores = np.empty((len(others), H, W), np.float32)
        for o, (img, (A, b)) in enumerate(zip(others, proj)):
            x = A * z + b[:, None, None]
            with np.errstate(invalid="ignore", divide="ignore"):
                mx, my = x[0] / x[2] - 0.5, x[1] / x[2] - 0.5
            bad = ~(np.isfinite(mx) & np.isfinite(my) & (x[2] > 0))
            mx[bad], my[bad] = -10.0, -10.0
            warped = cv2.remap(img, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=-1.0)
            scores[o] = _zncc(ref, mu_r, var_r, warped, k)
        cost[s] = _best_of(scores, need)
    score, off, interior = _winner(cost, offsets)
    good = known & interior & (score >= cfg.min_score) & (inv0 + off > 0)
    refined = np.where(good, 1.0 / np.where(good, inv0 + off, 1.0), 0.0).astype(np.float32)
    # Back to the sweep's pixels: the mean over each pixel's area of the refined values.
    num = cv2.resize(refined, (w, h), interpolation=cv2.INTER_AREA)
    den = cv2.resize(good.astype(np.float32), (w, h), interpolation=cv2.INTER_AREA)
    with np.errstate(invalid="ignore", divide="ignore"):
        mean = num / den
    return np.where(np.isfinite(depth) & (den >= 0.5), mean, depth).astype(np.float32)


def consistency(depth: np.ndarray, K: np.ndarray, pose: np.ndarray, other_depths: list[np.ndarray],
                other_poses: list[np.ndarray], rel_tol: float) -> tuple[np.ndarray, np.ndarray]:
    """Per pixel of ``depth``, (H, W) int each: how many other views' depth maps agree with it (the
    pixel's 3D point, projected into the view, lands on a depth within ``rel_tol`` of its own),
    and how many had a depth there at all (agreeing or not: the views that could have agreed)."""
    h, w = depth.shape
    ok = np.isfinite(depth)
    cam = pixel_rays(K, h, w)[:, ok] * depth[ok]
    world = pose[:, :3].T @ (cam - pose[:, 3:4])
    agree = np.zeros(ok.sum(), np.int32)
    looked = np.zeros(ok.sum(), np.int32)
    for D, P in zip(other_depths, other_poses):
        x = P[:, :3] @ world + P[:, 3:4]
        z = x[2]
        with np.errstate(divide="ignore", invalid="ignore"):
            uu = np.floor(K[0, 0] * x[0] / z + K[0, 2]).astype(np.int64)
            vv = np.floor(K[1, 1] * x[1] / z + K[1, 2]).astype(np.int64)
        inside = (z > 0) & (uu >= 0) & (uu < w) & (vv >= 0) & (vv < h)
        d = np.full(z.shape, np.nan, np.float32)
        d[inside] = D[vv[inside], uu[inside]]
        with np.errstate(invalid="ignore"):
            agree += (np.abs(d - z) <= rel_tol * z).astype(np.int32)
        looked += np.isfinite(d)
    out = np.zeros((2, h, w), np.int32)
    out[0][ok], out[1][ok] = agree, looked
    return out[0], out[1]


def fit_to_points(prediction: np.ndarray, uv: np.ndarray, z: np.ndarray, inverse: bool,
                  min_points: int = 20) -> np.ndarray | None:
    """Metric depth from a model's relative output, fitted to the SfM points of the frame.

    Args:
        prediction: (H, W) the model's output: relative inverse depth (``inverse``, Depth
            Anything's disparity-like output: metric inverse depth = a * pred + b) or relative
            depth (metric depth = a * pred).
        uv: (N, 2) pixels of the frame's SfM points at the prediction's resolution.
        z: (N,) their metric depths.
    Returns:
        (H, W) float32 metres, NaN where the fit gives no positive depth; None when too few
        points fall inside the image or the robust fit fails.
    """
    from sklearn.linear_model import HuberRegressor, LinearRegression, RANSACRegressor

    h, w = prediction.shape
    iu, iv = np.floor(uv[:, 0]).astype(int), np.floor(uv[:, 1]).astype(int)
    inside = (iu >= 0) & (iu < w) & (iv >= 0) & (iv < h) & np.isfinite(z) & (z > 0)
    if inside.sum() < min_points:
        return None
    x = prediction[iv[inside], iu[inside]].astype(np.float64)
    y = 1.0 / z[inside] if inverse else z[inside]
    # RANSAC's trials by least squares, then one Huber fit on its inliers (outliers that fall
    # inside the residual band still pull a least-squares line). A Huber fit in every trial took
    # 0.4-9 s per frame where the model's output fits the points badly and all 100 trials run.
    ransac = RANSACRegressor(LinearRegression(fit_intercept=inverse), min_samples=max(5, min_points // 4),
                             residual_threshold=float(np.median(np.abs(y - np.median(y)))) * 0.5 + 1e-9,
                             random_state=0)
    try:
        ransac.fit(x[:, None], y)
        est = HuberRegressor(fit_intercept=inverse).fit(x[ransac.inlier_mask_, None], y[ransac.inlier_mask_])
    except ValueError:
        return None
    a, b = float(est.coef_[0]), float(est.intercept_) if inverse else 0.0
    out = a * prediction.astype(np.float64) + b
    with np.errstate(divide="ignore"):
        depth = 1.0 / out if inverse else out
    return np.where(np.isfinite(depth) & (depth > 0), depth, np.nan).astype(np.float32)


def fill_planar(depth: np.ndarray, confidence: np.ndarray, rgb: np.ndarray, K: np.ndarray, cfg: StereoConfig,
                cam_from_world: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Fill the holes of a stereo depth map with the planes of image segments.

    Indoor surfaces are mostly planar and stereo leaves holes where they are blank or seen head
    on. The image is over-segmented (Felzenszwalb, scikit-image); a segment whose valid depths
    fit one 3D plane (RANSAC, inliers within ``plane_tol`` relative depth, at least
    ``plane_inliers`` of them and ``plane_min_valid`` of its pixels valid) gets that plane's
    depth in its holes, with the fit's inlier share times ``fill_confidence`` as confidence.

    With the frame's pose, the floor (z = 0, the pose stage's alignment) is tried first: a
    segment whose depths lie on it (the same inlier rule; being known rather than fitted, it needs
    no least share of valid pixels) is filled with the floor's own depth rather than a fit, which
    at grazing angles far ahead tilts with the depths' noise.

    Args:
        depth: (H, W) float32 metres, NaN unknown; confidence (H, W) float32 0..1.
        rgb: (H, W, 3) uint8 of the same size; K its intrinsics.
        cam_from_world: (3, 4) pose in the Z-up world with the floor at z = 0, or None.
    Returns:
        (depth, confidence) with the holes that could be filled filled.
    """
    from skimage.segmentation import felzenszwalb

    h, w = depth.shape
    seg = felzenszwalb(rgb, scale=cfg.segment_scale, sigma=0.8, min_size=cfg.segment_min_size)
    rays = np.ascontiguousarray(np.moveaxis(pixel_rays(K, h, w), 0, -1))  # (h, w, 3)
    out, conf = depth.copy(), confidence.copy()
    valid = np.isfinite(depth)
    order = np.argsort(seg.ravel(), kind="stable")
    bounds = np.searchsorted(seg.ravel()[order], np.arange(seg.max() + 2))
    rng = np.random.default_rng(0)
    floor = None
    if cam_from_world is not None:  # z = 0 in camera coordinates: n . X = d
        R, t = cam_from_world[:, :3], cam_from_world[:, 3]
        floor = (R[:, 2], float(R[:, 2] @ t))
    for s in range(seg.max() + 1):
        px = order[bounds[s]:bounds[s + 1]]
        ok = px[valid.ravel()[px]]
        if len(ok) < cfg.plane_inliers or len(ok) == len(px):
            continue
        X = rays.reshape(-1, 3)[ok] * depth.ravel()[ok, None]
        need = max(cfg.plane_inliers, cfg.plane_share * len(X))
        if floor is not None:  # known, not fitted: no least share of valid pixels
            count = int(np.sum(np.abs(X @ floor[0] - floor[1]) <= cfg.plane_tol * X[:, 2]))
            if count >= need:
                _fill(out, conf, px[~valid.ravel()[px]], rays, floor, X, count, cfg)
                continue
        if len(ok) < cfg.plane_min_valid * len(px):
            continue
        # All hypotheses at once: planes through random point triples, scored by their inliers.
        a, b, c = X[np.stack([rng.choice(len(X), 3, replace=False) for _ in range(cfg.plane_iterations)])
                    ].transpose(1, 0, 2)
        normals = np.cross(b - a, c - a)
        norm = np.linalg.norm(normals, axis=1)
        normals /= np.where(norm < 1e-9, 1.0, norm)[:, None]
        d = np.einsum("ij,ij->i", normals, a)
        counts = np.sum(np.abs(X @ normals.T - d) <= cfg.plane_tol * X[:, 2:3], axis=0)
        counts[norm < 1e-9] = 0  # degenerate triples
        best = int(np.argmax(counts))  # the first hypothesis with the most inliers
        if counts[best] < need:
            continue
        inl = np.abs(X @ normals[best] - d[best]) <= cfg.plane_tol * X[:, 2]
        c0 = X[inl].mean(axis=0)
        n = np.linalg.svd(X[inl] - c0, full_matrices=False)[2][2]
        _fill(out, conf, px[~valid.ravel()[px]], rays, (n, float(n @ c0)), X, int(counts[best]), cfg)
    return out.astype(np.float32), conf.astype(np.float32)


def _fill(depth: np.ndarray, conf: np.ndarray, holes: np.ndarray, rays: np.ndarray, plane: tuple[np.ndarray, float],
          X: np.ndarray, inliers: int, cfg: StereoConfig) -> None:
    """Give the flat pixel indices ``holes`` the depth of ``plane`` (n . X = d, camera
    coordinates) where it lies ahead, up to ``fill_max_factor`` times the segment's farthest
    depth (of its points ``X``), with the fit's inlier share times ``fill_confidence``."""
    n, d = plane
    with np.errstate(divide="ignore", invalid="ignore"):
        z = d / (rays.reshape(-1, 3)[holes] @ n)  # rays have z = 1: depth along the optical axis
    good = np.isfinite(z) & (z > 0) & (z <= cfg.fill_max_factor * float(np.max(X[:, 2])))
    depth.ravel()[holes[good]] = z[good]
    conf.ravel()[holes[good]] = cfg.fill_confidence * inliers / len(X)
