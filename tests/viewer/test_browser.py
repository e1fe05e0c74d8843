"""The viewer in a real browser (headless chromium, software WebGL) on the demo site: the 3D
canvas, a layer toggle, the frame inspector from a frustum click, stepping, a false-positive
review, a click on the map to the frames that saw it, a polyline annotation drawn with scene
clicks that survives a reload and shows in a second browser, and a GLB download.

The tests run in order on one server (each step's screenshot is in the screenshots folder)."""

from __future__ import annotations

import io
import zipfile

import numpy as np
import pytest
import trimesh
from conftest import wait_for

from backend.review import Annotation, list_annotations, save_annotation
from perception.labels import Label

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def ui(ui_factory):
    return ui_factory()


def test_page_shows_the_map_in_a_3d_canvas(ui):
    ui.settle(4)
    img = ui.canvas_pixels("01-map")
    # A map, not a blank canvas: many colours, the label colours among them.
    assert img.std() > 20 and len(np.unique(img.reshape(-1, 3) // 16, axis=0)) > 50
    floor_green = np.all(np.abs(img.astype(int) - (60, 180, 75)) < 40, axis=2).mean()
    assert floor_green > 0.01
    assert ui.session.loaded.view.site == "demo" and ui.session.loaded.view.version == "v1"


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
    # The legend follows the colouring: a scale with its numbers for the confidence.
    ui.choose("Colour by", "confidence")
    wait_for(lambda: ui.page.get_by_text("label confidence", exact=False).count() == 1, 10, "the confidence scale")
    assert ui.page.get_by_text("0.75", exact=True).count() == 1
    assert ui.page.get_by_text("obstacle", exact=True).count() == 0  # no label legend
    ui.choose("Colour by", "label")
    wait_for(lambda: ui.page.get_by_text("obstacle", exact=True).count() >= 1, 10, "the label legend back")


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
    _view_frustum(ui, 20)
    ui.canvas_pixels("04-behind-frame-20")
    ui.click_canvas(0.5, 0.5)
    wait_for(lambda: ui.session.inspector.current is not None and ui.session.inspector.current.idx == 20,
             10, "frame 20 in the inspector")
    ui.settle(1)
    ui.page.screenshot(path=str(ui.shots / "05-frame-20-inspector.png"))
    assert ui.page.get_by_text("Frame 20 ·").is_visible()
    assert ui.page.get_by_role("cell", name="gap", exact=True).is_visible()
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


def test_a_false_positive_review_is_stored(ui, viewer_ws):
    from backend.review import latest_reviews

    ui.button("false positive").click()
    review = wait_for(lambda: latest_reviews(viewer_ws, "demo", "v1").get(21), 10, "the review in the store")
    assert review["verdict"] == "false_positive" and review["author"] == "tester"
    wait_for(lambda: ui.page.get_by_text("Reviewed false positive by tester").is_visible(), 10, "the review shown")
    ui.page.screenshot(path=str(ui.shots / "07-false-positive.png"))
    ui.choose("Frames", "false positives")
    wait_for(lambda: [f.idx for f in ui.session.inspector.frames] == [21], 10, "the false-positive filter")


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
