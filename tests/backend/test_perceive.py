"""The perceive stage in the store, and the perception commands (eval floor|vp|obstacles,
train-obstacles) with their figures and their errors."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest
from drives import ingest_first_frames  # tests/support/drives.py

from backend.cli import main
from backend.perceive import PerceiveConfig, _key, horizon_row
from backend.workspace import Workspace
from perception.obstacles import fuse


def _detections(ws, site="s", version="v1"):
    store = Workspace(ws).store()
    with store.reader() as con:
        vid = store.require_version(con, site, version)
        return con.execute("SELECT frame_idx, module, verdict, feature, \"values\", artifact FROM detections "
                           "WHERE version_id = ? ORDER BY frame_idx, module", [vid]).fetchall()


def test_perceive_stage_stores_every_module_and_resumes(small_drive, tmp_path, capsys):
    ws = tmp_path / "ws"
    src = ingest_first_frames(small_drive, ws, 10)
    assert main(["--workspace", str(ws), "process", "s", "v1", "--until", "depth"]) == 0
    # A frame already perceived by a run that was killed: its cached result is used as it is.
    version_dir = Workspace(ws).version_dir("s", "v1")
    store = Workspace(ws).store()
    with store.reader() as con:
        depth_run = store.last_run(con, "s", "v1", "depth")["run_id"]
    cache = version_dir / "perception" / f"cache-{_key(PerceiveConfig(), depth_run)}"
    cache.mkdir(parents=True)
    (cache / "frame-3.json").write_text(json.dumps({"idx": 3, "error": "marker from the killed run"}))
    assert main(["--workspace", str(ws), "process", "s", "v1", "--until", "perceive"]) == 0
    out = capsys.readouterr()
    assert "perceive: done" in out.out and "marker from the killed run" in out.err
    rows = _detections(ws)
    # The first posed frame but the marker's (the pose stage leaves out a frame SfM posed off the drive's path).
    with store.reader() as con:
        f = con.execute("SELECT min(idx) FROM frames WHERE registered AND idx <> 3").fetchone()[0]
    modules = {(i, m) for i, m, *_ in rows}
    assert {m for i, m in modules if i == f} == {"floor", "vp", "gap", "dispersion", "depth", "fused"}
    assert [r for r in rows if r[0] == 3] == [(3, "fused", None, None, '{"error": "marker from the killed run"}', None)]
    fused = {i: (verdict, json.loads(values), artifact) for i, m, verdict, _, values, artifact in rows if m == "fused"}
    vp = {i: json.loads(values) for i, m, _, _, values, _ in rows if m == "vp"}
    # the fused row keeps the three module verdicts it fused: those stored in their own rows
    verdict_of = {(i, m): v for i, m, v, *_ in rows}
    for i, (verdict, values, _) in fused.items():
        if i != 3:
            assert values["modules"] == [verdict_of[(i, m)] for m in ("gap", "dispersion", "depth")]
            assert verdict == fuse(*values["modules"])
    assert vp[f]["horizon_source"] == "hint"  # from the pose: the world is Z up
    depth = {i: json.loads(values) for i, m, _, _, values, _ in rows if m == "depth"}
    assert depth[f]["depth_source"] == "drive+geometric" and depth[f]["metric"]  # the depth stage's map
    floor = {i: json.loads(values) for i, m, _, _, values, _ in rows if m == "floor"}
    # The floor likelihood, learnt from each frame itself, is higher on its floor than on the rest
    # below the horizon (0.57-0.72 against 0.08-0.30 on these frames).
    assert all(v["likelihood"]["floor"] > v["likelihood"]["rest"] + 0.25 for v in floor.values())
    # The horizon of frame f's stored pose (the pose's own accuracy is tests/backend/test_demo.py's).
    store = Workspace(ws).store()
    with store.reader() as con:
        pose, params = con.execute("SELECT cam_from_world, camera_params FROM frames WHERE idx = ?", [f]).fetchone()
    expected = horizon_row(np.asarray(pose).reshape(3, 4), params[1], params[3])  # PINHOLE fx, fy, cx, cy
    assert vp[f]["horizon_v"] == pytest.approx(expected / fused[f][1]["scale"])
    labels = cv2.imread(str(version_dir / next(a for i, m, *_, a in rows if m == "floor" and i == f)), -1)
    assert labels.shape == (240, 320) and set(np.unique(labels)) <= {0, 1, 4}
    assert (version_dir / fused[f][2]).exists() and not cache.exists()
    assert main(["--workspace", str(ws), "process", "s", "v1", "--until", "perceive"]) == 0
    assert "perceive: already done" in capsys.readouterr().out
    # New frames: the old detections and their files go with the old frames.
    assert main(["--workspace", str(ws), "ingest", "s", "v1", str(src), "--fps", "0", "--blur-ratio", "0",
                 "--max-frames", "6", "--force"]) == 0
    assert _detections(ws) == [] and not (version_dir / "perception").exists()


def test_horizon_of_a_level_and_a_pitched_camera():
    level = np.array([[0, -1, 0, 0], [0, 0, -1, 0], [1, 0, 0, 0]], float)  # looking along +x, z up
    assert horizon_row(level, 500, 240) == 240
    c, s = np.cos(np.radians(10)), np.sin(np.radians(10))
    pitched = np.array([[1, 0, 0], [0, c, -s], [0, s, c]]) @ level[:, :3]  # tilted 10 degrees down
    assert abs(horizon_row(np.c_[pitched, np.zeros(3)], 500, 240) - (240 - 500 * np.tan(np.radians(10)))) < 1e-6
    down = np.array([[1, 0, 0, 0], [0, -1, 0, 0], [0, 0, -1, 0]], float)  # straight down
    assert horizon_row(down, 500, 240) is None


def _every_fourth_frame(drive: Path, out: Path) -> Path:
    """A labelled folder of every fourth frame of ``drive`` (links, its labels and intrinsics)."""
    out.mkdir()
    lines = (drive / "labels.csv").read_text().splitlines()
    kept = [lines[0]] + lines[1::4]
    for line in kept[1:]:
        (out / line.split(",")[0]).symlink_to(drive / line.split(",")[0])
    (out / "labels.csv").write_text("\n".join(kept) + "\n")
    (out / "camera-intrinsics.txt").symlink_to(drive / "camera-intrinsics.txt")
    return out


def test_eval_obstacles_and_train_obstacles(small_drive, tmp_path, capsys):
    out = tmp_path / "ob.json"
    assert main(["eval", "obstacles", str(small_drive / "v1"), "--limit", "8", "--json", str(out)]) == 0
    r = json.loads(out.read_text())
    assert r["frames"] == 8 and {"precision", "recall", "accuracy", "f1", "seconds_per_frame"} <= set(r)
    assert set(r["per_module"]) == {"gap", "dispersion", "depth", "gap+dispersion", "gap+depth", "dispersion+depth",
                                    "fused"}
    share = float(np.mean([x["obstacle"] for x in r["per_image"]]))
    always = r["always_obstacle"]
    assert always["accuracy"] == always["precision"] == pytest.approx(share) and always["recall"] == (share > 0)
    printed = capsys.readouterr().out
    assert "fused" in printed and "always obstacle" in printed
    b = tmp_path / "boundaries.json"
    subsets = [_every_fourth_frame(small_drive / v, tmp_path / v) for v in ("v1", "v2")]  # 5 and 6 of 12 obstacles
    assert main(["train-obstacles", *map(str, subsets), "--out", str(b)]) == 0
    doc = json.loads(b.read_text())
    assert doc["provenance"]["frames"] == 24 and doc["gap"]["weight"] != 0 and "train-obstacles" in doc["gap"]["source"]
    printed = capsys.readouterr().out
    for name in ("gap", "dispersion"):  # the printed rule names the side of the boundary that says "obstacle"
        side = ">" if doc[name]["weight"] > 0 else "<"
        assert f"obstacle when x {side} {-doc[name]['bias'] / doc[name]['weight']:.3f}" in printed
    assert main(["train-obstacles", str(small_drive / "v1"), "--out", str(b)]) == 2  # exists, not replaced
    assert "pass --force" in capsys.readouterr().err
    assert main(["eval", "obstacles", str(small_drive / "v1"), "--limit", "4", "--boundaries", str(b)]) == 0


def test_a_missing_or_broken_model_file_is_named_not_a_broken_worker_pool(tmp_path, capsys):
    """The backends load in the worker processes; what they raise reaches the user as it would
    from one process (it used to kill the pool: a BrokenProcessPool traceback)."""
    from synthetic import corridor  # tests/support/synthetic.py

    for sub in ("images", "masks"):
        (tmp_path / "floor" / sub).mkdir(parents=True)
    rgb, mask = corridor(vp=(330.0, 210.0), seed=0)
    cv2.imwrite(str(tmp_path / "floor" / "images" / "hall_01_f000000.jpg"), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
    cv2.imwrite(str(tmp_path / "floor" / "masks" / "hall_01_f000000.png"), mask.astype(np.uint8) * 255)
    broken = tmp_path / "broken.onnx"
    broken.write_text("not a model")
    floor = str(tmp_path / "floor")
    for args, message in [(["--segmentation", "sam-onnx"], "needs an encoder and a decoder ONNX file"),
                          (["--depth", "depth-anything-v2", "--depth-model", str(tmp_path / "none.onnx")],
                           "none.onnx: model file not found"),
                          (["--depth", "depth-anything-v2", "--depth-model", str(broken)],
                           "broken.onnx: not a usable ONNX model")]:
        assert main(["eval", "floor", floor, *args]) == 2
        err = capsys.readouterr().err
        assert message in err and "Traceback" not in err


def test_eval_floor_and_vp_on_synthetic_datasets(tmp_path, capsys):
    from synthetic import corridor  # tests/support/synthetic.py

    floor = tmp_path / "floor"
    for sub in ("images", "masks", "ignore_masks"):
        (floor / sub).mkdir(parents=True)
    york = tmp_path / "york"
    (york / "images").mkdir(parents=True)
    K = np.array([[500.0, 0, 320], [0, 500, 240], [0, 0, 1]])
    gt = {"K": K.tolist(), "images": {}}
    for i, vp in enumerate([(352.0, 200.0), (300.0, 230.0)]):
        rgb, mask = corridor(vp=vp, seed=i)
        name = f"hall_01_f{i:06d}"
        cv2.imwrite(str(floor / "images" / f"{name}.jpg"), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
        cv2.imwrite(str(floor / "masks" / f"{name}.png"), mask.astype(np.uint8) * 255)
        ignore = np.zeros_like(mask)
        ignore[-10:] = True
        cv2.imwrite(str(floor / "ignore_masks" / f"{name}.png"), ignore.astype(np.uint8) * 255)
        cv2.imwrite(str(york / "images" / f"{name}.jpg"), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
        d = np.linalg.inv(K) @ [vp[0], vp[1], 1.0]
        d = d * [1, -1, 1] / np.linalg.norm(d)
        gt["images"][name] = {"vp_directions_cam_yup": [d.tolist(), [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]]}
    (york / "ground_truth.json").write_text(json.dumps(gt))
    out = tmp_path / "floor.json"
    assert main(["eval", "floor", str(floor), "--json", str(out)]) == 0
    r = json.loads(out.read_text())
    assert r["images"] == 2 and r["f1"] > 0.95 and r["per_group"]["hall_01"]["images"] == 2
    assert {"precision", "recall", "accuracy", "iou", "fragmentation", "max_ratio", "mask_dispersion",
            "seconds_per_image"} <= set(r)
    out = tmp_path / "vp.json"
    assert main(["eval", "vp", str(york), "--json", str(out)]) == 0
    r = json.loads(out.read_text())
    assert r["images"] == 2 and r["median_deg"] < 2.0 and r["per_method"]["edge"]["median_deg"] < 0.5
    assert set(r["per_method"]) == {"fused", "edge", "depth"}
    capsys.readouterr()
    assert main(["eval", "floor", str(tmp_path)]) == 2
    assert "no images/" in capsys.readouterr().err
    (tmp_path / "bad").mkdir()
    (tmp_path / "bad" / "labels.csv").write_text("image,obstacle\nx.png,yes\n")
    assert main(["eval", "obstacles", str(tmp_path / "bad")]) == 2
    err = capsys.readouterr().err
    assert "labels.csv:2: obstacle must be 0 or 1" in err and "Traceback" not in err
    (tmp_path / "bad" / "labels.csv").write_text("image,obstacle\nx.png,1\n")
    (tmp_path / "bad" / "x.png").write_bytes(b"not a png")
    assert main(["eval", "obstacles", str(tmp_path / "bad")]) == 2
    err = capsys.readouterr().err
    assert "x.png: cannot decode image" in err and "Traceback" not in err
    (york / "ground_truth.json").write_text(json.dumps({"K": gt["K"]}))
    assert main(["eval", "vp", str(york)]) == 2
    err = capsys.readouterr().err
    assert "ground_truth.json: not a VP ground truth" in err and "KeyError: 'images'" in err
    gt["images"]["hall_01_f000000"]["vp_directions_cam_yup"] = [1.0, 0.0, 0.0]
    (york / "ground_truth.json").write_text(json.dumps(gt))
    assert main(["eval", "vp", str(york)]) == 2
    assert "hall_01_f000000: vp_directions_cam_yup is [3], not N x 3" in capsys.readouterr().err
