"""The viewer's geometry without a browser: level of detail, mesh simplification, colours,
picking, surface snapping, freehand smoothing and the frame filters."""

from __future__ import annotations

import numpy as np
import pytest

from backend.lod import decimate, simplify_mesh
from backend.mapview import FrameInfo
from perception.labels import LABEL_COLORS, Label
from viewer.annotate import smooth_stroke
from viewer.inspector import FRUSTUM_COLORS, frame_filter, frustum_color
from viewer.layers import nice_length, vertex_colors
from viewer.picking import MeshPicker, project


def _floor_grid(n: int, step: float = 0.01) -> tuple[np.ndarray, np.ndarray]:
    """An n x n vertex grid on z = 0 (step metres apart) and its 2 (n-1)^2 triangles."""
    x, y = np.meshgrid(np.arange(n) * step, np.arange(n) * step)
    xyz = np.c_[x.ravel(), y.ravel(), np.zeros(n * n)]
    i = np.arange(n * n).reshape(n, n)[:-1, :-1].ravel()
    faces = np.r_[np.c_[i, i + 1, i + n], np.c_[i + 1, i + n + 1, i + n]]
    return xyz, faces


def test_decimate_keeps_the_budget_and_covers_the_cloud():
    rng = np.random.default_rng(0)
    xyz = rng.uniform(0, [20, 5, 3], (300_000, 3))
    pick = decimate(xyz, 50_000)
    assert 40_000 < len(pick) <= 50_000  # within the budget, but not far under it
    assert np.all(np.diff(pick) > 0)
    # Evenly thinned: each 1 m slab along x keeps its share (5 %) of the points.
    share = np.histogram(xyz[pick, 0], bins=20, range=(0, 20))[0] / len(pick)
    assert np.allclose(share, 0.05, atol=0.01)
    assert len(decimate(xyz[:1000], 50_000)) == 1000


def test_simplify_mesh_keeps_the_surface_within_the_budget():
    xyz, faces = _floor_grid(300)  # 90k vertices, 3 m x 3 m
    keep, small = simplify_mesh(xyz, faces, 10_000)
    assert len(keep) <= 10_000 and len(small) > 10_000
    assert small.max() < len(keep) and np.all(small[:, 0] != small[:, 1])
    # The simplified surface still covers the whole floor (its triangles add up to ~9 m2).
    p = xyz[keep][small]
    area = 0.5 * np.linalg.norm(np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0]), axis=1).sum()
    assert area == pytest.approx(2.99 ** 2, rel=0.05)


def test_vertex_colors_by_label_and_confidence():
    labels = np.array([Label.FLOOR, Label.WALL, Label.OBSTACLE], np.uint8)
    rgb = np.zeros((3, 3), np.uint8)
    by_label = vertex_colors("label", rgb, labels, np.ones(3))
    assert [tuple(c) for c in by_label] == [LABEL_COLORS[Label.FLOOR], LABEL_COLORS[Label.WALL],
                                            LABEL_COLORS[Label.OBSTACLE]]
    conf = vertex_colors("confidence", rgb, labels, np.array([0.0, 0.5, 1.0]))
    assert conf[0, 2] > conf[0, 1] and conf[2, 1] > conf[2, 2]  # viridis: dark blue -> yellow
    with pytest.raises(ValueError, match="unknown colour mode"):
        vertex_colors("height", rgb, labels, np.ones(3))


def test_picking_hits_the_mesh_and_snaps_paths_onto_it():
    xyz, faces = _floor_grid(101)  # 1 m x 1 m floor
    xyz[:, 2] = 0.2 * xyz[:, 0]  # a ramp: z = 0.2 x
    picker = MeshPicker(xyz, faces)
    hit = picker.cast(np.array([0.5, 0.5, 2.0]), np.array([0.0, 0.0, -1.0]))
    assert hit is not None and np.allclose(hit.point, [0.5, 0.5, 0.1], atol=1e-5)
    assert np.linalg.norm(xyz[hit.vertex] - hit.point) < 0.01
    assert picker.cast(np.array([5.0, 5.0, 2.0]), np.array([0.0, 0.0, -1.0])) is None
    path = picker.snap_path(np.array([[0.1, 0.5, 0.0], [0.9, 0.5, 0.0]]), step_m=0.1)
    assert len(path) == 9 and np.allclose(path[:, 2], 0.2 * path[:, 0], atol=1e-5)


def test_project_and_the_frame_filters():
    world_from_cam = np.eye(4)
    K = np.array([[500.0, 0, 320], [0, 500, 240], [0, 0, 1]])
    assert project(np.array([0.2, 0.0, 2.0]), world_from_cam, K) == pytest.approx((370.0, 240.0))
    assert project(np.array([0.0, 0.0, -1.0]), world_from_cam, K) is None
    frames = [FrameInfo(0, None, 640, 480, True, verdicts={"gap": True, "dispersion": True, "depth": True, "fused": True}),
              FrameInfo(1, None, 640, 480, True, verdicts={"gap": True, "dispersion": False, "depth": False,
                                                           "fused": False}),
              FrameInfo(2, None, 640, 480, False, "no matches")]
    def pick(name, reviews=None):
        return [f.idx for f in frame_filter(name, frames, reviews or {})]
    assert pick("all frames") == [0, 1, 2] and pick("obstacle verdict") == [0]
    assert pick("modules disagree") == [1] and pick("unregistered") == [2]
    reviews = {0: {"verdict": "false_positive"}, 1: {"verdict": "false_negative"}, 2: {"verdict": "wrong_label"}}
    assert pick("false positives", reviews) == [0] and pick("missed obstacles", reviews) == [1]
    assert pick("wrong labels", reviews) == [2] and pick("reviewed", reviews | {2: {}}) == [0, 1, 2]
    assert pick("reviewed", {1: {"verdict": "true_negative"}}) == [1]
    assert frustum_color(True, None) == FRUSTUM_COLORS["obstacle"] and frustum_color(False, {}) == FRUSTUM_COLORS["free"]
    assert frustum_color(True, reviews[0]) == FRUSTUM_COLORS["false_positive"]
    assert frustum_color(False, reviews[1]) == FRUSTUM_COLORS["false_negative"]
    assert frustum_color(True, {"verdict": "true_positive"}) == FRUSTUM_COLORS["obstacle"]


def test_smooth_stroke_and_nice_lengths():
    stroke = np.array([[0.0, 0, 0], [1, 0, 0], [1, 1, 0]])
    smooth = smooth_stroke(stroke)
    assert np.allclose(smooth[0], stroke[0]) and np.allclose(smooth[-1], stroke[-1])
    assert len(smooth) > 3 and np.linalg.norm(smooth - [1, 0, 0], axis=1).min() > 0.1  # the corner is cut
    assert [nice_length(e) for e in (0.3, 4, 12, 70)] == [0.05, 0.5, 2.0, 10.0]


def test_the_label_colours_stay_apart_for_colour_blind_eyes():
    import itertools

    import cv2

    # Machado, Oliveira and Fernandes 2009, severity 1 (linear RGB).
    sims = [np.eye(3),
            np.array([[0.367322, 0.860646, -0.227968], [0.280085, 0.672501, 0.047413], [-0.011820, 0.042940, 0.968881]]),
            np.array([[0.152286, 1.052583, -0.204868], [0.114503, 0.786281, 0.099216], [-0.003882, -0.048116, 1.051998]]),
            np.array([[1.255528, -0.076749, -0.178779], [-0.078411, 0.930809, 0.147602], [0.004733, 0.691367, 0.303900]])]

    def seen(rgb, m):
        c = np.asarray(rgb, float) / 255
        lin = np.where(c <= 0.04045, c / 12.92, ((c + 0.055) / 1.055) ** 2.4)
        out = np.clip(m @ lin, 0, 1)
        s = 255 * np.where(out <= 0.0031308, 12.92 * out, 1.055 * out ** (1 / 2.4) - 0.055)
        lab = cv2.cvtColor(np.uint8([[np.round(s)]]), cv2.COLOR_RGB2LAB)[0, 0].astype(float)
        return lab * [100 / 255, 1, 1]

    shown = (Label.FLOOR, Label.WALL, Label.OBSTACLE, Label.OTHER)
    for m in sims:
        for a, b in itertools.combinations(shown, 2):
            assert np.linalg.norm(seen(LABEL_COLORS[a], m) - seen(LABEL_COLORS[b], m)) >= 30, (a, b)
