"""The whole pipeline: a corridor with and without an obstacle, bad input, the overlay."""

from __future__ import annotations

import numpy as np
import pytest
from synthetic import corridor  # tests/support/synthetic.py

from perception.depth import SceneHint
from perception.image import PerceptionError
from perception.labels import Label
from perception.overlay import draw_overlay
from perception.pipeline import Perceiver, PerceptionConfig


@pytest.fixture(scope="module")
def perceiver() -> Perceiver:
    return Perceiver()


def test_free_corridor_and_blocked_corridor(perceiver):
    free = perceiver(corridor()[0], SceneHint(focal_px=500))
    assert not free.verdicts.gap and not free.verdicts.fused
    assert np.linalg.norm(free.fused_vp * free.scale - [352, 200]) < 6
    assert free.horizon_source == "edge VP" and abs(free.horizon_v * free.scale - 200) < 2
    assert set(free.timings) >= {"edge_vp", "segmentation", "floor", "pyramid", "obstacles"}
    assert free.pyramid_vps.shape == (5, 2)
    blocked = perceiver(corridor(box=(250, 300, 430, 420))[0], SceneHint(focal_px=500))
    assert blocked.verdicts.gap and blocked.verdicts.depth and blocked.verdicts.fused
    seg = blocked.verdicts.obstacles[0]["segment"]
    ys, xs = np.nonzero(blocked.floor.masks == seg)
    assert 150 <= ys.mean() <= 210 and 125 <= xs.mean() <= 215  # the box (analysis frame: half size)
    assert (blocked.labels == Label.OBSTACLE).sum() > 0.5 * 90 * 60
    overlay = draw_overlay(corridor()[0], blocked)
    assert overlay.shape == (240, 320, 3) and overlay.dtype == np.uint8


def test_segmenting_beside_the_edge_vps_gives_the_same_result(perceiver):
    rgb = corridor(box=(250, 300, 430, 420))[0]
    beside = perceiver(rgb, SceneHint(focal_px=500))
    after = Perceiver(PerceptionConfig(overlap=False))(rgb, SceneHint(focal_px=500))
    assert np.array_equal(beside.floor.masks, after.floor.masks) and np.array_equal(beside.labels, after.labels)
    assert np.array_equal(beside.pyramid_vps, after.pyramid_vps) and beside.verdicts == after.verdicts
    # What goes wrong in the segmentation's thread comes out of the call, as it would without it.
    class Failing:
        def segment(self, rgb):
            raise PerceptionError("segmenter: out of memory")

    with pytest.raises(PerceptionError, match="out of memory"):
        Perceiver(segmenter=Failing())(rgb)


@pytest.mark.parametrize("image, message", [
    (np.zeros((0, 0, 3), np.uint8), "empty image"),
    (np.full((240, 320, 3), 77, np.uint8), "single colour"),
    (np.zeros((240, 320), np.uint8), "expected an RGB image of shape (H, W, 3), got shape (240, 320)"),
    (np.zeros((240, 320, 4), np.uint8), "got shape (240, 320, 4)"),
    (np.zeros((240, 320, 3), np.float32), "expected uint8 pixels, got float32"),
    (np.zeros((20, 30, 3), np.uint8), "30x20 pixels is too small"),
    ("not an image", "expected a numpy array, got str"),
])
def test_bad_input_gets_a_clear_error(perceiver, image, message):
    with pytest.raises(PerceptionError, match="frame-7.png") as err:
        perceiver(image, what="frame-7.png")
    assert message in str(err.value)
