"""The comparison view in a real browser (headless chromium, software WebGL) on the demo site's
v1 → v2 comparison (the demo computes it): open it, the A/B toggle, the distance heatmap and
its tolerance slider, a change object picked from the list (the frames of A and B side by
side), an annotation made from it, and the comparison's BCF download.

The tests run in order on one server (each step's screenshot is in the screenshots folder)."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import wait_for

from backend.bcf import read_bcf
from backend.review import list_annotations
from viewer.compare import KIND_COLORS, VERSION_COLORS, change_name

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def ui(ui_factory):
    return ui_factory()


def _share(img: np.ndarray, colour, tol: int = 40) -> float:
    """The share of the image's pixels within ``tol`` of an RGB colour."""
    return float(np.all(np.abs(img.astype(int) - colour) < tol, axis=2).mean())


def _red_share(img: np.ndarray) -> float:
    """The share of strongly red pixels (the heatmap's beyond-tolerance colours)."""
    r, g, b = (img[..., i].astype(int) for i in range(3))
    return float(((r > 120) & (g < 70) & (b < 70)).mean())


def _slider(ui, label: str):
    return ui.page.locator(f"xpath=//*[normalize-space(text())='{label}']/ancestor::div"
                           "[contains(@class, 'mantine-Flex-root')][1]//*[@role='slider']").first


def test_opening_the_comparison_overlays_both_versions(ui):
    ui.page.get_by_role("tab", name="Compare").click()
    panel = ui.session.compare
    assert (panel.a.value, panel.b.value) == ("v1", "v2")
    ui.button("Open comparison").click()
    opened = wait_for(lambda: panel.current, 30, "the comparison opened")
    c = opened.comparison
    assert (c.version_a, c.version_b, c.status) == ("v1", "v2", "registered")
    assert not ui.session.layer_on["mesh"].value  # the comparison's points replace the map
    wait_for(lambda: ui.page.get_by_text("registered to", exact=False).first.is_visible(), 10, "the summary")
    ui.look(*_overview(ui))
    # Both versions' points drawn, each in its colour (the software renderer takes a while).
    (img,) = wait_for(lambda: _both(ui.canvas_pixels("c01-overlay")), 30, "both versions on the canvas")
    a_share, b_share = _share(img, VERSION_COLORS["a"]), _share(img, VERSION_COLORS["b"])

    ui.button("A only").click()
    wait_for(lambda: panel.shown == "A only", 5, "the A toggle")
    ui.settle(2)
    only_a = ui.canvas_pixels("c02-a-only")
    assert _share(only_a, VERSION_COLORS["b"]) < 0.2 * b_share and _share(only_a, VERSION_COLORS["a"]) > a_share
    ui.button("A and B").click()
    wait_for(lambda: panel.shown == "A and B", 5, "both versions")


def _both(img: np.ndarray) -> tuple[np.ndarray] | None:
    return (img,) if min(_share(img, VERSION_COLORS[s]) for s in "ab") > 0.01 else None


def _overview(ui):
    """A view from above of the whole comparison (A's bounds)."""
    xyz = ui.session.compare.current.states["a"]["xyz"]
    lo, hi = np.percentile(xyz, 2, axis=0), np.percentile(xyz, 98, axis=0)
    centre = (lo + hi) / 2 * [1, 1, 0]
    return centre + [0, -0.4 * (hi[1] - lo[1]) - 1, 1.1 * max(hi[:2] - lo[:2])], centre


def test_the_tolerance_slider_grades_the_heatmap(ui):
    panel = ui.session.compare
    ui.choose("Colour", "distance")
    wait_for(lambda: panel.colouring.value == "distance", 5, "the heatmap")
    slider = _slider(ui, "Tolerance (m)")
    slider.click()
    slider.press("Home")
    wait_for(lambda: abs(panel.tolerance.value - 0.01) < 1e-6, 10, "the tolerance at its minimum")
    ui.settle(2)
    tight = ui.canvas_pixels("c03-heatmap-1cm")
    slider.press("End")
    wait_for(lambda: abs(panel.tolerance.value - 0.5) < 1e-6, 10, "the tolerance at its maximum")
    ui.settle(2)
    loose = ui.canvas_pixels("c04-heatmap-50cm")
    # At 1 cm much of the surface is beyond the tolerance (stereo depth is not that good); at
    # 50 cm only what really changed is.
    a = panel.current.states["a"]
    seen = a["state"] != 2
    beyond = [float((a["distance_m"][seen] > t).mean()) for t in (0.01, 0.5)]
    assert beyond[0] > 2 * beyond[1]
    assert _red_share(tight) > 2 * _red_share(loose) and _red_share(tight) > 0.02
    assert ui.page.get_by_text("0 – 50 cm").is_visible()  # the legend follows the slider


def test_picking_a_change_shows_the_frames_of_a_and_b(ui):
    panel = ui.session.compare
    changes = panel.current.comparison.changes
    k = next(i for i, o in enumerate(changes, start=1) if o.kind == "moved")
    before = np.asarray(ui.session.client.camera.position)
    assert panel.change is None  # opening shows the whole comparison; nothing is picked yet
    ui.choose("Change", change_name(k, changes[k - 1]))
    wait_for(lambda: panel.change == k and panel.pair.visible, 10, "the change picked")
    o = changes[k - 1]
    wait_for(lambda: np.linalg.norm(np.asarray(ui.session.client.camera.look_at)[:2] - o.centre[:2]) < 0.2, 10,
             "the camera at the change")
    assert np.linalg.norm(np.asarray(ui.session.client.camera.position) - before) > 0.5
    pair = panel.pair.image
    assert pair.shape[1] > 2 * pair.shape[0]  # two frames side by side
    # The box is drawn on both frames, in the moved kind's colour.
    half = pair.shape[1] // 2
    for side in (pair[24:, :half], pair[24:, half:]):
        assert _share(side, KIND_COLORS["moved"], 30) > 0.001
    ui.settle(2)
    ui.page.screenshot(path=str(ui.shots / "c05-change-before-after.png"))
    assert ui.page.locator("img").count() >= 1


def test_an_annotation_made_from_a_change_remembers_both_versions(ui, viewer_ws):
    panel = ui.session.compare
    k = panel.change
    o = panel.selected()
    ui.button("annotate this change").click()
    wait_for(lambda: ui.session.annotate.link is not None, 10, "the pre-filled drawing")
    assert ui.session.annotate.tool.value == "polygon" and len(ui.session.annotate.points) == len(o.outline)
    ui.page.get_by_role("tab", name="Annotate").click()
    ui.settle(1)
    ui.page.screenshot(path=str(ui.shots / "c06-annotate-change.png"))
    ui.button("Save annotation").click()
    (ann,) = wait_for(lambda: list_annotations(viewer_ws, "demo", "v1"), 10, "the annotation in the store")
    assert (ann.kind, ann.compare_version, ann.change_id, ann.category) == ("polygon", "v2", k, "moved object")
    assert ann.title.startswith(f"moved {o.label} #{k}") and ann.author == "tester"
    xy = np.asarray(ann.points)[:, :2]
    assert np.all(xy >= o.box_min[:2] - 0.01) and np.all(xy <= o.box_max[:2] + 0.01)


def test_the_comparisons_annotations_download_as_bcf(ui, tmp_path):
    ui.page.get_by_role("tab", name="Compare").click()
    with ui.page.expect_download(timeout=60_000) as dl:
        ui.button("Download BCF").click()
    path = tmp_path / dl.value.suggested_filename
    dl.value.save_as(path)
    assert path.name == "demo-v1-vs-v2.bcf"
    version, topics = read_bcf(path)
    assert version == "2.1" and len(topics) == 1
    ann, _ = topics[0]
    assert ann.title.startswith("moved") and ann.category == "moved object" and len(ann.points) >= 3
