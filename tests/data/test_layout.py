"""Random sites: a closed floor plan, drivable paths, obstacles off the paths, a remodel of every
kind, and the truth of what each drive saw."""

from __future__ import annotations

import math
from collections import Counter

import numpy as np
import pytest

from data.demo_drive import DriveConfig, generate_site
from data.layout import SeenGrid, random_site
from data.paths import RoundedPath
from data.scene import build_site, site_changes

SEEDS = range(1, 9)


def _inside(layout, xy: np.ndarray) -> np.ndarray:
    inside = np.zeros(len(xy), bool)
    for rects, _ in layout.floors.values():
        for x0, y0, x1, y1 in rects:
            inside |= (xy[:, 0] >= x0) & (xy[:, 0] <= x1) & (xy[:, 1] >= y0) & (xy[:, 1] <= y1)
    return inside


def _wall_distance(layout, xy: np.ndarray) -> np.ndarray:
    best = np.full(len(xy), np.inf)
    for a, b in layout.walls:
        a, b = np.asarray(a), np.asarray(b)
        t = np.clip(((xy - a) @ (b - a)) / ((b - a) @ (b - a)), 0, 1)
        best = np.minimum(best, np.linalg.norm(xy - (a + t[:, None] * (b - a)), axis=1))
    return best


def test_rounded_path_is_continuous_and_has_its_length():
    path = RoundedPath(((0, 0), (4, 0), (4, 3), (1, 3)), radius=1.0)
    assert path.length == pytest.approx(4 + 3 + 3 - 4 * 1 + 2 * (math.pi / 2), abs=1e-9)
    pts = path.polyline(0.01)
    steps = np.linalg.norm(np.diff(pts, axis=0), axis=1)
    assert steps.max() < 0.0101  # no jumps at the joins of runs and arcs
    assert path.pose(path.length)[1] == pytest.approx(math.pi)
    assert np.allclose(path.pose(path.length)[0], (1, 3))


@pytest.mark.parametrize("seed", SEEDS)
def test_random_site_is_closed_and_drivable(seed):
    site = random_site(seed)
    layout = site.layout
    assert random_site(seed) == site  # the seed decides everything
    ends = Counter(p for seg in layout.walls for p in seg)
    assert set(ends.values()) == {2}  # every wall meets another at both ends: the plan is closed
    for version, path in site.paths.items():
        pts = path.polyline(0.05)
        assert _inside(layout, pts).all(), version
        assert _wall_distance(layout, pts).min() >= 0.3, version  # the robot never scrapes a wall
        for obj in build_site(version, layout):
            if obj.placement is not None:
                lo, hi = obj.mesh.bounds
                near = (pts[:, 0] > lo[0] - 0.2) & (pts[:, 0] < hi[0] + 0.2) & (pts[:, 1] > lo[1] - 0.2) & (
                    pts[:, 1] < hi[1] + 0.2)
                assert not near.any(), (version, obj.name)  # nor drives through an obstacle
    kinds = {c["change"] for c in site_changes("v1", "v2", layout)}
    assert kinds == {"removed", "moved", "added"}
    assert site.paths["v2"].pose(0)[0] @ np.ones(2) != site.paths["v1"].pose(0)[0] @ np.ones(2)  # starts later


def test_random_site_truth_says_what_each_drive_saw(tmp_path):
    cfg = DriveConfig(seed=3, layout="random", width=160, height=120, workers=1)
    site = generate_site(tmp_path, cfg)
    assert site["site"] == "random-3"
    expected = {c["object"]: c["expected"] for c in site["changes"]}
    # The first obstacle of v1 stands where v2 (which starts 2.5 m further on) never looks.
    assert expected["bin_1"] == "unobserved"
    assert site["changes"][0]["observed"]["from"]["seen"] > 0.3
    assert sum(e != "unobserved" for e in expected.values()) >= 3
    for c in site["changes"]:
        if c["expected"] == "unobserved":
            continue
        grid = SeenGrid.load(tmp_path / ("v2" if "footprint_from" in c else "v1") / "seen-grid.npz")
        box = c.get("footprint_from") or c["footprint_to"]
        assert grid.share_seen(box) > 0.3, c["object"]  # the other drive looked at the place
    grid = SeenGrid.load(tmp_path / "v2" / "seen-grid.npz")
    start = [c for c in site["changes"] if c["object"] == "bin_1"][0]["footprint_from"]
    assert grid.share_seen(start) < 0.2
