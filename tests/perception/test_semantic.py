"""The two shipped models (:mod:`perception.semantic`) and the learned floor
(:mod:`perception.semantic_floor`): pinned files, a rendered frame (always) and real frames
from ../shared/data (skipped when absent)."""

from __future__ import annotations

import hashlib

import cv2
import numpy as np
import pytest

from perception.backends import BackendConfig
from perception.pipeline import Perceiver, PerceptionConfig
from perception.semantic import ADE20K_CLASSES, FLOOR_CLASSES, SHIPPED, Ade20kSegmenter, FastDepth

LEARNED = PerceptionConfig(backends=BackendConfig(segmentation="ade20k"))


def _f1(a: np.ndarray, b: np.ndarray) -> float:
    return 2 * float((a & b).sum()) / max(float(a.sum() + b.sum()), 1.0)


def _frame(drive, i: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    src = drive / "v1"
    rgb = cv2.cvtColor(cv2.imread(str(src / f"frame-{i:06d}.color.png")), cv2.COLOR_BGR2RGB)
    floor = cv2.imread(str(src / f"frame-{i:06d}.floor.png"), cv2.IMREAD_GRAYSCALE) > 127
    depth = cv2.imread(str(src / f"frame-{i:06d}.depth.png"), cv2.IMREAD_UNCHANGED).astype(np.float32) / 1000
    return rgb, floor, depth


def test_the_shipped_models_are_the_pinned_files_with_their_licences():
    for spec in SHIPPED.values():
        assert hashlib.sha256(spec.path.read_bytes()).hexdigest() == spec.sha256, spec.name
        assert spec.licence.is_file() and spec.licence.stat().st_size > 500
    assert len(ADE20K_CLASSES) == 32 and ADE20K_CLASSES[4] == "floor" and ADE20K_CLASSES[29] == "rug"


@pytest.fixture(scope="module")
def learned() -> Perceiver:
    return Perceiver(LEARNED)


def test_the_learned_pipeline_on_a_rendered_frame(small_drive, learned):
    """Frame 10 of the demo drive: the floor; frame 20: the box 1.6 m ahead in the path, at its
    distance within a factor of two (the learned obstacle module is not built yet)."""
    import json

    truth = json.loads((small_drive / "v1" / "drive.json").read_text())["frames"]
    assert not truth[10]["obstacle_in_path"] and truth[20]["obstacle_in_path"]
    rgb, floor, depth = _frame(small_drive, 10)
    semantics = Ade20kSegmenter().semantics(rgb)
    assert semantics.prob.shape == (128, 128, 32)
    assert np.allclose(semantics.prob.sum(axis=2), 1.0, atol=1e-4)
    assert _f1(semantics.share(FLOOR_CLASSES, floor.shape) > 0.5, floor) >= 0.95
    free = learned(rgb)
    mask = cv2.resize(free.floor.mask.astype(np.uint8), floor.shape[::-1], interpolation=cv2.INTER_NEAREST) > 0
    assert _f1(mask, floor) >= 0.97
    assert not free.verdicts.fused
    rgb, floor, depth = _frame(small_drive, 20)
    h, w = floor.shape
    ahead = np.zeros_like(floor)
    ahead[h // 3:, w // 3: 2 * w // 3] = True
    ahead &= ~floor & (depth > 0) & (depth < 3.0)  # the box, in the path's columns
    assert ahead.mean() > 0.02
    fast = Perceiver(PerceptionConfig(backends=BackendConfig(depth="fastdepth")))(rgb).depth
    assert fast.source == "fastdepth" and fast.metric
    metres = cv2.resize(fast.depth, floor.shape[::-1], interpolation=cv2.INTER_LINEAR)
    # coarse, trained on real rooms: within a factor of two of the box's true distance
    assert 0.5 <= np.nanmedian(metres[ahead]) / np.median(depth[ahead]) <= 2.0, truth[20]["nearest_obstacle_m"]
    ok = (depth > 0) & np.isfinite(metres)
    assert np.corrcoef(metres[ok], depth[ok])[0, 1] > 0.2


@pytest.mark.realdata
def test_the_learned_floor_on_real_floor_images(shared_data, learned):
    from backend.evaluate_perception import read_floor_truth

    folder = shared_data / "floorseg"
    classical = Perceiver(PerceptionConfig())
    for name, least in (("robot_hand_corridor_01_f000009", 0.9), ("robot_hand_supermarket_01_f000428", 0.75)):
        bgr = cv2.imread(str(folder / "images" / f"{name}.jpg"))
        rgb = cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
        truth, ignore = read_floor_truth(folder, name, rgb.shape[:2])
        scores = []
        for perceiver in (learned, classical):
            r = perceiver(rgb)
            mask = cv2.resize(r.floor.mask.astype(np.uint8), rgb.shape[1::-1], interpolation=cv2.INTER_NEAREST) > 0
            scores.append(_f1(mask & ~ignore, truth & ~ignore))
        assert scores[0] >= least, (name, scores)


@pytest.mark.realdata
def test_fastdepth_on_a_real_kitchen_frame(shared_data):
    folder = shared_data / "7scenes-redkitchen"
    rgb = cv2.cvtColor(cv2.imread(str(folder / "frame-000000.color.jpg")), cv2.COLOR_BGR2RGB)
    true = cv2.imread(str(folder / "frame-000000.depth.png"), cv2.IMREAD_UNCHANGED).astype(np.float32) / 1000
    true[(true <= 0) | (true > 60)] = np.nan  # 65535: no reading
    metres = FastDepth().metres(cv2.resize(rgb, true.shape[::-1]))
    ok = np.isfinite(true) & np.isfinite(metres)
    assert ok.mean() > 0.5
    abs_rel = np.median(np.abs(metres[ok] - true[ok]) / true[ok])
    assert abs_rel < 0.3 and np.corrcoef(metres[ok], true[ok])[0, 1] > 0.5
