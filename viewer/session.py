"""One browser's view of the map: its own scene (layers, colours, label filter, point budget),
its own camera and selection, and the panels (map, frame inspector, annotations) that act on it.

Everything a session draws goes to ``client.scene`` / ``client.gui``, so browsers never see each
other's layers or selections; only annotations are shared, through the store (:mod:`.annotate`).
"""

from __future__ import annotations

import io
import json
import tempfile
import threading
import time
import zipfile
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import viser

from backend.errors import MapreviewError
from backend.export import export_map
from perception.labels import Label
from reconstruction.fusion import MAP_LABELS
from viewer.access import User
from viewer.annotate import AnnotatePanel
from viewer.compare import ComparePanel
from viewer.framing import frame_box
from viewer.inspector import Inspector, frustum_color
from viewer.layers import (
    COLOR_MODES,
    LAYERS,
    legend_html,
    nice_length,
    vertex_colors,
)
from viewer.markup import md_text
from viewer.minimap import draw_views
from viewer.picking import MeshPicker

if TYPE_CHECKING:
    from viewer.app import LoadedMap, Viewer

#: The Export folder's budgets: what common BIM and mesh tools open without trouble (the demo's
#: full mesh, 3.8 M faces, is a 115 MB GLB).
EXPORT_FACES = 500_000
EXPORT_POINTS = 5_000_000
#: Frames listed with thumbnails for a clicked map point (the others are counted).
MAX_SEEN_LISTED = 8
#: A click that misses the mesh snaps to the surface nearest its ray within this angle (degrees:
#: about 15 pixels of a 60-degree view 800 pixels high).
SNAP_DEG = 1.0
#: The width (pixels, with its margin) of viser's control panel, which floats over the canvas's
#: right side; the map is framed beside it.
CONTROL_PANEL_PX = 400
#: The minimap follows the camera this long after it moves (seconds).
MINIMAP_DELAY_S = 0.4
#: The share of the free part of the canvas that a framed map fills (its larger side).
FRAME_FILL = 0.9


class Session:
    """The state and panels of one connected browser."""

    def __init__(self, viewer: Viewer, client: viser.ClientHandle, user: User | None = None):
        self.viewer, self.client = viewer, client
        #: Who the browser is (its token's user; unnamed without one, the name then typed).
        self.user = user or User(None)
        self.loaded: LoadedMap | None = None
        self._layers: dict[str, list] = {name: [] for name in LAYERS}
        self._frustums: dict[int, object] = {}
        self._selection: list = []
        self._seen_widgets: list = []
        #: The last map click: (point (3,), the frames that saw it), or None.
        self.last_selection: tuple[np.ndarray, list[int]] | None = None
        self._last_node_click = 0.0
        self.picker = _no_picker()
        self._picker_key: tuple | None = None
        self._points_pick = np.zeros(0, np.int64)
        self._faces_shown = 0
        self._draw_lock = threading.Lock()
        self._scale: list = []  # the grid, the scale bar and its label
        self._failed: tuple[str, str] | None = None  # the site/version that last failed to open
        self._minimap_lock = threading.Lock()
        self._minimap_timer: threading.Timer | None = None
        #: The last framing's (fov, aspect) and camera position (None: nothing framed yet).
        self._framed: tuple[tuple[float, float], np.ndarray] | None = None
        gui = client.gui
        client.scene.set_up_direction("+z")
        # No shadows: a fixed "sun" casts nothing meaningful indoors, and each shadow cascade draws the whole
        # mesh again (three more draws of it per frame: seconds per frame in a software renderer). No
        # environment map either (its prefiltering cost the first frame ~4 s there): a hemisphere light
        # lights what the default lights do not reach.
        client.scene.configure_default_lights(enabled=True, cast_shadow=False)
        client.scene.configure_environment_map(hdri=None)
        client.scene.add_light_hemisphere("/light", sky_color=(255, 255, 255), ground_color=(150, 150, 150), intensity=1.0)
        # A named user signs as themself; otherwise the name is typed (pre-filled on loopback only,
        # with the server's user: behind a shared token nobody should sign as the server's owner).
        self.author = gui.add_text("Your name", initial_value=self.user.name or viewer.default_author,
                                   disabled=self.user.name is not None,
                                   hint="Reviews and annotations carry this name")
        tabs = gui.add_tab_group()
        with tabs.add_tab("Map", viser.Icon.MAP):
            versions = viewer.versions()
            sites = list(versions) or ["(none)"]
            self.site = gui.add_dropdown("Site", sites, initial_value=viewer.initial[0] if viewer.initial[0] in versions
                                         else sites[0])
            self.version = gui.add_dropdown("Version", versions.get(self.site.value, ["(none)"]))
            if viewer.initial[1] in self.version.options:
                self.version.value = viewer.initial[1]
            fit = gui.add_button("Fit view", icon=viser.Icon.MAXIMIZE, hint="The whole map, between the panels")
            with gui.add_folder("Layers"):
                self.layer_on = {name: gui.add_checkbox(name, initial_value=name != "sparse points") for name in LAYERS}
                self.color = gui.add_dropdown("Colour by", COLOR_MODES, initial_value="label")
                self.labels_on = {lab: gui.add_checkbox(f"show {lab.name.lower()}", initial_value=True)
                                  for lab in MAP_LABELS}
                self.cut = gui.add_slider("Cut above (m)", min=0.5, max=10.0, step=0.1,
                                          initial_value=viewer.cut_height)
                self.budget = gui.add_number("Point budget", initial_value=viewer.point_budget, min=1000,
                                             max=5_000_000, step=1000)
                self.legend = gui.add_html(legend_html(self.color.value))
                self.info = gui.add_markdown("")
            with gui.add_folder("Minimap"):
                self.minimap = gui.add_image(np.full((120, 200, 3), 250, np.uint8), format="png")
                gui.add_markdown("From above: the drive's path (orange), your view (magenta), the frame in the "
                                 "inspector (yellow); the arrow points to the map's +y.")
            self.selection_folder = gui.add_folder("Selection")
            with self.selection_folder:
                self.selection_md = gui.add_markdown("Click the map to see the frames that saw a point.")
            with gui.add_folder("Export", expand_by_default=False):
                # Budgets that common BIM and mesh tools open (0: the whole map).
                self.export_faces = gui.add_number("Face budget", initial_value=EXPORT_FACES, min=0, max=50_000_000,
                                                   step=1000, hint="GLB, PLY: the map's mesh simplified to "
                                                   "this many faces, then the labels shown kept; IFC: the objects' "
                                                   "triangles (0: all)")
                self.export_points = gui.add_number("Export points", initial_value=EXPORT_POINTS, min=0,
                                                    max=100_000_000, step=1000, hint="LAZ, LAS, E57 (0: all)")
                formats = {fmt: gui.add_button(f"Download {fmt.upper()}", icon=viser.Icon.DOWNLOAD)
                           for fmt in ("glb", "ply", "laz", "las", "e57", "ifc")}
                gui.add_markdown("The current version, with the labels shown. GLB, PLY: the mesh; LAZ, LAS: the "
                                 "classified point cloud; E57: the cloud with the frames' images; IFC: floor slabs, "
                                 "walls and objects as building elements.")
                self.export_md = gui.add_markdown("")
                bcf = gui.add_button("Download BCF", icon=viser.Icon.DOWNLOAD)
                gui.add_markdown("The current version's annotations, as BCF 2.1 topics.")
        with tabs.add_tab("Annotate", viser.Icon.PENCIL):
            self.annotate = AnnotatePanel(self)
        with tabs.add_tab("Compare", viser.Icon.GIT_COMPARE):
            self.compare = ComparePanel(self)
        self.inspector = Inspector(self)

        self.site.on_update(lambda _: self._site_changed())
        self.version.on_update(lambda _: self.open_version())
        for name, box in self.layer_on.items():
            box.on_update(lambda _, n=name: self._set_visible(n))
        self.color.on_update(lambda _: (setattr(self.legend, "content", legend_html(self.color.value)),
                                        self._draw_map()))
        for box in self.labels_on.values():
            box.on_update(lambda _: self._draw_map())
        for h in (self.budget, self.cut):  # the comparison's points follow the map's cut and budget
            h.on_update(lambda _: (self._draw_map(), self.compare.draw_points()))
        for fmt, button in formats.items():
            button.on_click(lambda _, f=fmt: self.download(f))
        bcf.on_click(lambda _: self.download_bcf())
        fit.on_click(lambda _: self.look_at_map())
        client.scene.on_click()(self._on_scene_click)
        client.camera.on_update(lambda _: (self._camera_reported(), self.minimap_soon()))
        self.open_version()

    @property
    def author_name(self) -> str:
        """Who this browser's reviews and annotations are by: its user's name, or the typed one
        (a named user's field is only shown disabled: the name is the server's, not the field's)."""
        return self.user.name if self.user.name is not None else self.author.value.strip()

    # -- versions -------------------------------------------------------------------------------
    def _site_changed(self) -> None:
        self.version.options = self.viewer.versions().get(self.site.value, ["(none)"])
        self.open_version()
        self.compare.site_changed()

    def catalog_changed(self, before: tuple[dict[str, list[str]], dict[tuple[str, str], int]],
                        now: tuple[dict[str, list[str]], dict[tuple[str, str], int]]) -> None:
        """The store changed under the viewer (:meth:`viewer.app.Viewer._poll_catalog`; each a
        (site -> versions, (site, version) -> map run) pair): the dropdowns list what is there
        now, the shown map is read again when it was fused again (the camera stays), and a new
        map elsewhere is announced."""
        versions, runs = now
        site, version = self.site.value, self.version.value
        # Assigned options keep the value they hold (a value that is gone becomes the first option).
        if versions and self.site.options != tuple(versions):
            self.site.options = list(versions)
        if versions.get(site) and self.version.options != tuple(versions[site]):
            self.version.options = versions[site]
        for key in sorted(runs.keys() - before[1].keys()):
            if key != (site, version):
                self.notify("A new map is ready", f"{key[0]}/{key[1]}: pick it under Site and Version")
        if runs.get((site, version)) != before[1].get((site, version)):
            self.notify("The map was updated", f"{site}/{version} was processed again; showing the new map")
            self.open_version()

    def show_version(self, site: str, version: str) -> None:
        """Switch this browser to site/version (as the dropdowns would), when not shown already."""
        if self.site.value != site:
            self.site.value = site  # opens that site's newest version
        if self.version.value != version:
            self.version.value = version

    def open_version(self) -> None:
        """Load the chosen site/version and draw every layer; frame it when it is another map
        than the one shown (a reload of the same version keeps the camera). A version that
        cannot be shown clears the scene and says so once."""
        site, version = self.site.value, self.version.value
        try:
            loaded = self.viewer.load(site, version)
        except MapreviewError as exc:
            self._clear_map(str(exc))
            if self._failed != (site, version):  # a site switch asks twice (site, then its version)
                self._failed = (site, version)
                self.notify("Cannot open the map", str(exc), error=True)
            return
        self._failed = None
        moved = self.loaded is None or (self.loaded.view.site, self.loaded.view.version) != (site, version)
        self.loaded = loaded
        self.clear_selection()
        with self.client.atomic():
            self._draw_map()
            self._draw_cameras()
            self.annotate.refresh()
        self.inspector.refresh_frames()
        if moved:
            self.look_at_map()
        self.minimap_soon()

    def _clear_map(self, why: str) -> None:
        """Nothing shown: every layer, the selection, the frames and the grid go; ``why`` is said."""
        with self._draw_lock:
            self.loaded = None
            self._picker_key = None
            self.picker = _no_picker()
            self.clear_selection()
            for layer in LAYERS:
                if layer != "annotations":  # the annotation panel's own
                    self._replace(layer, [])
            self._frustums = {}
            for h in self._scale:
                h.remove()
            self._scale = []
        self.annotate.drop_drawn()
        self.inspector.clear()
        self.info.content = f"**Nothing to show:** {md_text(why)}"
        self.minimap.image = np.full((120, 200, 3), 250, np.uint8)

    @property
    def shown_labels(self) -> set[Label]:
        return {lab for lab, box in self.labels_on.items() if box.value}

    def free_region(self) -> tuple[float, float, float, float]:
        """The part of the canvas the panels leave free: (left, top, right, bottom) fractions.
        The inspector's dock narrows the canvas; the control panel floats over its right side."""
        width = self.client.camera.image_width or 1280
        right = CONTROL_PANEL_PX if CONTROL_PANEL_PX < 0.6 * width else 0  # a narrow window stacks the panels
        return 0.0, 0.0, 1.0 - right / width, 1.0

    def minimap_soon(self) -> None:
        """Redraw the minimap within ``MINIMAP_DELAY_S`` (one redraw for a burst of camera moves)."""
        with self._minimap_lock:
            if self._minimap_timer is None:
                self._minimap_timer = threading.Timer(MINIMAP_DELAY_S, self.draw_minimap)
                self._minimap_timer.daemon = True
                self._minimap_timer.start()

    def draw_minimap(self) -> None:
        """The floor plan with the camera path, this browser's view and the inspector's frame."""
        with self._minimap_lock:
            self._minimap_timer = None
        lm = self.loaded
        if lm is None:
            return
        cam = self.client.camera
        frame = self.inspector.current
        seen = None if frame is None or frame.world_from_cam is None else \
            (frame.world_from_cam[:3, 3], frame.world_from_cam[:3, 2])
        here = np.asarray(cam.position, float)
        aspect = cam.aspect if cam.image_height else 1.0
        self.minimap.image = draw_views(lm.plan(float(self.cut.value)), (here, np.asarray(cam.look_at) - here), seen,
                                        fov_rad=2 * float(np.arctan(np.tan(cam.fov / 2) * aspect)))  # horizontal

    def _camera_reported(self) -> None:
        """The browser reported its camera: frame the map again while the camera is where the
        last framing put it but the canvas's shape is not what it assumed (a session's first
        view, before the canvas's size was known; a resized window)."""
        cam, framed = self.client.camera, self._framed
        if framed is None or self.loaded is None or not cam.image_height:
            return
        lens, position = framed
        if abs(lens[1] - float(cam.aspect)) > 1e-3 and \
                np.linalg.norm(np.asarray(cam.position) - position) < 0.01 * (1 + np.linalg.norm(position)):
            self.look_at_map()

    def look_at_map(self) -> None:
        """An oblique view of the whole map (below the cut), 50 degrees down, in the middle of the
        canvas's free part (between the panels), filling most of it (:func:`viewer.framing.frame_box`)."""
        if self.loaded is None:
            return
        cam = self.client.camera
        lens = (float(cam.fov), float(cam.aspect) if cam.image_height else 16 / 9)
        lo, hi = self.loaded.bounds
        top = np.r_[hi[:2], min(hi[2], float(self.cut.value))]  # what is shown: nothing above the cut
        view = frame_box(lo, top, *lens, self.free_region(), fill=FRAME_FILL)
        self._framed = (lens, view.position)
        self.fly_to(view.position, view.look_at)

    # -- layers ---------------------------------------------------------------------------------
    def _replace(self, layer: str, handles: list) -> None:
        reused = {h.name for h in handles}  # a node added under an old one's name has replaced it already
        for h in self._layers[layer]:
            if h.name not in reused:
                h.remove()
        self._layers[layer] = handles
        for h in handles:
            h.visible = self.layer_on[layer].value

    def _set_visible(self, layer: str) -> None:
        for h in self._layers[layer]:
            h.visible = self.layer_on[layer].value

    def shown(self, labels: np.ndarray, xyz: np.ndarray) -> np.ndarray:
        """(N,) bool: vertices with a label shown and below the cut height."""
        return self.loaded.shown(frozenset(self.shown_labels), float(self.cut.value), xyz, labels)

    def _draw_map(self) -> None:
        """Mesh, point cloud, sparse points, grid and scale bar, in the colour, label filter and
        cut height chosen (one redraw at a time: GUI callbacks run in parallel threads)."""
        with self._draw_lock:
            self._draw_map_now()

    def _draw_map_now(self) -> None:
        lm = self.loaded
        if lm is None:
            return
        scene, view, disp = self.client.scene, lm.view, lm.display
        mode = self.color.value
        parts = []
        shown_key = (lm.view.map_run, frozenset(self.shown_labels), float(self.cut.value))
        if shown_key != self._picker_key:  # a colour change keeps the picker (its BVH takes ~0.3 s)
            # Clicks hit what this browser shows (not the hidden ceiling above the cut).
            self._picker_key = shown_key
            if disp is None:
                self.picker = _no_picker()
            else:
                shown = self.shown(disp.labels, disp.xyz)
                sub = disp.subset(shown)
                self.picker = MeshPicker(sub.xyz, sub.faces)
            self._faces_shown = 0 if disp is None else len(sub.faces)
        glb = lm.mesh_glb(shown_key[1], shown_key[2], mode)
        if glb is not None:
            parts.append(scene.add_glb("/map/mesh", glb, cast_shadow=False, receive_shadow=False))
        self._replace("mesh", parts)
        points = []
        mesh = view.mesh
        if mesh is not None and len(mesh.xyz):
            pick, passed = lm.cloud(shown_key[1], shown_key[2], int(self.budget.value))
            self._points_pick = pick
            # Thinned points grow (up to 5x) so that the cloud still looks closed.
            size = lm.point_size * min(np.sqrt(passed / max(len(pick), 1)), 5.0)
            colors = vertex_colors(mode, mesh.rgb[pick], mesh.labels[pick], mesh.confidence[pick])
            far = float(np.abs(mesh.xyz).max())
            points.append(scene.add_point_cloud(
                "/map/points", mesh.xyz[pick], colors, point_size=float(size),
                precision="float32" if far > 100 else "float16"))
            self.info.content = (f"map: {len(mesh.xyz):,} vertices, {len(mesh.faces):,} faces; shown: "
                                 f"{self._faces_shown:,} faces, {len(pick):,} points" + self._warnings())
        else:
            self.info.content = "This version has no fused map yet (`mapreview process`)." + self._warnings()
        self._replace("point cloud", points)
        sparse = []
        if len(view.sparse_xyz):
            sparse.append(scene.add_point_cloud("/map/sparse", view.sparse_xyz, view.sparse_rgb,
                                                point_size=float(lm.point_size) * 2))
        self._replace("sparse points", sparse)
        self._draw_scale()

    def _warnings(self) -> str:
        """The version's alignment warnings as markdown lines (empty when there are none)."""
        a = self.loaded.view.alignment
        return "".join(f"  \n**warning:** {w}" for w in ([] if a is None else a.warnings()))

    def _draw_scale(self) -> None:
        lo, hi = self.loaded.bounds
        length = nice_length(float(max(hi[0] - lo[0], hi[1] - lo[1])))
        start = np.array([lo[0], lo[1] - 0.1 * length, 0.0])
        bar = np.array([[start, start + [length, 0, 0]]])
        scene = self.client.scene
        if self.loaded.view.metric:
            text = f"{length:g} m" if length >= 1 else f"{length * 100:g} cm"
        else:  # SfM units: no metres to show
            text = f"{length:g} units (unscaled)"
        self._scale = [
            scene.add_grid("/grid", width=float(hi[0] - lo[0]) + 2, height=float(hi[1] - lo[1]) + 2,
                           cell_size=0.5, section_size=1.0, plane="xy",
                           position=tuple(np.r_[(lo[:2] + hi[:2]) / 2, -0.002])),
            scene.add_line_segments("/scale/bar", bar, (20, 20, 20), thickness=max(length / 40, 0.01)),
            scene.add_label("/scale/label", text, position=tuple(start + [length / 2, -0.05 * length, 0]))]

    def _draw_cameras(self) -> None:
        """The camera path and one frustum (with its thumbnail) per registered frame."""
        lm, scene = self.loaded, self.client.scene
        for h in self._frustums.values():
            h.remove()
        self._frustums = {}
        registered = [f for f in lm.view.frames if f.world_from_cam is not None]
        path = []
        if len(registered) > 1:
            c = np.array([f.world_from_cam[:3, 3] for f in registered])
            path.append(scene.add_line_segments("/cameras/path", np.stack([c[:-1], c[1:]], axis=1),
                                                (250, 160, 30), thickness=0.01))
        self._replace("camera path", path)
        reviews = lm.reviews()
        for f in registered:
            fy = f.K[1, 1]
            colour = frustum_color(f.obstacle, reviews.get(f.idx))
            h = scene.add_camera_frustum(
                f"/cameras/frame-{f.idx}", fov=float(2 * np.arctan(f.height / (2 * fy))), aspect=f.width / f.height,
                scale=lm.frustum_scale, color=colour, image=lm.thumbnail(f.idx), format="jpeg",
                wxyz=viser.transforms.SO3.from_matrix(f.world_from_cam[:3, :3]).wxyz,
                position=f.world_from_cam[:3, 3])
            h.on_click(lambda _, i=f.idx: self._frustum_clicked(i))
            self._frustums[f.idx] = h
        self._layers["frustums"] = list(self._frustums.values())
        self._set_visible("frustums")

    def _frustum_clicked(self, idx: int) -> None:
        if self.annotate.drawing:
            return  # while drawing, a click places a point on the surface behind the frustum
        self._last_node_click = time.monotonic()
        self.inspector.open(idx)

    # -- clicks on the map ------------------------------------------------------------------------
    def _on_scene_click(self, event: viser.SceneClickEvent) -> None:
        if time.monotonic() - self._last_node_click < 0.3 or self.loaded is None:
            return  # the click opened a frame (its frustum was in front)
        hit = self.picker.cast_near(np.asarray(event.ray_origin), np.asarray(event.ray_direction), SNAP_DEG)
        if hit is None:
            why = f"no surface shown within {SNAP_DEG:g}° of the click; click on the mesh (or show more labels)"
            if self.annotate.drawing:
                self.notify("No point placed: the click missed the map", why[0].upper() + why[1:] + ".")
            else:
                self.selection_md.content = f"The click missed the map: {md_text(why)}."
            return
        if self.annotate.drawing:
            self.annotate.add_point(hit.point)
        else:
            self.select(hit.point)

    def clear_selection(self) -> None:
        for h in self._selection + self._seen_widgets:
            h.remove()
        self._selection, self._seen_widgets = [], []
        self.selection_md.content = "Click the map to see the frames that saw a point."

    def select(self, point: np.ndarray) -> list[int]:
        """Mark a map point (world, metres) and list the frames that saw it; returns their indices."""
        self.clear_selection()
        lm = self.loaded
        mesh = lm.view.mesh
        vertex, seen = lm.near(point)
        frames = [int(i) for i in seen]
        self._selection.append(self.client.scene.add_icosphere(
            "/selection", radius=lm.frustum_scale / 6, color=(255, 0, 255), position=tuple(point)))
        label = Label(int(mesh.labels[vertex])).name.lower()
        self.selection_md.content = (
            f"**Point** ({point[0]:.2f}, {point[1]:.2f}, {point[2]:.2f}) m  \n"
            f"label **{label}**, confidence {mesh.confidence[vertex]:.2f}  \n"
            f"seen by {len(frames)} frame(s)" + (f"; the first {MAX_SEEN_LISTED}:" if len(frames) > MAX_SEEN_LISTED
                                                  else (":" if frames else "")))
        gui = self.client.gui
        with self.selection_folder:
            for idx in frames[:MAX_SEEN_LISTED]:
                self._seen_widgets.append(gui.add_image(lm.thumbnail(idx), label=f"frame {idx}", format="jpeg"))
                button = gui.add_button(f"Open frame {idx}")
                button.on_click(lambda _, i=idx, p=point: self.inspector.open(i, mark=p))
                self._seen_widgets.append(button)
        self.last_selection = (point, frames)
        return frames

    # -- camera, export, messages ---------------------------------------------------------------------
    def fly_to(self, position, look_at, up=(0.0, 0.0, 1.0), fov: float | None = None) -> None:
        with self.client.atomic():
            self.client.camera.up_direction = tuple(up)
            self.client.camera.position = tuple(position)
            self.client.camera.look_at = tuple(look_at)
            if fov is not None:
                self.client.camera.fov = fov

    def camera_state(self) -> dict:
        cam = self.client.camera
        return {"position": [float(x) for x in cam.position], "look_at": [float(x) for x in cam.look_at],
                "up": [float(x) for x in cam.up_direction]}

    def download(self, fmt: str) -> None:
        """Export the current version (labels shown) and send it to this browser."""
        lm = self.loaded
        if lm is None:
            return
        root = self.viewer.workspace.root / "exports" / "viewer"
        root.mkdir(parents=True, exist_ok=True)
        with tempfile.TemporaryDirectory(dir=root) as tmp:
            out = Path(tmp) / f"{lm.view.site}-{lm.view.version}.{fmt}"
            busy = self.client.add_notification(f"Exporting {fmt.upper()}", "reading the map", loading=True,
                                                with_close_button=False)

            def progress(step: str, fraction: float) -> None:
                busy.body = f"{step} ({100 * fraction:.0f} %)"

            faces, points = int(self.export_faces.value or 0), int(self.export_points.value or 0)
            try:
                files = export_map(self.viewer.workspace, lm.view.site, lm.view.version, fmt, out,
                                   labels=self.shown_labels, root=root, progress=progress,
                                   max_faces=faces if faces and fmt in ("glb", "ply", "ifc") else None,
                                   max_points=points if points and fmt in ("las", "laz", "e57") else None)
            except MapreviewError as exc:
                self.notify("Export failed", str(exc), error=True)
                return
            finally:
                busy.remove()
            if fmt == "glb":
                name, content = out.name, out.read_bytes()
            else:
                buf = io.BytesIO()
                with zipfile.ZipFile(buf, "w", zipfile.ZIP_DEFLATED) as z:
                    for f in files:
                        z.write(f, f.name)
                name, content = out.with_suffix(f".{fmt}.zip").name, buf.getvalue()
            sidecar = json.loads(files[-1].read_text())
            if "ifc" in sidecar:
                held = (f"{sum(sidecar['ifc']['elements'].values())} elements, {sidecar['ifc']['triangles']:,} of "
                        f"{sidecar['ifc']['triangles_fused']:,} object triangles")
            elif "points" in sidecar:
                held = f"{sidecar['points']:,} points"
            else:
                held = f"{sidecar['faces']:,} of {sidecar['faces_fused']:,} faces"
            self.export_md.content = f"Last download: `{name}`, {len(content) / 1e6:.1f} MB, {held}."
        self.client.send_file_download(name, content, save_immediately=True)

    def download_bcf(self, version: str | None = None, annotations: list | None = None,
                     name: str | None = None) -> None:
        """Send a BCF 2.1 file of a version's annotations (default: the current version, all of
        them) to this browser."""
        from backend.bcf import export_bcf

        lm = self.loaded
        if lm is None:
            return
        site, version = lm.view.site, version or lm.view.version
        root = self.viewer.workspace.root / "exports" / "viewer"
        root.mkdir(parents=True, exist_ok=True)
        with tempfile.TemporaryDirectory(dir=root) as tmp:
            out = Path(tmp) / (name or f"{site}-{version}.bcf")
            try:
                export_bcf(self.viewer.workspace, site, version, out, annotations=annotations)
            except MapreviewError as exc:
                self.notify("BCF export failed", str(exc), error=True)
                return
            self.client.send_file_download(out.name, out.read_bytes(), save_immediately=True)

    def notify(self, title: str, body: str, error: bool = False) -> None:
        self.client.add_notification(title, body, auto_close_seconds=None if error else 4.0,
                                     color="red" if error else None)


def _no_picker() -> MeshPicker:
    """A picker that hits nothing: no mesh shown."""
    return MeshPicker(np.zeros((0, 3)), np.zeros((0, 3)))
