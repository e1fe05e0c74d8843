"""The per-image floor likelihood and the floor module's split of segments at the ROI, on a
white corridor whose floor has its walls' colour but not their smoothness."""

from __future__ import annotations

from dataclasses import replace

import cv2
import numpy as np

from perception.floor import FloorConfig, detect_floor
from perception.floor_likelihood import floor_likelihood, local_colour
from perception.segmentation import Segments

H, W, HORIZON, VP_X = 120, 160, 40, 80


def _white_corridor() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(rgb, Lab, floor mask): smooth white walls all round; below the horizon a floor wedge
    towards the VP, the same mean white but speckled (std 12 grey levels)."""
    rng = np.random.default_rng(0)
    floor = np.zeros((H, W), np.uint8)
    cv2.fillPoly(floor, [np.array([[VP_X, HORIZON], [W - 40, H], [40, H]], np.int32)], 1)
    floor = floor.astype(bool)
    grey = 200 + rng.normal(0, 2, (H, W))
    grey[floor] = 200 + rng.normal(0, 12, floor.sum())
    rgb = np.repeat(np.clip(grey, 0, 255).astype(np.uint8)[..., None], 3, axis=2)
    lab = cv2.cvtColor(rgb, cv2.COLOR_RGB2LAB).astype(np.float32)
    lab[..., 0] *= 100.0 / 255.0
    lab[..., 1:] -= 128.0
    return rgb, lab, floor


def test_the_likelihood_tells_a_speckled_floor_from_smooth_walls_of_its_colour():
    _, lab, floor = _white_corridor()
    front = np.zeros((H, W), bool)
    front[90:, 65:95] = True  # the bottom ROI: floor
    above = np.zeros((H, W), bool)
    above[:HORIZON] = True
    p = floor_likelihood(lab, front, above)
    assert p.shape == (H, W) and p.dtype == np.float32
    inner = cv2.erode(floor.astype(np.uint8), np.ones((11, 11), np.uint8)).astype(bool)
    lower_walls = ~cv2.dilate(floor.astype(np.uint8), np.ones((11, 11), np.uint8)).astype(bool)
    lower_walls[:HORIZON + 5] = False
    assert p[inner].mean() > 0.8 and p[lower_walls].mean() < 0.2
    assert np.abs(local_colour(lab, 9)[..., 0] - lab[..., 0].mean()).max() < 12  # the means do not separate them
    few = np.zeros((H, W), bool)
    few[-1, 70:80] = True  # 10 floor pixels: too few to learn from
    assert floor_likelihood(lab, few, above) is None


def test_a_segment_holding_the_floor_and_the_walls_beside_it_is_split_at_the_roi():
    """corridor_01: one segment ran from the floor up the white walls on both sides."""
    rgb, _, floor = _white_corridor()
    labels = np.zeros((H, W), np.int32)
    labels[HORIZON:] = 1  # the floor and the lower walls: one segment
    fl = detect_floor(rgb, Segments(labels), None, float(HORIZON))
    lower_walls = ~floor
    lower_walls[:HORIZON] = False
    assert fl.mask[lower_walls].mean() < 0.1
    assert 2 * (fl.mask & floor).sum() / (fl.mask.sum() + floor.sum()) > 0.9
    unsplit = detect_floor(rgb, Segments(labels), None, float(HORIZON), replace(FloorConfig(), split_likelihood=None))
    assert unsplit.mask[lower_walls].mean() > 0.9


def test_the_split_cuts_only_segments_at_the_roi_and_keeps_specks_with_their_segment():
    from perception.floor import _split_at_roi, bottom_roi

    labels = np.zeros((H, W), np.int32)
    labels[:HORIZON] = 1  # above the horizon: not at the ROI
    likelihood = np.ones((H, W), np.float32)
    likelihood[50:80, 10:40] = 0.0  # a large unlikely part of the segment at the ROI: split off
    likelihood[60:68, 120:128] = 0.0  # an unlikely speck (under 1 % of the image): stays
    likelihood[5:35, 10:40] = 0.0  # unlikely, but in the segment away from the ROI: stays
    cfg = replace(FloorConfig(), split_min_share=0.01)
    out = _split_at_roi(Segments(labels), likelihood, bottom_roi((H, W), cfg.roi_size), cfg).labels
    assert len(np.unique(out)) == 3
    assert len(np.unique(out[:HORIZON])) == 1 and out[0, 0] not in out[HORIZON:]
    assert out[65, 25] != out[100, 80] and out[64, 124] == out[100, 80]


def test_the_floor_grows_into_connected_likely_pixels_no_farther_than_it_reaches():
    from perception.floor import _grow_into_likely

    floor = np.zeros((H, W), bool)
    floor[70:, 60:100] = True  # the merged floor: its top row is 70
    likelihood = np.zeros((H, W), np.float32)
    likelihood[floor] = 1.0
    likelihood[50:, 20:60] = 1.0  # floor-like beside it, from row 50 down ...
    likelihood[90:, 130:150] = 1.0  # ... and an island, not connected
    likelihood[100:, 100:120] = 1.0  # connected, but a neighbour frame says it is no floor
    barred = np.zeros((H, W), bool)
    barred[100:, 100:120] = True
    grown = _grow_into_likely(floor, likelihood, HORIZON, barred, FloorConfig())
    assert grown[floor].all()
    assert grown[75:, 25:55].all()  # beside the floor, below its top row
    assert not grown[:68].any()  # never farther than the floor reached
    assert not grown[90:, 130:150].any() and not grown[105:, 105:115].any()
    none = _grow_into_likely(floor, likelihood, HORIZON, barred, replace(FloorConfig(), grow_likelihood=1.1))
    assert np.array_equal(none, floor)
