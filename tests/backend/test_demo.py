"""`mapreview demo` end to end, as the README runs it: both versions generated, ingested,
posed, given depth, perceived, fused and exported, with the poses and the maps checked against
the generator's exact ground truth."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import open3d as o3d
import pytest

from backend.cli import main
from backend.plyio import read_ply
from backend.workspace import Workspace
from reconstruction.align import camera_centers
from reconstruction.pose_metrics import ate_rmse


def _map_path(ws, version):
    store = Workspace(ws).store()
    with store.reader() as con:
        vid = store.require_version(con, "demo", version)
        return con.execute("SELECT mesh_path FROM maps WHERE version_id = ?", [vid]).fetchone()[0]


def _poses(ws, version):
    store = Workspace(ws).store()
    with store.reader() as con:
        vid = store.require_version(con, "demo", version)
        frames = con.execute("SELECT registered, cam_from_world, num_points FROM frames WHERE version_id = ? "
                             "ORDER BY idx", [vid]).fetchall()
        rec = con.execute("SELECT points, alignment FROM reconstructions WHERE version_id = ?", [vid]).fetchone()
        tracks = con.execute("SELECT count(*), count(DISTINCT point_id) FROM point_tracks WHERE version_id = ?",
                             [vid]).fetchone()
    return frames, rec[0], json.loads(rec[1]), tracks


@pytest.mark.slow
def test_demo_end_to_end(demo_run, tmp_path):
    ws, out = demo_run.workspace, demo_run
    cmd = [sys.executable, "-m", "backend.cli", "--workspace", str(ws), "demo", "--no-view"]
    assert "stages done: ingest, pose, depth, perceive, fuse" in out.stdout
    again = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    assert again.returncode == 0 and "rendering" not in again.stderr  # nothing re-rendered or re-run
    # v2 was registered to v1 and box_1's move found: 2.08 m in the truth (site.json).
    from backend.compare import load_comparison

    comp = load_comparison(Workspace(ws), "demo", "v1", "v2")
    assert comp.status == "registered" and comp.registration["inlier_share"] > 0.8
    assert comp.registration["start"] == "features"  # the ICP's fit, refined by localising v2's frames in v1
    assert any(o.kind == "moved" and abs(o.distance_m - 2.08) < 0.3 for o in comp.changes)
    # Against the truth (issue 23): registration within 2 cm and 0.5 degrees, the moved box
    # typed as a move (by its images), no change where a drive did not look.
    from backend.evaluate_changes import eval_changes

    ev = eval_changes(Workspace(ws), "demo")
    assert ev["registration_error_m"] < 0.02 and ev["registration_error_deg"] < 0.5
    assert ev["changes_true"] == 5 and ev["changes_found"] >= 4 and ev["false_per_10m"] <= 1.0
    assert ev["unobserved_reported"] == 0
    assert {p["object"]: p["correct"] for p in ev["per_change"]}["box_1"]
    assert comp.summary["seconds"]["total"] < 120  # RESULTS: under 60 s on 2 cores, with room for a busy machine

    assert main(["--workspace", str(ws), "status", "--json", str(tmp_path / "status.json")]) == 0
    status = json.loads((tmp_path / "status.json").read_text())
    (site,) = status["sites"]
    assert site["name"] == "demo" and [v["name"] for v in site["versions"]] == ["v1", "v2"]
    for v in site["versions"]:
        assert {"name", "frames", "registered", "stages_done"} <= set(v)
        compared = ["compare"] if v["name"] == "v2" else []  # v2 is compared with v1 by `process`
        assert v["frames"] == 48 and v["registered"] == 48 and v["stages_done"] == [
            "ingest", "pose", "depth", "perceive", "fuse", *compared]
    store = Workspace(ws).store()
    with store.reader() as con:
        assert con.execute("SELECT stage, count(*) FROM runs WHERE status = 'done' GROUP BY 1 ORDER BY 1"
                           ).fetchall() == [("compare", 1), ("depth", 2), ("fuse", 2), ("ingest", 2), ("perceive", 2),
                                            ("pose", 2)]
        # Every frame of both versions perceived, each module stored (issue 4).
        assert con.execute("SELECT module, count(*) FROM detections GROUP BY 1 ORDER BY 1").fetchall() == [
            (m, 96) for m in sorted(("floor", "vp", "gap", "dispersion", "depth", "fused"))]

    for version in ("v1", "v2"):
        frames, n_points, alignment, (n_obs, n_tracked) = _poses(ws, version)
        truth = ws / "sources" / "demo" / version
        gt_world_from_cam = np.array([np.loadtxt(truth / f"frame-{i:06d}.pose.txt") for i in range(48)])
        est = np.array([np.reshape(f[1], (3, 4)) for f in frames])
        gt = gt_world_from_cam[:, :3, 3]
        length = np.linalg.norm(np.diff(gt, axis=0), axis=1).sum()
        ate, (s, _, _) = ate_rmse(camera_centers(est), gt)
        assert ate < 0.01 * length  # issue 3: ATE <= 1 % of the trajectory length
        assert abs(s - 1) < 0.03  # metric from the 0.3 m camera height, within 3 %
        assert alignment["scale_source"] == "camera_height" and alignment["up_source"] == "floor_plane"
        # Z up, floor at z = 0: the cameras are at the mount's height and their rotations
        # differ from the truth only by a yaw (floor normal within 1 degree). Height tolerance:
        # the scale's 3 % (0.9 cm) plus a 0.07-degree tilt of the found floor over the 13.85 m
        # drive (1.6 cm; one CI run drifted 0.309 -> 0.285 m, a 0.1-degree tilt).
        assert np.allclose(camera_centers(est)[:, 2], 0.3, atol=0.025)
        true_to_est = np.transpose(est[:, :, :3], (0, 2, 1)) @ np.linalg.inv(gt_world_from_cam)[:, :3, :3]
        assert np.degrees(np.arccos(np.clip(true_to_est[:, 2, 2], -1, 1))).max() < 1.0
        assert n_points > 3000 and n_tracked == n_points and n_obs > 2 * n_points
        assert all(f[2] > 50 for f in frames)
        assert list((ws / "sites" / "demo" / version / "colmap").glob("pycolmap.log.*"))

        # Issue 5: the fused map lies on the true surfaces, and both exports exist.
        glb = ws / "exports" / "demo" / f"{version}.glb"
        assert glb.exists() and (ws / "exports" / "demo" / f"{version}.ply").exists()
        assert f"map of demo/{version}: {glb}" in out.stdout
        mesh = read_ply(ws / "sites" / "demo" / version / _map_path(ws, version))
        meshes = [o3d.io.read_triangle_mesh(str(truth / o["mesh"])) for o in json.loads(
            (truth / "drive.json").read_text())["objects"]]
        scene = o3d.t.geometry.RaycastingScene()
        for m in meshes:
            scene.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(m))
        dist = scene.compute_distance(o3d.core.Tensor(mesh.xyz[::7])).numpy()
        assert np.median(dist) < 0.04  # our poses and scale (<= 3 % off) and our depth; eval fusion: 1.7 cm
        floor = mesh.labels == 1
        assert floor.mean() > 0.1 and np.median(np.abs(mesh.xyz[floor, 2])) < 0.02


def test_an_unscaled_version_is_said_so_everywhere_and_not_compared(demo_run, tmp_path, capsys):
    """v2 made unscaled (as a hand-held drive's map is): status, the export's sidecar and the
    viewer's map view say so; comparing it and an IFC export are refused with the reason."""
    import shutil

    from backend.compare import load_comparison
    from backend.mapview import load_map_view

    ws = tmp_path / "ws"
    shutil.copytree(demo_run.workspace, ws)
    store = Workspace(ws).store()
    with store.transaction() as con:
        vid = store.require_version(con, "demo", "v2")
        a = json.loads(con.execute("SELECT alignment FROM reconstructions WHERE version_id = ?", [vid]).fetchone()[0])
        a.update(scale_source="none", scale_uncertainty=None)
        con.execute("UPDATE reconstructions SET alignment = ? WHERE version_id = ?", [json.dumps(a), vid])
    capsys.readouterr()
    assert main(["--workspace", str(ws), "status"]) == 0
    out = capsys.readouterr().out
    v1, v2 = out.split("  v2 ")
    assert "UNSCALED" not in v1 and "UNSCALED" in v2 and "warning: the map is unscaled" in v2
    assert main(["--workspace", str(ws), "export", "demo", "v2", "--format", "ply", "--out", str(tmp_path / "v2.ply"),
                 "--max-faces", "1000"]) == 0
    sidecar = json.loads((tmp_path / "v2.ply.json").read_text())
    assert sidecar["units"] == "SfM units (unscaled)" and "unscaled" in sidecar["warnings"][0]
    capsys.readouterr()
    assert main(["--workspace", str(ws), "export", "demo", "v2", "--format", "ifc", "--out",
                 str(tmp_path / "v2.ifc")]) == 2  # a building model is in metres
    assert "error: demo/v2 is unscaled (SfM units): an IFC model is in metres" in capsys.readouterr().err
    assert not (tmp_path / "v2.ifc").exists()
    view = load_map_view(Workspace(ws), "demo", "v2")
    assert not view.metric and load_map_view(Workspace(ws), "demo", "v1").metric
    assert main(["--workspace", str(ws), "compare", "demo", "v1", "v2", "--force"]) == 2
    err = capsys.readouterr().err
    assert "error: demo/v2 cannot be registered to v1: v2 is unscaled (SfM units)" in err
    comp = load_comparison(Workspace(ws), "demo", "v1", "v2")
    assert comp.status == "refused" and comp.changes == []
