"""The map's PLY files: what we write, other readers read (faces included)."""

from __future__ import annotations

import numpy as np
import open3d as o3d
import trimesh
from plyfile import PlyData

from backend.plyio import read_ply, write_ply


def test_a_written_mesh_reads_back_in_plyfile_open3d_and_trimesh(tmp_path):
    rng = np.random.default_rng(0)
    n = 50
    xyz = rng.normal(size=(n, 3)).astype(np.float32)
    rgb = rng.integers(0, 256, (n, 3)).astype(np.uint8)
    normals = rng.normal(size=(n, 3)).astype(np.float32)
    labels = rng.integers(0, 5, n).astype(np.uint8)
    conf = rng.uniform(size=n).astype(np.float32)
    faces = rng.integers(0, n, (80, 3)).astype(np.int32)
    path = tmp_path / "m.ply"
    write_ply(path, xyz, rgb, normals, labels, conf, faces, ["made by a test"])

    back = read_ply(path)
    for got, want in ((back.xyz, xyz), (back.rgb, rgb), (back.normals, normals), (back.labels, labels),
                      (back.confidence, conf), (back.faces, faces)):
        np.testing.assert_array_equal(got, want)
    ply = PlyData.read(str(path))  # the generic reader, list by list
    assert "made by a test" in ply.comments
    np.testing.assert_array_equal(np.stack(ply["face"].data["vertex_indices"]), faces)
    mesh = o3d.io.read_triangle_mesh(str(path))
    np.testing.assert_array_equal(np.asarray(mesh.triangles), faces)
    np.testing.assert_allclose(np.asarray(mesh.vertices), xyz, rtol=1e-6)
    tm = trimesh.load(path, process=False)
    np.testing.assert_array_equal(tm.faces, faces)

    cloud = tmp_path / "p.ply"
    write_ply(cloud, xyz, rgb, normals, labels, conf)
    assert read_ply(cloud).faces is None
    np.testing.assert_array_equal(read_ply(cloud).labels, labels)
