"""The viewer in a real browser (headless chromium, software WebGL) on the demo site: the 3D
canvas, a layer toggle, the frame inspector from a frustum click, stepping, a false-positive
review, a click on the map to the frames that saw it, a polyline annotation drawn with scene
clicks that survives a reload and shows in a second browser, and a GLB download.

The tests run in order on one server (each step's screenshot is in the screenshots folder)."""

from __future__ import annotations

import io
import json
import zipfile
from pathlib import Path

import numpy as np
import pytest
import trimesh
from conftest import wait_for

from backend.review import Annotation, list_annotations, save_annotation
from perception.labels import LABEL_COLORS, Label

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def ui(ui_factory):
    return ui_factory()


def _map_box(img: np.ndarray) -> tuple[int, int, int, int] | None:
    """(x0, y0, x1, y1) of the pixels in the floor, wall or obstacle colour, None when none are."""
    colours = np.array([LABEL_COLORS[lab] for lab in (Label.FLOOR, Label.WALL, Label.OBSTACLE)])
    near = np.abs(img[:, :, None, :].astype(int) - colours[None, None]).max(axis=3).min(axis=2) < 45
    ys, xs = np.nonzero(near)
    if len(xs) < 200:
        return None
    # The 0.5th..99.5th percentiles: a stray frustum or speck does not make the box.
    x0, x1 = np.percentile(xs, [0.5, 99.5])
    y0, y1 = np.percentile(ys, [0.5, 99.5])
    return int(x0), int(y0), int(x1), int(y1)


def _assert_framed(img: np.ndarray) -> None:
    """The map lies inside the canvas's free part (``img``: the canvas left of the control panel)
    and its box covers at least 30 % of it."""
    box = _map_box(img)
    assert box is not None, "no map on the canvas"
    x0, y0, x1, y1 = box
    h, w = img.shape[:2]
    assert x0 > 2 and y0 > 2 and x1 < w - 3 and y1 < h - 3, f"the map {box} runs off the free area ({w} x {h})"
    assert (x1 - x0) * (y1 - y0) >= 0.3 * w * h, f"the map {box} covers too little of the free area ({w} x {h})"


def test_page_shows_the_map_in_a_3d_canvas(ui):
    ui.settle(4)
    img = ui.canvas_pixels("01-map")
    # A map, not a blank canvas: many colours, the label colours among them.
    assert img.std() > 20 and len(np.unique(img.reshape(-1, 3) // 16, axis=0)) > 50
    floor_green = np.all(np.abs(img.astype(int) - LABEL_COLORS[Label.FLOOR]) < 40, axis=2).mean()
    assert floor_green > 0.01
    assert ui.session.loaded.view.site == "demo" and ui.session.loaded.view.version == "v1"
    _assert_framed(img)  # framed between the panels on load
    # The minimap: the floor plan, the drive's path and this browser's view on it.
    from viewer.minimap import CAMERA_COLOR, PATH_COLOR

    wait_for(lambda: ui.session.minimap.image.shape[0] > 150, 10, "the minimap")
    plan = ui.session.minimap.image
    assert np.all(plan == CAMERA_COLOR, axis=2).any() and np.all(plan == PATH_COLOR, axis=2).sum() > 50
    assert ui.page.get_by_text("Minimap", exact=True).is_visible()


def test_toggling_layers_changes_the_scene(ui):
    before = ui.canvas_pixels("02-layers-on")
    for name in ("mesh", "point cloud"):
        ui.checkbox(name).click()
    wait_for(lambda: not ui.session.layer_on["mesh"].value and not ui.session.layer_on["point cloud"].value,
             5, "the layer switches to reach the server")
    ui.settle(2)
    after = ui.canvas_pixels("03-mesh-and-points-off")
    changed = np.abs(before.astype(int) - after.astype(int)).max(axis=2) > 30
    assert changed.mean() > 0.05  # the map's pixels are gone; the frustums and grid stay
    for name in ("mesh", "point cloud"):
        ui.checkbox(name).click()
    wait_for(lambda: ui.session.layer_on["mesh"].value, 5, "the mesh back on")
    # The legend follows the colouring: a scale with its numbers for the confidence. (The frame
    # inspector may say "obstacle" too, in a module's verdict: the legend's is one more.)
    obstacle = ui.page.get_by_text("obstacle", exact=True)
    with_legend = obstacle.count()
    assert with_legend >= 1
    ui.choose("Colour by", "confidence")
    wait_for(lambda: ui.page.get_by_text("label confidence", exact=False).count() == 1, 10, "the confidence scale")
    assert ui.page.get_by_text("0.75", exact=True).count() == 1
    wait_for(lambda: obstacle.count() == with_legend - 1, 10, "no label legend")
    ui.choose("Colour by", "label")
    wait_for(lambda: obstacle.count() == with_legend, 10, "the label legend back")


def _view_frustum(ui, idx):
    """Put the browser's camera above and behind frame ``idx``, looking down (60 degrees) at the
    centre of its frustum's image (which viser draws about 1.9 x its scale ahead of it)."""
    f = ui.session.loaded.view.frame(idx)
    R, c = f.world_from_cam[:3, :3], f.world_from_cam[:3, 3]
    y = np.tan(np.arctan(f.height / (2 * f.K[1, 1])))
    depth = ui.session.loaded.frustum_scale / np.cbrt(y * y * f.width / f.height / 3)
    target = c + R[:, 2] * depth
    ahead = R[:, 2] * np.array([1, 1, 0]) / np.linalg.norm(R[:2, 2])
    ui.look(target - 0.6 * ahead + np.array([0, 0, 1.04]), target)


def test_a_frustum_click_opens_the_frame_in_the_inspector(ui):
    before = ui.session.minimap.image
    _view_frustum(ui, 20)
    wait_for(lambda: not np.array_equal(ui.session.minimap.image, before), 10, "the minimap following the camera")
    ui.canvas_pixels("04-behind-frame-20")
    ui.click_canvas(0.5, 0.5)
    wait_for(lambda: ui.session.inspector.current is not None and ui.session.inspector.current.idx == 20,
             10, "frame 20 in the inspector")
    ui.settle(1)
    ui.page.screenshot(path=str(ui.shots / "05-frame-20-inspector.png"))
    assert ui.page.get_by_text("Frame 20 ·").is_visible()
    assert ui.page.get_by_role("cell", name="gap", exact=True).is_visible()
    assert ui.page.get_by_text("fused VP", exact=True).is_visible()  # the overlay's legend, beside the image
    # Each boundary says which side of it is "obstacle" (the paper's dispersion boundary here).
    assert ui.page.get_by_role("cell", name="x > 1.510", exact=True).is_visible()
    # Inside the drive the depth module counted the drive's 3D points, and says so.
    rule = "px standing in the path; walls, their foot and specks excepted"
    assert ui.page.get_by_role("cell", name=rule).first.is_visible()


def test_next_steps_to_the_following_frame(ui):
    ui.button("next ▶").click()
    wait_for(lambda: ui.session.inspector.current.idx == 21, 10, "frame 21 in the inspector")
    wait_for(lambda: ui.page.get_by_text("Frame 21 ·").is_visible(), 10, "frame 21's details in the page")
    ui.page.screenshot(path=str(ui.shots / "06-frame-21.png"))


def _step_to(ui, want_obstacle: bool) -> int:
    """Step (next ▶) from the current frame to the next perceived frame whose verdict is ``want_obstacle``."""
    for _ in range(len(ui.session.loaded.view.frames)):
        f = ui.session.inspector.current
        if "fused" in f.verdicts and f.obstacle == want_obstacle:
            return f.idx
        ui.button("next ▶").click()
        wait_for(lambda i=f.idx: ui.session.inspector.current.idx != i, 10, "the next frame")
    raise AssertionError(f"no {'obstacle' if want_obstacle else 'free'} frame after frame 21")


def test_triage_offers_the_reviews_that_fit_the_verdict(ui, viewer_ws, tmp_path):
    from backend.cli import main
    from backend.review import latest_reviews

    # An obstacle frame offers "false positive", not "missed obstacle".
    fp = _step_to(ui, True)
    wait_for(lambda: ui.page.get_by_text(f"Frame {fp} ·").is_visible(), 10, f"frame {fp}'s details in the page")
    assert ui.button("false positive").is_visible() and ui.page.get_by_role("button", name="missed obstacle").count() == 0
    ui.button("false positive").click()
    review = wait_for(lambda: latest_reviews(viewer_ws, "demo", "v1").get(fp), 10, "the review in the store")
    assert review["verdict"] == "false_positive" and review["author"] == "tester" and review["obstacle"] is False
    wait_for(lambda: ui.page.get_by_text("Reviewed false positive by tester").is_visible(), 10, "the review shown")
    ui.page.screenshot(path=str(ui.shots / "07-false-positive.png"))
    # A free frame offers "missed obstacle", not "false positive".
    fn = _step_to(ui, False)
    wait_for(lambda: ui.button("missed obstacle").is_visible(), 10, "the free frame's reviews")
    assert ui.page.get_by_role("button", name="false positive").count() == 0
    assert ui.button("correctly free").is_visible() and ui.button("wrong label").is_visible()
    ui.button("missed obstacle").click()
    review = wait_for(lambda: latest_reviews(viewer_ws, "demo", "v1").get(fn), 10, "the second review")
    assert review["verdict"] == "false_negative" and review["obstacle"] is True
    wait_for(lambda: ui.page.get_by_text("Reviewed missed obstacle by tester").is_visible(), 10, "the review shown")
    ui.page.screenshot(path=str(ui.shots / "07b-missed-obstacle.png"))
    # The frame list filters by each review; the reviews are a benchmark of the site's own.
    ui.choose("Frames", "missed obstacles")
    wait_for(lambda: [f.idx for f in ui.session.inspector.frames] == [fn], 10, "the missed-obstacle filter")
    ui.choose("Frames", "false positives")
    wait_for(lambda: [f.idx for f in ui.session.inspector.frames] == [fp], 10, "the false-positive filter")
    out = tmp_path / "reviews.json"
    assert main(["--workspace", str(viewer_ws.root), "eval", "obstacles", "--from-reviews", "demo", "v1",
                 "--json", str(out)]) == 0
    scored = json.loads(out.read_text())
    view = ui.session.loaded.view
    assert scored["dataset"] == "reviews of demo/v1" and scored["frames"] == 2
    assert {r["image"]: r["obstacle"] for r in scored["per_image"]} == {view.frame(fp).image.name: False,
                                                                       view.frame(fn).image.name: True}
    assert scored["always_obstacle"]["recall"] == 1.0 and scored["always_obstacle"]["precision"] == 0.5


def _floor_spots(ui, n):
    """Look down at the floor beside a frame's camera (half a metre to its side) and return
    ``n`` canvas spots there that show the map (the drive's map differs from run to run: the
    first of a few such views that has them)."""
    for idx in (10, 16, 24, 32):
        for side in (0.5, -0.5):
            T = ui.session.loaded.view.frame(idx).world_from_cam
            c = (T[:3, 3] - side * T[:3, 0]) * np.array([1, 1, 0])
            ui.look(c + np.array([0.0, -1.0, 3.0]), c)
            try:
                return ui.surface_spots(n)
            except AssertionError:
                continue
    raise AssertionError(f"no view beside the drive shows {n} spots of the map")


def test_a_map_click_lists_the_frames_that_saw_the_point(ui):
    fx, fy, _ = _floor_spots(ui, 1)[0]
    ui.click_canvas(fx, fy)
    point, frames = wait_for(lambda: ui.session.last_selection, 10, "a map selection")
    assert len(frames) >= 2 and abs(point[2]) < 0.5
    button = ui.button(f"Open frame {frames[0]}")
    wait_for(button.is_visible, 10, "the list of frames")
    ui.page.screenshot(path=str(ui.shots / "08-map-click.png"))
    ui.choose("Frames", "all frames")
    button.click()
    wait_for(lambda: ui.session.inspector.current.idx == frames[0], 10, "the frame that saw it")
    ui.page.screenshot(path=str(ui.shots / "09-frame-with-the-point.png"))


def test_a_polyline_drawn_with_scene_clicks_persists(ui, ui_factory, viewer_ws):
    ui.page.get_by_role("tab", name="Annotate").click()
    ui.choose("Tool", "polyline")
    wait_for(lambda: ui.session.annotate.drawing, 5, "the polyline tool")
    spots = _floor_spots(ui, 3)
    for i, (fx, fy, expected) in enumerate(spots):
        ui.click_canvas(fx, fy)
        wait_for(lambda n=i + 1: len(ui.session.annotate.points) == n, 10, f"point {i + 1} of the polyline")
        # The browser's click ray hit the surface where the server expects it.
        assert np.linalg.norm(ui.session.annotate.points[i] - expected) < 0.1
    ui.fill("Title", "blocked route by the door")
    ui.choose("Category", "blocked route")
    wait_for(lambda: ui.session.annotate.title.value == "blocked route by the door", 5, "the title")
    ui.page.screenshot(path=str(ui.shots / "10-drawing.png"))
    ui.button("Save annotation").click()
    (ann,) = wait_for(lambda: list_annotations(viewer_ws, "demo", "v1"), 10, "the annotation in the store")
    assert ann.kind == "polyline" and ann.title == "blocked route by the door" and ann.author == "tester"
    assert len(ann.points) == 3 and ann.category == "blocked route" and ann.camera is not None
    assert 0.1 < ann.length_m < 20

    ui.page.reload()
    reloaded = wait_for(lambda: [s for s in ui.viewer.sessions.values() if s is not ui.session and s.loaded
                                 and s.client.client_id > ui.session.client.client_id], 60, "the reloaded page")[-1]
    wait_for(lambda: [a.title for a in reloaded.annotate.annotations] == ["blocked route by the door"], 10,
             "the annotation after a reload")
    ui.session = reloaded
    ui.page.wait_for_selector("text=Cut above (m)", timeout=60_000)
    ui.settle(2)
    ui.canvas_pixels("11-after-reload")

    other = ui_factory()  # a second browser (its own context: its own storage and camera)
    assert [a.title for a in other.session.annotate.annotations] == ["blocked route by the door"]
    other.canvas_pixels("12-second-browser")
    # A change made elsewhere (another browser, another process) reaches it by the store poll
    # (every second): within 3 s, a margin for a loaded machine (1.5 s failed once beside evaluations).
    save_annotation(viewer_ws, "demo", "v1", Annotation(kind="measurement", points=[[0, 0, 0], [1, 0, 0]],
                                                          title="door width", author="other"))
    wait_for(lambda: len(other.session.annotate.annotations) == 2, 3.0, "the new annotation in the other browser")
    other.close()


def _download(ui, tmp_path, fmt: str) -> Path:
    """Click the Export folder's *Download FMT* and save what the browser receives."""
    with ui.page.expect_download(timeout=120_000) as dl:
        ui.button(f"Download {fmt}").click()
    path = tmp_path / dl.value.suggested_filename
    dl.value.save_as(path)
    return path


def _unzipped(path: Path, names: list[str]) -> dict[str, bytes]:
    with zipfile.ZipFile(path) as z:
        assert sorted(z.namelist()) == names
        return {n: z.read(n) for n in names}


def test_downloads_follow_the_label_filter_and_load_in_their_libraries(ui, tmp_path):
    ui.page.get_by_role("tab", name="Map").click()
    for name in ("show other", "show wall", "show obstacle"):  # the download follows the label filter
        ui.checkbox(name).click()
    wait_for(lambda: ui.session.shown_labels == {Label.FLOOR}, 10, "the floor-only filter")
    ui.page.get_by_text("Export", exact=True).click()
    path = _download(ui, tmp_path, "GLB")
    assert path.name == "demo-v1.glb"
    scene = trimesh.load(path)
    assert set(scene.graph.nodes_geometry) == {"floor"}
    floor = scene.geometry["floor"].vertices
    # Y up, metres: the floor lies at y = 0 and spans metres of the corridor in x and z.
    assert abs(np.median(floor[:, 1])) < 0.05 and np.percentile(np.abs(floor[:, 1]), 90) < 0.1
    assert np.ptp(floor[:, 0]) > 2 and np.ptp(floor[:, 2]) > 5
    faces = len(scene.geometry["floor"].faces)
    assert faces <= 500_000  # the Export folder's default face budget
    wait_for(lambda: "Last download: `demo-v1.glb`" in ui.session.export_md.content, 10, "the download's size")
    # A smaller budget, a smaller file: the map simplified to at most 20 000 faces, its floor shown.
    ui.fill("Face budget", "20000")
    wait_for(lambda: ui.session.export_faces.value == 20000, 10, "the face budget")
    (tmp_path / "small").mkdir()
    small = _download(ui, tmp_path / "small", "GLB")
    coarse = trimesh.load(small)
    assert 1_000 <= len(coarse.geometry["floor"].faces) <= 20_000 < faces
    assert small.stat().st_size < 0.5 * path.stat().st_size
    assert f"{small.stat().st_size / 1e6:.1f} MB" in ui.session.export_md.content
    ui.fill("Face budget", "500000")
    # The classified point cloud, the same filter: a zip of the LAZ and its sidecar.
    path = _download(ui, tmp_path, "LAZ")
    assert path.name == "demo-v1.laz.zip"
    import laspy

    las = laspy.read(io.BytesIO(_unzipped(path, ["demo-v1.laz", "demo-v1.laz.json"])["demo-v1.laz"]))
    assert las.header.point_count > 10_000 and set(np.unique(las.classification)) == {2}  # floor: ASPRS ground
    assert abs(np.median(las.z)) < 0.05  # Z up, the floor at z = 0
    # The building model, the same filter: the floor slab alone, with its property set.
    path = _download(ui, tmp_path, "IFC")
    assert path.name == "demo-v1.ifc.zip"
    import ifcopenshell
    import ifcopenshell.util.element

    (tmp_path / "demo-v1.ifc").write_bytes(_unzipped(path, ["demo-v1.ifc", "demo-v1.ifc.json"])["demo-v1.ifc"])
    model = ifcopenshell.open(str(tmp_path / "demo-v1.ifc"))
    assert len(model.by_type("IfcSlab")) >= 1 and not model.by_type("IfcWall")
    assert not model.by_type("IfcBuildingElementProxy")
    assert ifcopenshell.util.element.get_psets(model.by_type("IfcSlab")[0])["Mapreview_Map"]["Label"] == "floor"


def _label_share(img: np.ndarray) -> float:
    """The share of ``img``'s pixels in the floor, wall or obstacle colour (the map, coloured by label)."""
    colours = np.array([LABEL_COLORS[lab] for lab in (Label.FLOOR, Label.WALL, Label.OBSTACLE)])
    return float((np.abs(img[:, :, None, :].astype(int) - colours[None, None]).max(axis=3).min(axis=2) < 45).mean())


def _view_centre(ui, name: str) -> np.ndarray:
    """The 40 x 40 pixels at the middle of the camera's view (the canvas's centre), saved as NAME.png."""
    import cv2

    path = ui.shots / f"{name}.png"
    ui.page.screenshot(path=str(path))
    img = cv2.imread(str(path))[:, :, ::-1]
    box = ui.canvas_box()
    cx, cy = int(box["x"] + box["width"] / 2), int(box["y"] + box["height"] / 2)
    return img[cy - 20:cy + 20, cx - 20:cx + 20]


def test_view_from_a_frame_shows_the_map_and_the_frame_over_it(ui):
    ui.page.get_by_role("tab", name="Map").click()
    for lab, box in ui.session.labels_on.items():  # the download test left the floor alone
        if not box.value:
            ui.checkbox(f"show {lab.name.lower()}").click()
    wait_for(lambda: len(ui.session.shown_labels) == 4, 10, "every label shown again")
    ui.choose("Frames", "all frames")
    insp = ui.session.inspector
    while not insp.current.registered or insp.current.idx < 10:
        ui.button("next ▶").click()
        ui.page.wait_for_timeout(300)
    idx = insp.current.idx
    ui.button("View from this frame").click()
    centre = insp.current.world_from_cam[:3, 3]
    wait_for(lambda: np.linalg.norm(np.asarray(ui.session.client.camera.position) - centre) < 0.01, 10,
             "the camera at the frame")
    ui.settle(2)
    # Its own frustum and its neighbours' just ahead would fill the view: they hide, as does the path.
    assert not any(h.visible for h in ui.session._frustums.values())
    mid = _view_centre(ui, "13-view-from-frame")
    assert _label_share(mid) > 0.8  # the map, not the frustum's picture of the frame
    # The frame over the map, opaque: the image centre is the frame's picture, no label colours.
    ui.fill("Frame over the map", "1")
    wait_for(lambda: insp._overlay, 10, "the frame's image over the map")
    ui.settle(2)
    over = _view_centre(ui, "14-frame-over-the-map")
    assert _label_share(over) < 0.2
    # Leaving the frame brings its frustum back and drops the overlay.
    ui.session.look_at_map()
    wait_for(lambda: ui.session._frustums[idx].visible and not insp._overlay, 10, "the frustum back")
    ui.fill("Frame over the map", "0")


def test_a_drawing_click_beside_the_map_snaps_and_one_that_misses_says_so(ui):
    ui.page.get_by_role("tab", name="Annotate").click()
    ui.choose("Tool", "polyline")
    wait_for(lambda: ui.session.annotate.drawing and not ui.session.annotate.points, 5, "a new polyline")
    ui.session.look_at_map()
    ui.settle(2)
    picker, snap, miss = ui.session.picker, None, None
    for fy in np.linspace(0.45, 0.95, 21):  # below the browser's "software WebGL" notice and ours
        for fx in np.linspace(0.05, 0.45, 17):  # left of the control panel
            o, d = ui.ray(fx, fy)
            if picker.cast(o, d) is not None:
                continue
            near = picker.cast_near(o, d, 1.0)
            if near is not None and snap is None and picker.cast_near(o, d, 0.3) is None:
                snap = (fx, fy, near.point)
            if near is None and picker.cast_near(o, d, 3.0) is None and miss is None:
                miss = (fx, fy)
    assert snap is not None and miss is not None
    ui.click_canvas(snap[0], snap[1])
    wait_for(lambda: len(ui.session.annotate.points) == 1, 10, "the snapped point")
    # It snapped to a vertex of the shown surface within the 1-degree cone around the click's
    # ray (the browser's ray differs from ours by its pixel rounding: at an edge the nearest
    # vertex in the cone can be another).
    placed = ui.session.annotate.points[0]
    assert np.linalg.norm(picker.vertices - placed, axis=1).min() < 1e-4
    o, d = ui.ray(snap[0], snap[1])
    angle = np.degrees(np.arccos(np.clip((placed - o) @ d / np.linalg.norm(placed - o), -1, 1)))
    assert angle <= 1.3
    ui.click_canvas(*miss)
    wait_for(lambda: ui.page.get_by_text("No point placed: the click missed the map").count() >= 1, 10,
             "the missed click's message")
    assert len(ui.session.annotate.points) == 1  # nothing added
    ui.page.screenshot(path=str(ui.shots / "15-missed-click.png"))
    ui.choose("Tool", "off")


def test_a_site_without_a_map_shows_one_message_and_no_stale_map(ui_factory, viewer_ws, tmp_path):
    import shutil

    from backend.cli import main

    frames = sorted((viewer_ws.version_dir("demo", "v1")).glob("frames-*/*.png"))[:5]
    for f in frames:
        shutil.copy(f, tmp_path / f.name)
    assert main(["--workspace", str(viewer_ws.root), "ingest", "bare", "v1", str(tmp_path)]) == 0
    other = ui_factory()  # a new browser lists the new site
    other.settle(3)
    _assert_framed(other.canvas_pixels("16-before-the-site-switch"))
    other.choose("Site", "bare")
    wait_for(lambda: other.session.loaded is None, 20, "the bare site")
    other.settle(3)
    assert other.page.get_by_text("Cannot open the map").count() == 1  # one message, not two
    assert other.page.get_by_text("mapreview process bare v1").count() >= 1  # what to run
    img = other.canvas_pixels("17-site-without-a-map")
    assert _map_box(img) is None  # the previous site's map is gone
    other.choose("Site", "demo")
    wait_for(lambda: other.session.loaded is not None and other.session.loaded.view.site == "demo", 60, "demo again")
    other.settle(4)
    _assert_framed(other.canvas_pixels("18-after-the-site-switch"))
    other.close()


def test_two_browsers_editing_one_annotation_the_later_is_told_and_shown_the_other(ui_factory, viewer_ws):
    ann = save_annotation(viewer_ws, "demo", "v1", Annotation(kind="measurement", points=[[0, 0, 0], [1.5, 0, 0]],
                                                                title="shelf gap", author="other"))
    first, second = ui_factory(), ui_factory()
    name = f"shelf gap · {ann.annotation_id[:6]}"
    for u in (first, second):  # both open it for editing
        wait_for(lambda u=u: any(a.annotation_id == ann.annotation_id for a in u.session.annotate.annotations), 10,
                 "the annotation in both browsers")
        u.page.get_by_role("tab", name="Annotate").click()
        u.choose("Annotation", name)
        wait_for(lambda u=u: u.session.annotate.pick.value == name, 5, "the annotation picked")
        u.button("edit").click()
        # (the edit is set before its notice is written: wait for the notice; a reshape says "reshaping")
        wait_for(lambda u=u: "editing “shelf gap”" in u.session.annotate.progress.content, 5, "the edit's notice")
    first.fill("Note", "the gap is 1.5 m: enough for the robot")
    wait_for(lambda: first.session.annotate.note.value.startswith("the gap is 1.5 m"), 5, "the first note")
    first.page.keyboard.press("Escape")  # the Tab after the note opened the Status list
    first.button("Save annotation").click()
    wait_for(lambda: next(a.revision for a in list_annotations(viewer_ws, "demo", "v1")
                          if a.annotation_id == ann.annotation_id) == 2, 10, "the first edit stored")
    second.fill("Note", "too narrow")
    wait_for(lambda: second.session.annotate.note.value == "too narrow", 5, "the second note")
    second.page.keyboard.press("Escape")
    second.button("Save annotation").click()
    # The later writer is told, and shown the first one's version; the first edit stands.
    wait_for(lambda: second.page.get_by_text("Your edit was not saved").count() >= 1, 10, "the conflict notice")
    assert second.page.get_by_text("was changed by tester", exact=False).count() >= 1
    wait_for(lambda: "enough for the robot" in second.session.annotate.list_md.content, 5, "their version shown")
    second.page.screenshot(path=str(second.shots / "19-edit-conflict.png"))
    (stored,) = [a for a in list_annotations(viewer_ws, "demo", "v1") if a.annotation_id == ann.annotation_id]
    assert stored.note == "the gap is 1.5 m: enough for the robot" and stored.revision == 2
    # Saving again, knowingly, applies the second edit over the first.
    second.button("Save annotation").click()
    wait_for(lambda: next(a.note for a in list_annotations(viewer_ws, "demo", "v1")
                          if a.annotation_id == ann.annotation_id) == "too narrow", 10, "the second edit stored")
    first.close()
    second.close()
