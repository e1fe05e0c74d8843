"""The depth and fuse stages on a short drive, and `mapreview export` of the result: GLB with
one node per label, Y up and metric; PLY with the label field; no overwriting; no paths outside
the viewer's folder."""

from __future__ import annotations

import json

import numpy as np
import pytest
from drives import ingest_first_frames  # tests/support/drives.py

from backend.cli import main
from backend.errors import MapreviewError
from backend.export import export_map, matte_mesh
from backend.workspace import Workspace
from perception.labels import Label


@pytest.fixture(scope="module")
def fused_ws(small_drive, tmp_path_factory):
    ws = tmp_path_factory.mktemp("fused") / "ws"
    ingest_first_frames(small_drive, ws, 14)
    assert main(["--workspace", str(ws), "process", "s", "v1"]) == 0
    return ws


def _posed(ws) -> int:
    """Frames the pose stage registered: 14, or fewer when it left out frames SfM posed off the path."""
    store = Workspace(ws).store()
    with store.reader() as con:
        n = con.execute("SELECT count(*) FROM frames WHERE registered").fetchone()[0]
    assert n >= 10
    return n


def test_depth_and_fuse_stages_store_the_map(fused_ws):
    import open3d as o3d
    from plyfile import PlyData

    store = Workspace(fused_ws).store()
    with store.reader() as con:
        depth = con.execute("SELECT count(*), avg(valid_fraction), min(width), max(width) FROM depth_maps").fetchone()
        row = con.execute("SELECT voxel_m, frames, vertices, faces, points, mesh_path, cloud_path, seen_path, labels "
                          "FROM maps").fetchone()
    posed = _posed(fused_ws)
    assert depth[0] == posed and depth[1] > 0.5 and depth[2] == depth[3] == 320  # measured 0.67-0.8 (SfM varies)
    voxel, frames, n_vertices, n_faces, n_points, mesh_path, cloud_path, seen_path, labels = row
    assert 0.005 <= voxel <= 0.05 and frames == posed and n_vertices > 1000 and n_faces > 1000
    vdir = Workspace(fused_ws).version_dir("s", "v1")
    mesh = o3d.io.read_triangle_mesh(str(vdir / mesh_path))
    assert len(mesh.vertices) == n_vertices and len(mesh.triangles) == n_faces
    ply = PlyData.read(str(vdir / cloud_path))
    assert len(ply["vertex"]) == n_points == n_vertices  # the cloud is the mesh's vertices
    assert {"label", "confidence"} <= set(ply["vertex"].data.dtype.names)
    # The floor is at z = 0 and labelled so.
    v = ply["vertex"].data
    floor = v["label"] == 1
    assert json.loads(labels)["floor"] > 0 and np.median(np.abs(v["z"][floor])) < 0.02  # the 3 cm floor band
    seen = np.load(vdir / seen_path)
    assert seen["ptr"][-1] == len(seen["frames"]) and len(seen["ptr"]) == n_vertices + 1
    assert set(np.unique(seen["frames"])) <= set(range(14)) and np.all(np.diff(seen["ptr"]) >= 0)


def test_export_glb_has_label_nodes_y_up_and_metres(fused_ws, tmp_path, capsys):
    import trimesh

    out = tmp_path / "map.glb"
    assert main(["--workspace", str(fused_ws), "export", "s", "v1", "--format", "glb", "--out", str(out)]) == 0
    scene = trimesh.load(out)
    names = set(scene.geometry)
    assert "floor" in names and names <= {"floor", "wall", "obstacle", "other"}
    floor = scene.geometry["floor"]
    assert np.median(np.abs(floor.vertices[:, 1])) < 0.02  # the floor (z = 0) is y = 0 in glTF
    assert np.median(floor.vertex_normals[:, 1]) > 0.5  # and faces +Y (stereo noise: 0.69-0.95 seen; Z up would give 0)
    extent = scene.bounds[1] - scene.bounds[0]
    assert 1.0 < extent.max() < 30  # metres: 14 frames, 0.29 m apart, in a corridor
    assert scene.metadata["site"] == "s" and scene.metadata["version"] == "v1"
    sidecar = json.loads((tmp_path / "map.glb.json").read_text())
    # Every registered frame (SfM leaves out one now and then whose pose jumps off the path: see
    # reconstruction.posing.off_path), its camera at the robot's height: y = 0.3 in glTF's frame.
    assert len(sidecar["frames"]) == _posed(fused_ws) and "Y up" in sidecar["coordinate_frame"]
    heights = np.array([f["world_from_cam"][1][3] for f in sidecar["frames"]])
    assert np.median(heights) == pytest.approx(0.3, abs=0.03) and np.all(np.abs(heights - 0.3) < 0.3)
    # The drive's given K (camera-intrinsics.txt) is a fixed pinhole camera, with its own parameters.
    assert {(f["camera_model"], len(f["camera_params"])) for f in sidecar["frames"]} == {("PINHOLE", 4)}
    # Never overwritten unless asked.
    assert main(["--workspace", str(fused_ws), "export", "s", "v1", "--format", "glb", "--out", str(out)]) == 2
    assert "already exists" in capsys.readouterr().err
    assert main(["--workspace", str(fused_ws), "export", "s", "v1", "--format", "glb", "--out", str(out),
                 "--force", "--labels", "floor"]) == 0
    assert set(trimesh.load(out).geometry) == {"floor"}


def test_export_ply_has_the_label_field(fused_ws, tmp_path):
    import open3d as o3d
    from plyfile import PlyData

    files = export_map(Workspace(fused_ws), "s", "v1", "ply", tmp_path / "map.ply")
    assert [f.name for f in files] == ["map.ply", "map.points.ply", "map.ply.json"]
    mesh = o3d.io.read_triangle_mesh(str(files[0]))
    assert len(mesh.triangles) > 1000 and mesh.has_vertex_colors()
    for f in files[:2]:
        data = PlyData.read(str(f))["vertex"].data
        assert data["label"].dtype == np.uint8 and set(np.unique(data["label"])) <= {0, 1, 2, 4}
        assert np.all((data["confidence"] >= 0) & (data["confidence"] <= 1))


def test_export_las_and_laz_read_back_as_the_stored_cloud(fused_ws, tmp_path, capsys):
    """LAS 1.4 and LAZ, read back with laspy: every point of the stored cloud at 0.1 mm, its
    colour, its label as the ASPRS class of the table, its confidence; the header names the map."""
    import laspy

    from backend.las_export import CLASSIFICATION
    from backend.plyio import read_ply

    ws = Workspace(fused_ws)
    store = ws.store()
    with store.reader() as con:
        vid = store.require_version(con, "s", "v1")
        cloud_path = con.execute("SELECT cloud_path FROM maps WHERE version_id = ?", [vid]).fetchone()[0]
    cloud = read_ply(ws.version_dir("s", "v1") / cloud_path)
    for fmt in ("las", "laz"):
        assert main(["--workspace", str(fused_ws), "export", "s", "v1", "--format", fmt, "--out",
                     str(tmp_path / f"{fmt}.{fmt}")]) == 0
        las = laspy.read(str(tmp_path / f"{fmt}.{fmt}"))
        assert las.header.version.minor == 4 and las.header.point_format.id == 7
        assert las.header.system_identifier.rstrip("\x00") == "mapreview s/v1" and las.header.creation_date
        assert las.header.point_count == len(cloud.xyz)
        xyz = np.c_[las.x, las.y, las.z]
        assert np.abs(xyz - cloud.xyz).max() < 0.0001  # the 0.1 mm grid (float32 map coordinates)
        assert np.array_equal(np.c_[las.red, las.green, las.blue] // 257, cloud.rgb)
        codes = np.array([CLASSIFICATION[Label(int(v))] for v in cloud.labels], np.uint8)
        assert np.array_equal(np.asarray(las.classification), codes) and len(np.unique(codes)) >= 3
        assert np.allclose(las.confidence, cloud.confidence)
    sidecar = json.loads((tmp_path / "laz.laz.json").read_text())
    assert sidecar["points"] == len(cloud.xyz) and sidecar["classification"]["2"].startswith("floor")
    assert (tmp_path / "laz.laz").stat().st_size < 0.5 * (tmp_path / "las.las").stat().st_size
    # Decimated, and only some labels.
    assert main(["--workspace", str(fused_ws), "export", "s", "v1", "--format", "las", "--out",
                 str(tmp_path / "floor.las"), "--labels", "floor", "--max-points", "5000"]) == 0
    small = laspy.read(str(tmp_path / "floor.las"))
    assert 4000 < small.header.point_count <= 5000 and set(np.unique(small.classification)) == {2}


def test_export_e57_reads_back_with_its_scans_images_and_poses(fused_ws, tmp_path):
    """E57, read back with pye57: one scan per label holding exactly the stored cloud's points of
    that label with their colours, and one pinhole image per registered frame: its JPEG, its K
    and its camera-to-map pose."""
    import cv2
    import pye57
    from scipy.spatial.transform import Rotation

    from backend.plyio import read_ply
    from reconstruction.sfm import camera_matrix

    ws = Workspace(fused_ws)
    store = ws.store()
    with store.reader() as con:
        vid = store.require_version(con, "s", "v1")
        cloud_path = con.execute("SELECT cloud_path FROM maps WHERE version_id = ?", [vid]).fetchone()[0]
        frames = con.execute("SELECT idx, image_path, cam_from_world, camera_model, camera_params FROM frames "
                             "WHERE version_id = ? AND registered ORDER BY idx", [vid]).fetchall()
    cloud = read_ply(ws.version_dir("s", "v1") / cloud_path)
    files = export_map(ws, "s", "v1", "e57", tmp_path / "map.e57")
    assert [f.name for f in files] == ["map.e57", "map.e57.json"]
    e57 = pye57.E57(str(files[0]))
    names = [e57.data3d[i]["name"].value() for i in range(e57.scan_count)]
    assert set(names) == {Label(int(v)).name.lower() for v in np.unique(cloud.labels)}
    for i, name in enumerate(names):
        scan = e57.read_scan(i, colors=True)
        mine = cloud.labels == int(Label[name.upper()])
        assert len(scan["cartesianX"]) == mine.sum()
        assert np.allclose(np.c_[scan["cartesianX"], scan["cartesianY"], scan["cartesianZ"]], cloud.xyz[mine], atol=1e-6)
        assert np.array_equal(np.c_[scan["colorRed"], scan["colorGreen"], scan["colorBlue"]], cloud.rgb[mine])
    images = e57.root["images2D"]
    assert images.childCount() == len(frames) >= 10
    for k in (0, len(frames) - 1):
        idx, path, pose, model, params = frames[k]
        node = images[k]
        pin = node["pinholeRepresentation"]
        blob = pin["jpegImage"]
        buf = np.zeros(blob.byteCount(), np.uint8)
        blob.read(buf, 0, len(buf))
        own = cv2.imread(str(ws.version_dir("s", "v1") / path))
        assert cv2.imdecode(buf, cv2.IMREAD_COLOR).shape == own.shape == (pin["imageHeight"].value(),
                                                                             pin["imageWidth"].value(), 3)
        K = camera_matrix(model, params)
        assert pin["focalLength"].value() / pin["pixelWidth"].value() == pytest.approx(K[0, 0])
        assert (pin["principalPointX"].value(), pin["principalPointY"].value()) == pytest.approx((K[0, 2], K[1, 2]))
        q = [node["pose"]["rotation"][c].value() for c in "xyzw"]
        t = [node["pose"]["translation"][c].value() for c in "xyz"]
        T = np.asarray(pose, float).reshape(3, 4)
        assert np.allclose(Rotation.from_quat(q).as_matrix(), T[:, :3].T, atol=1e-9)
        assert np.allclose(t, -T[:, :3].T @ T[:, 3], atol=1e-9)
    e57.close()


def test_export_refuses_paths_outside_the_viewer_folder_and_missing_maps(fused_ws, small_drive, tmp_path):
    root = tmp_path / "exports"
    root.mkdir()
    with pytest.raises(MapreviewError, match="exports go inside"):
        export_map(Workspace(fused_ws), "s", "v1", "glb", root / ".." / "escape.glb", root=root)
    assert not (tmp_path / "escape.glb").exists()
    assert export_map(Workspace(fused_ws), "s", "v1", "glb", root / "ok.glb", root=root)[0].exists()
    with pytest.raises(MapreviewError, match="unknown export format"):
        export_map(Workspace(fused_ws), "s", "v1", "obj", root / "x.obj")
    with pytest.raises(MapreviewError, match="unknown version|no version|not found"):
        export_map(Workspace(fused_ws), "s", "v9", "glb", root / "x.glb")
    for fmt in ("glb", "las", "e57"):  # a folder that is not there is not made up
        with pytest.raises(MapreviewError, match="no such folder"):
            export_map(Workspace(fused_ws), "s", "v1", fmt, tmp_path / "missing" / f"x.{fmt}")
    assert not (tmp_path / "missing").exists()


def test_depth_stage_with_a_depth_anything_model(fused_ws, tmp_path):
    """The model path end to end: a tiny ONNX model with Depth Anything V2's signature, its output
    fitted to each frame's SfM points (runs last: it replaces the fixture's depth maps)."""
    from tiny_onnx import depth_anything

    from backend.depth import DepthConfig, read_depth_png
    from backend.pipeline import process

    model = depth_anything(tmp_path / "tiny-depth-anything.onnx")
    results = process(Workspace(fused_ws), "s", "v1", configs={"depth": DepthConfig(backend="depth-anything-v2",
                                                                                   model=str(model))}, until="depth")
    summary = results["depth"]
    assert summary["backend"] == "depth-anything-v2" and summary["with_depth"] + summary["failed"] == _posed(fused_ws)
    assert summary["with_depth"] >= 10
    store = Workspace(fused_ws).store()
    with store.reader() as con:
        rows = con.execute("SELECT depth_path, width, height FROM depth_maps").fetchall()
    depth = read_depth_png(Workspace(fused_ws).version_dir("s", "v1") / rows[0][0])
    assert depth.shape == (rows[0][2], rows[0][1]) and np.nanmin(depth) > 0


def test_export_simplified_to_a_face_budget(fused_ws, tmp_path):
    import trimesh

    full = trimesh.load(export_map(Workspace(fused_ws), "s", "v1", "glb", tmp_path / "full.glb")[0])
    out = export_map(Workspace(fused_ws), "s", "v1", "glb", tmp_path / "small.glb", max_faces=2000)
    small = trimesh.load(out[0])
    faces = sum(len(g.faces) for g in small.geometry.values())
    assert 1200 <= faces <= 2000 < sum(len(g.faces) for g in full.geometry.values())  # at most the budget
    assert set(small.geometry) == set(full.geometry)  # every label keeps its node
    from scipy.spatial import cKDTree

    def vertices(scene):
        return np.vstack([g.vertices for g in scene.geometry.values()])

    gap, _ = cKDTree(vertices(full)).query(vertices(small))
    assert gap.max() < 1e-5  # each kept vertex is one of the map's own (its label and colour with it)
    area = sum(g.area for g in small.geometry.values()) / sum(g.area for g in full.geometry.values())
    # The surface stays (coarser): nearly all of the full map lies close to the simplified one.
    # (Its area is no measure of that: vertex clustering drops slivers and bridges gaps, and the
    # ratio went 0.83-1.38 over SfM runs of this 14-frame map, 0.76 with the seeded run of today.)
    near = _share_near(full, small, 0.02)
    print(f"\nsimplified to {faces} faces: area ratio {area:.3f}, {near:.1%} of the map within 2 % of its size")
    assert near > 0.95 and 0.5 < area < 1.5
    sidecar = json.loads(out[-1].read_text())
    assert sidecar["faces"] == faces and sidecar["faces_fused"] > 2000
    with pytest.raises(MapreviewError, match="at least 100 faces"):
        export_map(Workspace(fused_ws), "s", "v1", "glb", tmp_path / "tiny.glb", max_faces=10)


def test_matte_mesh_is_a_non_metallic_double_sided_glb_with_linear_vertex_colours():
    xyz = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0]], float)
    rgb = np.array([[255, 0, 0], [128, 128, 128], [0, 0, 0]], np.uint8)
    glb = matte_mesh(xyz, np.array([[0, 1, 2]]), np.tile([0.0, 0.0, 1.0], (3, 1)), rgb).export(file_type="glb")
    n = int.from_bytes(glb[12:16], "little")
    tree = json.loads(glb[20:20 + n])
    (material,) = tree["materials"]
    assert material["pbrMetallicRoughness"]["metallicFactor"] == 0.0  # glTF's default, 1, renders it black
    assert material["pbrMetallicRoughness"]["roughnessFactor"] == 1.0 and material["doubleSided"] is True
    colour = tree["accessors"][tree["meshes"][0]["primitives"][0]["attributes"]["COLOR_0"]]
    view = tree["bufferViews"][colour["bufferView"]]
    start = 20 + n + 8 + view.get("byteOffset", 0) + colour.get("byteOffset", 0)
    values = np.frombuffer(glb[start:start + 12], np.uint8).reshape(3, 4)
    assert values[:, :3].tolist() == [[255, 0, 0], [55, 55, 55], [0, 0, 0]]  # sRGB 128 is linear 0.216


def test_eval_fusion_measures_a_short_drive(small_drive, tmp_path, capsys):
    # `mapreview eval fusion` end to end (our poses, depth and labels against the drive's
    # ground truth) on the first 10 frames of the 320x240 drive: the keys DESIGN.md lists, and
    # figures near those of the full 640x480 drive (RESULTS.md: 1.4-1.5 cm, 89-90 %, floor 99 %; this
    # 320x240 drive is not refined, its images being no wider than the depth maps).
    out = tmp_path / "fusion.json"
    assert main(["eval", "fusion", str(small_drive / "v1"), "--limit", "10", "--json", str(out)]) == 0
    r = json.loads(out.read_text())
    assert {"frames", "accuracy_median_m", "completeness_5cm", "label_accuracy"} <= set(r)
    assert r["frames"] == 10 and r["registered"] == 10
    assert r["accuracy_median_m"] < 0.03 and r["completeness_5cm"] > 0.75
    assert r["fusion_check_median_m"] < 0.005  # the ground truth through our TSDF reproduces the meshes
    assert r["camera_rotation_error_deg"] < 0.5  # our cameras turned onto the truth's (demo v1: 0.15 deg)
    assert 0.005 < r["voxel_gt_m"] < 0.02  # the voxel in the ground truth's metres (the median depth / 150)
    assert r["label_accuracy"]["floor"] > 0.99  # 97.0-98.8 % in three unseeded runs; seeded 99.9 %
    # The depth maps themselves, stereo's pixels and the filled ones apart (one run: 43 % of the
    # true pixels kept at a 1.1 % median AbsRel, 37 % filled at 1.6 %).
    kept, filled = r["depth_maps"]["kept"], r["depth_maps"]["filled"]
    assert kept["coverage"] > 0.3 and kept["abs_rel_median"] < 0.02 and kept["within_5cm"] > 0.6
    assert filled["coverage"] > 0.2 and filled["abs_rel_median"] < 0.03
    assert kept["coverage"] + filled["coverage"] <= 1.0
    out = capsys.readouterr().out
    assert "accuracy" in out and "depth maps, filled" in out


def _sweep_frame_6(drive, images: dict[int, str], cache, stereo, lens: list) -> np.ndarray:
    """Frame 6's raw depth from the depth stage's first pass (``backend.depth._sweep_frame``) at
    160x120, its neighbours among frames 2-11 of the 320x240 ``drive`` (true poses); ``images``:
    the frames' paths, ``lens``: the camera as the store gives it (model, params, 320, 240)."""
    from dataclasses import asdict

    from backend.depth import _sweep_frame
    from reconstruction.depth import StereoConfig, scale_intrinsics, select_neighbours

    poses = {i: np.linalg.inv(np.loadtxt(drive / f"frame-{i:06d}.pose.txt"))[:3] for i in range(2, 12)}
    nb = select_neighbours(6, poses, 3.0, StereoConfig())
    cache.mkdir()
    job = {"idx": 6, "path": images[6], "size": [160, 120], "cache": str(cache), "stereo": asdict(stereo),
           "lens": lens, "K": scale_intrinsics(np.loadtxt(drive / "camera-intrinsics.txt"), 0.5).tolist(),
           "pose": poses[6].tolist(), "near": 0.4, "far": 10.0, "neighbours": nb,
           "neighbour_paths": [images[j] for j in nb], "neighbour_poses": [poses[j].tolist() for j in nb]}
    assert "error" not in _sweep_frame(job)
    return np.load(cache / "raw-6.npz")["depth"]


def _truth_6(drive) -> np.ndarray:
    """Frame 6's true depth (metres) area-averaged to 160x120."""
    import cv2

    truth = cv2.imread(str(drive / "frame-000006.depth.png"), cv2.IMREAD_UNCHANGED).astype(np.float32) / 1000
    return cv2.resize(truth, (160, 120), interpolation=cv2.INTER_AREA)


def test_depth_stage_refines_up_to_refine_width(small_drive, tmp_path):
    # Frame 6 of the 320x240 drive swept at 160 px, refined at most at refine_width: not at all
    # at the sweep's own width (so a 1920 px video is refined at 640 px, not at 1920).
    import cv2

    from reconstruction.depth import (
        StereoConfig,
        plane_sweep,
        scale_intrinsics,
        select_neighbours,
    )

    drive = small_drive / "v1"
    poses = {i: np.linalg.inv(np.loadtxt(drive / f"frame-{i:06d}.pose.txt"))[:3] for i in range(2, 12)}
    paths = {i: str(drive / f"frame-{i:06d}.color.png") for i in poses}
    K_image = np.loadtxt(drive / "camera-intrinsics.txt")
    K = scale_intrinsics(K_image, 0.5)
    nb = select_neighbours(6, poses, 3.0, StereoConfig())
    lens = ["PINHOLE", K_image[[0, 1, 0, 1], [0, 1, 2, 2]].tolist(), 320, 240]

    def stage_depth(refine_width: int) -> np.ndarray:
        return _sweep_frame_6(drive, paths, tmp_path / str(refine_width),
                              StereoConfig(width=160, refine_width=refine_width), lens)

    def grey(i):
        img = cv2.resize(cv2.imread(paths[i]), (160, 120), interpolation=cv2.INTER_AREA)
        return cv2.cvtColor(img, cv2.COLOR_BGR2GRAY).astype(np.float32)

    swept, _ = plane_sweep(grey(6), K, poses[6], [grey(j) for j in nb], [poses[j] for j in nb], 0.4, 10.0,
                           StereoConfig(width=160))
    at = {w: stage_depth(w) for w in (160, 240, 320)}
    ok = np.isfinite(swept)
    assert all(np.array_equal(np.isfinite(d), ok) for d in at.values())
    assert np.array_equal(at[160][ok], swept[ok])  # no refinement at the sweep's width
    assert not np.array_equal(at[240][ok], swept[ok]) and not np.array_equal(at[240][ok], at[320][ok])
    truth = _truth_6(drive)
    err = {k: np.median(np.abs(d[ok] - truth[ok]) / truth[ok]) for k, d in [("swept", swept), *at.items()]}
    assert err[320] < 0.9 * err["swept"]  # measured: 1.97 -> 1.63 % (at 240 px: 1.93 %)


def test_depth_stage_sees_through_the_lens(small_drive, tmp_path):
    # Frames 2-11 of the 320x240 drive filmed through a barrel lens (SIMPLE_RADIAL, k = -0.1:
    # ~6 px at the corners): the stage's stereo undistorts them and its depth is of the pinhole
    # image, as good as from the undistorted frames; taking them for pinhole frames is not.
    import cv2

    from reconstruction.depth import StereoConfig
    from reconstruction.lens import Lens, to_camera

    drive = small_drive / "v1"
    K = np.loadtxt(drive / "camera-intrinsics.txt")
    lens = Lens("SIMPLE_RADIAL", (K[0, 0], K[0, 2], K[1, 2], -0.1), 320, 240)
    pinhole = Lens("SIMPLE_RADIAL", (K[0, 0], K[0, 2], K[1, 2], 0.0), 320, 240)
    paths = {}
    for i in range(2, 12):
        paths[i] = str(tmp_path / f"lens-{i}.png")
        cv2.imwrite(paths[i], to_camera(cv2.imread(str(drive / f"frame-{i:06d}.color.png")), lens, cv2.INTER_CUBIC))

    def stage_depth(name: str, lens: Lens, images: dict[int, str]) -> np.ndarray:
        return _sweep_frame_6(drive, images, tmp_path / name, StereoConfig(width=160, refine=False),
                              [lens.model, list(lens.params), 320, 240])

    truth = _truth_6(drive)
    u, v = np.meshgrid(np.arange(160) - 79.5, np.arange(120) - 59.5)
    outer = np.hypot(u, v) > 50  # the outer pixels, which the lens moves most

    def error(depth: np.ndarray) -> float:
        ok = np.isfinite(depth) & outer
        return float(np.median(np.abs(depth[ok] - truth[ok]) / truth[ok]))

    original = {i: str(drive / f"frame-{i:06d}.color.png") for i in range(2, 12)}
    err = {"original": error(stage_depth("original", pinhole, original)),
           "undistorted": error(stage_depth("undistorted", lens, paths)),
           "ignored": error(stage_depth("ignored", pinhole, paths))}
    # measured: 1.61 % from the original frames, 1.70 % undistorted, 3.25 % with the lens ignored
    assert err["undistorted"] < 1.2 * err["original"] and err["ignored"] > 1.5 * err["undistorted"]


def test_fusion_reads_images_and_labels_in_the_depth_maps_pinhole_image(tmp_path):
    # A 64x48 camera with a barrel lens: a bright pixel and an obstacle label where the camera
    # saw a ray come to the fuse stage where the depth map's pinhole K puts that ray.
    import cv2
    import pycolmap

    from backend.depth import write_depth_png
    from backend.fuse import load_frames
    from reconstruction.depth import scale_intrinsics

    lens = ("SIMPLE_RADIAL", [60.0, 31.5, 23.5, -0.4], 64, 48)
    ray = np.array([0.45, 0.35, 1.0])
    seen = pycolmap.Camera(model=lens[0], width=64, height=48, params=lens[1]).img_from_cam(ray[None])[0]
    u, v = np.round(seen).astype(int)
    K = scale_intrinsics(np.array([[60.0, 0, 31.5], [0, 60.0, 23.5], [0, 0, 1]]), 0.5)  # depth maps at 32x24
    at = np.round(K[:2, :2] @ ray[:2] + K[:2, 2]).astype(int)
    assert np.abs((seen + 0.5) / 2 - 0.5 - at).min() > 1.3  # the lens moves it by 1.4-1.8 px at 32 px
    image, labels = np.zeros((48, 64, 3), np.uint8), np.zeros((48, 64), np.uint8)
    image[v - 1:v + 2, u - 1:u + 2] = 255
    labels[v - 1:v + 2, u - 1:u + 2] = 4
    cv2.imwrite(str(tmp_path / "frame.png"), image)
    cv2.imwrite(str(tmp_path / "labels.png"), labels)
    write_depth_png(tmp_path / "depth.png", np.full((24, 32), 2.0, np.float32))
    cv2.imwrite(str(tmp_path / "conf.png"), np.full((24, 32), 255, np.uint8))
    row = (0, "frame.png", np.eye(4)[:3].ravel().tolist(), "depth.png", 0.001, "conf.png", 32, 24,
           K.ravel().tolist(), "labels.png", *lens)
    (frame,), notes = load_frames(tmp_path, [row], with_labels=True)
    assert not notes
    brightest = np.unravel_index(np.argmax(frame.color[..., 0]), frame.color.shape[:2])
    assert (brightest[1], brightest[0]) == tuple(at)
    assert frame.labels[at[1], at[0]] == 4 and (frame.labels == 4).sum() <= 4


def _share_near(full, small, fraction: float) -> float:
    """The share of ``full``'s surface (20 000 even samples) within ``fraction`` of its bounding
    box's diagonal of ``small``'s surface (200 000 samples): what a simplification kept."""
    import trimesh
    from scipy.spatial import cKDTree

    a = trimesh.util.concatenate(list(full.geometry.values()))
    b = trimesh.util.concatenate(list(small.geometry.values()))
    pa, _ = trimesh.sample.sample_surface_even(a, 20000, seed=0)
    pb, _ = trimesh.sample.sample_surface_even(b, 200000, seed=0)
    d, _ = cKDTree(pb).query(pa)
    return float((d < fraction * np.linalg.norm(a.extents)).mean())


def test_truth_is_seen_through_our_own_camera():
    """eval fusion's depth-map figures sample the sequence's depth along our map's rays: a slanted
    wall rendered at f = 585 px and read through a camera of f = 525 px (a calibrated colour
    camera) gives that camera's depths, where reading pixel for pixel is off by over 1 %."""
    from backend.evaluate_fusion import truth_in_camera
    from reconstruction.depth import pixel_rays

    def wall(K: np.ndarray) -> np.ndarray:  # the plane 0.2 x + z = 2 (camera coordinates)
        rays = pixel_rays(K, 240, 320)
        return (2.0 / (0.2 * rays[0] + rays[2])).astype(np.float32)

    K_truth = np.array([[292.5, 0, 160], [0, 292.5, 120], [0, 0, 1.0]])
    K_ours = np.array([[262.5, 0, 160], [0, 262.5, 120], [0, 0, 1.0]])
    truth, ours = wall(K_truth), wall(K_ours)
    seen = truth_in_camera(truth, K_truth, K_ours, (320, 240))
    known = np.isfinite(seen)
    assert 0.1 < 1 - known.mean() < 0.3  # our wider camera's outer rays leave the truth's image
    assert np.max(np.abs(seen[known] / ours[known] - 1)) < 0.003  # nearest sampling: within a pixel's slope
    assert np.max(np.abs(truth / ours - 1)[known]) > 0.01  # what comparing pixel for pixel would have made of it
    narrower = truth_in_camera(ours, K_ours, K_truth, (320, 240))  # the other way round
    assert np.all(np.isfinite(narrower)) and np.max(np.abs(narrower / truth - 1)) < 0.003
