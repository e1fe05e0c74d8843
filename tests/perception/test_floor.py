"""The floor module on images with a known floor, and the paper's floor diagnostics."""

from __future__ import annotations

import cv2
import numpy as np
from synthetic import corridor  # tests/support/synthetic.py

from perception.depth import plane_depth, vertical_world_depth
from perception.floor import bottom_roi, detect_floor, floor_diagnostics
from perception.image import resize_to_width
from perception.segmentation import FelzenszwalbSegmenter, Segments, masks_to_segments


def _f1(pred: np.ndarray, truth: np.ndarray) -> float:
    return 2 * (pred & truth).sum() / (pred.sum() + truth.sum())


def _floor(rgb, horizon_v):
    small = resize_to_width(rgb, 320)
    h = small.shape[0]
    s = FelzenszwalbSegmenter().segment(small)
    scale = rgb.shape[1] / 320
    return detect_floor(small, s, plane_depth((h, 320), horizon_v / scale, 500 / scale), horizon_v / scale), small


def test_corridor_floor_is_one_mask_matching_the_truth():
    rgb, truth = corridor(vp=(352.0, 200.0))
    fl, small = _floor(rgb, 200.0)
    truth_small = cv2.resize(truth.astype(np.uint8), (320, small.shape[0]), interpolation=cv2.INTER_NEAREST) > 0
    assert _f1(fl.mask, truth_small) > 0.97
    assert fl.mask[: 200 // 2 - 2].sum() == 0  # nothing above the horizon
    diag = floor_diagnostics(fl.masks, truth_small)
    assert diag["fragmentation"] == 1.0 and diag["max_ratio"] > 0.95 and diag["mask_dispersion"] == 0.0


def test_a_box_standing_in_the_roi_is_not_floor():
    box = (280, 300, 400, 420)  # overlaps the bottom ROI but does not reach the image's lower edge
    rgb, truth = corridor(box=box)
    fl, small = _floor(rgb, 200.0)
    x0, y0, x1, y1 = (v // 2 for v in box)
    assert fl.mask[y0 + 3:y1 - 3, x0 + 3:x1 - 3].mean() < 0.05
    truth_small = cv2.resize(truth.astype(np.uint8), (320, small.shape[0]), interpolation=cv2.INTER_NEAREST) > 0
    assert _f1(fl.mask, truth_small) > 0.95


def test_a_large_thing_in_the_roi_does_not_seed_when_only_small_floor_pieces_reach_the_bottom():
    """warehouse_01_f000007: a forklift fills the ROI but for its lowest rows, where the glaring
    floor falls apart into pieces each smaller than the seed cover; the floor is seeded there."""
    h = w = 100
    rgb = np.zeros((h, w, 3), np.uint8)
    rgb[:50] = (60, 90, 160)  # wall above the horizon
    rgb[50:] = (128, 128, 128)  # floor
    rgb[62:94, 25:75] = (230, 120, 30)  # the forklift: rows 75-93 of the ROI (75-99, 37-62)
    labels = np.zeros((h, w), np.int32)
    labels[50:] = 1  # floor around the forklift
    labels[62:94, 25:75] = 2
    for i, x in enumerate(range(0, w, 5)):  # its lowest rows: pieces of 5 x 6 pixels (< 8 % of the ROI)
        labels[94:, x:x + 5] = 3 + i
    fl = detect_floor(rgb, Segments(labels), None, 50.0)
    assert 2 not in fl.seeds
    assert fl.mask[62:94, 25:75].mean() == 0.0
    assert fl.mask[94:].all() and fl.mask[55:60].all()


def test_bottom_roi_is_a_square_at_the_bottom_centre():
    assert bottom_roi((240, 320), 0.25) == (130, 180, 190, 240)


def test_diagnostics_count_fragments_inside_the_true_floor():
    truth = np.zeros((10, 10), bool)
    truth[5:] = True
    masks = np.zeros((10, 10), np.int32)
    masks[5:, :5], masks[5:, 5:] = 1, 2  # the floor split in two halves
    d = floor_diagnostics(masks, truth)
    assert d["fragmentation"] == 2.0
    assert d["max_ratio"] == 0.5
    assert d["mask_dispersion"] == 0.0  # equal areas
    masks[5:, 8:] = 3  # unequal parts: dispersion > 0
    assert floor_diagnostics(masks, truth)["mask_dispersion"] > 0
    ignore = np.zeros_like(truth)
    ignore[5:, 5:] = True  # only the left half is scored
    assert floor_diagnostics(masks, truth, ignore)["fragmentation"] == 1.0


def test_vertical_world_depth_takes_the_floor_pixel_below():
    floor = np.zeros((6, 3), bool)
    floor[4:, :] = True
    floor[2:, 2] = True
    plane = plane_depth((6, 3), horizon_v=0.0, focal_px=1.0)  # depth 1 / (row + 0.5)
    d = vertical_world_depth(floor, plane)
    assert d[0, 0] == plane[4, 0] and d[3, 0] == plane[4, 0]  # above column 0's floor top (row 4)
    assert d[0, 2] == plane[2, 2]
    assert np.isnan(vertical_world_depth(np.zeros((4, 4), bool), plane_depth((4, 4), 0.0, 1.0))).all()


def test_sam_masks_are_painted_into_a_partition():
    a = np.zeros((40, 40), bool)
    a[:, :28] = True
    b = np.zeros((40, 40), bool)
    b[:20, :20] = True  # smaller, painted on top of a
    s = masks_to_segments([b, a], (40, 40))
    assert isinstance(s, Segments) and s.count == 3  # a, b and the uncovered 12-px strip
    assert len(np.unique(s.labels[:20, :20])) == 1 and s.labels[0, 0] != s.labels[39, 0] != s.labels[0, 39]
    a[:, :38] = True  # now only a 2-px sliver is uncovered: it joins a
    s = masks_to_segments([b, a], (40, 40))
    assert s.count == 2 and s.labels[39, 39] == s.labels[39, 0]
