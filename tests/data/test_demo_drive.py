"""The synthetic demo drive: determinism and consistency of its ground truth."""

from __future__ import annotations

import json
import math
from pathlib import Path

import cv2
import numpy as np

from data.demo_drive import PATH_LENGTH_M, DriveConfig, generate_version, path_pose
from data.scene import site_changes
from perception.labels import Label


def _frame(folder: Path, i: int) -> dict:
    stem = folder / f"frame-{i:06d}"
    return {
        "rgb": cv2.imread(f"{stem}.color.png"),
        "depth": cv2.imread(f"{stem}.depth.png", cv2.IMREAD_UNCHANGED).astype(np.float64) / 1000.0,
        "label": cv2.imread(f"{stem}.label.png", cv2.IMREAD_UNCHANGED),
        "floor": cv2.imread(f"{stem}.floor.png", cv2.IMREAD_UNCHANGED),
        "world_from_cam": np.loadtxt(f"{stem}.pose.txt"),
    }


def _unproject(depth: np.ndarray, K: np.ndarray, world_from_cam: np.ndarray) -> np.ndarray:
    """(H, W, 3) world points of every pixel centre (COLMAP convention: centres at +0.5)."""
    h, w = depth.shape
    u, v = np.meshgrid(np.arange(w) + 0.5, np.arange(h) + 0.5)
    cam = np.stack([(u - K[0, 2]) / K[0, 0] * depth, (v - K[1, 2]) / K[1, 1] * depth, depth], axis=-1)
    return cam @ world_from_cam[:3, :3].T + world_from_cam[:3, 3]


def _project(points_world: np.ndarray, K: np.ndarray, world_from_cam: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    cam_from_world = np.linalg.inv(world_from_cam)
    cam = points_world @ cam_from_world[:3, :3].T + cam_from_world[:3, 3]
    z = cam[..., 2]
    uv = (cam @ K.T)[..., :2] / z[..., None]
    return uv, z


def test_same_seed_same_drive_other_seed_other_textures(tmp_path):
    cfg = DriveConfig(frames=3, width=96, height=72, workers=1)
    a = generate_version(cfg, "v1", tmp_path / "a")
    b = generate_version(cfg, "v1", tmp_path / "b")
    generate_version(DriveConfig(**{**cfg.__dict__, "seed": cfg.seed + 1}), "v1", tmp_path / "c")
    for i in range(3):
        for kind in ("color", "depth", "label"):
            name = f"frame-{i:06d}.{kind}.png"
            assert (tmp_path / "a" / name).read_bytes() == (tmp_path / "b" / name).read_bytes(), name
        fa, fc = _frame(tmp_path / "a", i), _frame(tmp_path / "c", i)
        assert np.mean(np.abs(fa["rgb"].astype(int) - fc["rgb"].astype(int))) > 5  # new textures
        # ... on the same geometry (the pose differs only by the seeded wobble of < 1 degree).
        assert np.mean(fa["label"] == fc["label"]) > 0.95
    assert a["frames"] == b["frames"]


def test_gt_depth_reprojects_between_frames_within_a_pixel(small_drive):
    folder = small_drive / "v1"
    K = np.loadtxt(folder / "camera-intrinsics.txt")
    f0, f1 = _frame(folder, 2), _frame(folder, 3)
    X = _unproject(f0["depth"], K, f0["world_from_cam"])
    uv1, z1 = _project(X, K, f1["world_from_cam"])
    h, w = f0["depth"].shape
    col, row = np.floor(uv1[..., 0]).astype(int), np.floor(uv1[..., 1]).astype(int)
    inside = (z1 > 0.1) & (col >= 0) & (col < w) & (row >= 0) & (row < h) & (f0["depth"] > 0)
    d1 = np.zeros_like(z1)
    d1[inside] = f1["depth"][row[inside], col[inside]]
    visible = inside & (np.abs(d1 - z1) < 0.01 * z1 + 0.003)  # not occluded in frame 1
    assert visible.sum() > 0.5 * h * w
    # Back from frame 1 with frame 1's own depth, then into frame 0: the round trip lands on
    # the pixel it started from (to within the mm quantisation of the depth PNG).
    X1 = _unproject(f1["depth"], K, f1["world_from_cam"])[row[visible], col[visible]]
    uv0, _ = _project(X1, K, f0["world_from_cam"])
    u, v = np.meshgrid(np.arange(w) + 0.5, np.arange(h) + 0.5)
    err = np.hypot(uv0[:, 0] - u[visible], uv0[:, 1] - v[visible])
    assert np.median(err) < 0.75 and np.percentile(err, 95) < 1.0
    # And the labels agree where the pixel is seen in both frames.
    assert np.mean(f0["label"][visible] == f1["label"][row[visible], col[visible]]) > 0.99


def test_floor_mask_and_labels_match_the_geometry(small_drive):
    folder = small_drive / "v1"
    K = np.loadtxt(folder / "camera-intrinsics.txt")
    drive = json.loads((folder / "drive.json").read_text())
    for i in (0, 20, 47):
        f = _frame(folder, i)
        X = _unproject(f["depth"], K, f["world_from_cam"])
        floor = f["floor"] == 255
        assert np.array_equal(floor, f["label"] == Label.FLOOR)
        assert 0.2 < floor.mean() < 0.8
        assert np.abs(X[floor][:, 2]).max() < 0.01  # floor pixels lie on z = 0
        ceiling = f["label"] == Label.CEILING
        if ceiling.any():
            assert np.abs(X[ceiling][:, 2] - 2.8).max() < 0.01
        assert abs(f["world_from_cam"][2, 3] - drive["config"]["camera_height_m"]) < 1e-9


def test_picture_is_flat_on_its_wall(small_drive):
    folder = small_drive / "v1"
    K = np.loadtxt(folder / "camera-intrinsics.txt")
    f = _frame(folder, 0)  # looking down the corridor at the T-junction's far wall
    picture = f["label"] == Label.PICTURE
    assert picture.sum() > 100
    X = _unproject(f["depth"], K, f["world_from_cam"])[picture]
    assert np.abs(X[:, 0] - 7.98).max() < 0.01  # 2 cm in front of the wall at x = 8
    assert X[:, 2].min() > 0.85 and X[:, 2].max() < 1.75


def test_forward_vp_is_where_the_path_ahead_projects(small_drive):
    folder = small_drive / "v1"
    K = np.loadtxt(folder / "camera-intrinsics.txt")
    drive = json.loads((folder / "drive.json").read_text())
    checked = 0
    for rec in drive["frames"]:
        s = rec["timestamp"] * drive["config"]["speed_m_s"]
        pos, heading = path_pose(s)
        ahead_pos, ahead_heading = path_pose(s + 2.0)
        if not (math.isclose(heading, ahead_heading) and s + 2.0 <= PATH_LENGTH_M):
            continue  # only on straight parts does a point ahead lie in the driving direction
        world_from_cam = np.linalg.inv(np.vstack([rec["cam_from_world"], [0, 0, 0, 1]]))
        point = np.array([ahead_pos[0], ahead_pos[1], drive["config"]["camera_height_m"]])
        uv, _ = _project(point[None], K, world_from_cam)
        # A point 2 m ahead at camera height projects 0.3 m * 0 offset: on the VP ray exactly.
        assert np.hypot(*(uv[0] - rec["vp_forward_px"])) < 1e-6
        checked += 1
    assert checked >= 8


def test_obstacle_in_path_truth(small_drive):
    v1 = json.loads((small_drive / "v1" / "drive.json").read_text())
    v2 = json.loads((small_drive / "v2" / "drive.json").read_text())
    flags = [f["obstacle_in_path"] for f in v1["frames"]]
    assert 0.2 < np.mean(flags) < 0.7  # both classes are well represented
    last = v1["frames"][-1]
    assert last["obstacle_in_path"] and last["in_path_objects"] == ["desk_1"] and last["sparse"]
    # In v2 the moved box stands ahead at the start of the drive: a solid obstacle.
    early = [f for f in v2["frames"][:4] if "box_1" in f["in_path_objects"]]
    assert early and not any(f["sparse"] for f in early)
    assert not any("box_1" in f["in_path_objects"] for f in v1["frames"])  # v1: the box stands aside
    assert not any("picture" in name for f in v1["frames"] + v2["frames"] for name in f["in_path_objects"])
    # The labels.csv form agrees with drive.json.
    rows = (small_drive / "v1" / "labels.csv").read_text().splitlines()
    assert rows[0] == "image,obstacle,sparse"
    assert [int(r.split(",")[1]) for r in rows[1:]] == [int(x) for x in flags]


def test_site_changes_between_versions(small_drive):
    site = json.loads((small_drive / "site.json").read_text())
    changes = {c["object"]: c["change"] for c in site["changes"]}
    assert changes == {"box_1": "moved", "bin_2": "removed", "chair_1": "moved", "box_3": "added",
                       "chair_2": "added"}
    truth = ("footprint_from", "footprint_to", "observed", "expected")
    assert [{k: v for k, v in c.items() if k not in truth} for c in site["changes"]] == site_changes("v1", "v2")
    # Every change of the demo stands where both drives look: a detector can see each as it is.
    for c in site["changes"]:
        for place, seen in c["observed"].items():
            assert seen["observed"] and seen["seen"] > 0.3 and seen["looked_other"] > 0.3, (c["object"], place)
    assert {c["object"]: c["expected"] for c in site["changes"]} == changes
    v1 = {o["name"] for o in json.loads((small_drive / "v1" / "drive.json").read_text())["objects"]}
    v2 = {o["name"] for o in json.loads((small_drive / "v2" / "drive.json").read_text())["objects"]}
    assert v1 - v2 == {"bin_2"} and v2 - v1 == {"box_3", "chair_2"}
    for name in v2:
        assert (small_drive / "v2" / "meshes" / f"{name}.ply").exists()
