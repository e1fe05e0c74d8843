"""The comparison view: two versions of a site in A's world frame (B brought there by the
stored registration, :mod:`backend.compare`).

What a browser sees of it:

- the analysed points of A and of B, each version its own colour (overlay), or one of them
  (the A/B toggle);
- or a heatmap of each point's distance to the other version, graded up to a tolerance (metres,
  a slider) and red beyond it; surface the other drive never looked at is *unobserved* and drawn
  apart in pale grey (or hidden), never as change;
- the change objects (added / removed / moved, label, size) as boxes in the scene and as a list:
  picking one flies there and shows the best frame of A and of B side by side (before, after)
  with the object's box drawn on both;
- "annotate this change": a polygon pre-filled with the object's footprint, a title and a
  category, saved on version A and remembering B and the change's number;
- the comparison's annotations as a BCF file.
"""

from __future__ import annotations

import threading
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import cv2
import numpy as np
import viser

from backend.compare import Comparison, compare_versions, load_comparison
from backend.errors import MapreviewError
from backend.lod import decimate
from backend.mapview import FrameInfo, load_frames
from backend.workspace import Workspace
from reconstruction.changes import SAME, UNOBSERVED, ChangeConfig, ChangeObject
from viewer.markup import md_text

if TYPE_CHECKING:
    from viewer.app import Viewer
    from viewer.session import Session

SHOW = ("A and B", "A only", "B only")
COLOURING = ("version", "distance")
VERSION_COLORS = {"a": (40, 110, 220), "b": (245, 140, 20)}
UNOBSERVED_COLOR = (205, 205, 212)
KIND_COLORS = {"added": (20, 170, 60), "removed": (215, 30, 30), "moved": (150, 60, 220)}
#: What "annotate this change" files a change under.
KIND_CATEGORY = {"added": "new object", "removed": "removed object", "moved": "moved object"}
#: Width (pixels) of each frame in the before / after pair.
PAIR_WIDTH = 320
_NONE = "(none)"
#: The change list's first entry: picking any change (the first included) is then a change of value.
_PICK = "(pick a change)"


def distance_colors(distance_m: np.ndarray, state: np.ndarray, tolerance_m: float) -> np.ndarray:
    """(N, 3) uint8 heatmap colours: a distance within the tolerance goes from dark blue (0 m)
    to pale yellow (the tolerance); beyond it red, darker up to three tolerances; unobserved
    points are pale grey.

    Args:
        distance_m: (N,) metres to the other version's nearest point (inf: none within 1 m).
        state: (N,) :data:`~reconstruction.changes.SAME` / ``CHANGED`` / ``UNOBSERVED``.
    """
    tol = max(float(tolerance_m), 1e-3)
    d = np.nan_to_num(np.asarray(distance_m, np.float32), nan=np.inf, posinf=np.inf)
    t = np.clip(d / tol, 0, 1)
    near = np.array([30, 50, 140], np.float32) * (1 - t[:, None]) + np.array([250, 235, 150], np.float32) * t[:, None]
    over = np.clip((d - tol) / (2 * tol), 0, 1)[:, None]
    far = np.array([240, 40, 30], np.float32) * (1 - over) + np.array([140, 0, 0], np.float32) * over
    out = np.where((d > tol)[:, None], far, near)
    out[np.asarray(state) == UNOBSERVED] = UNOBSERVED_COLOR
    return out.astype(np.uint8)


def heat_legend_html(tolerance_m: float) -> str:
    """The heatmap's colour scale with its numbers, and the unobserved colour."""
    stops = ", ".join(f"rgb{tuple(int(c) for c in distance_colors(np.array([f * tolerance_m]), np.array([SAME]), tolerance_m)[0])}"
                      for f in np.linspace(0, 1, 6))
    swatch = 'display:inline-block;width:11px;height:11px;margin:0 4px 0 10px'
    return (f'<div style="font-size:0.8em">distance to the other version<br>'
            f'<span style="display:inline-block;width:120px;height:10px;background:linear-gradient(to right,{stops})">'
            f'</span> 0 – {tolerance_m * 100:.0f} cm'
            f'<span style="{swatch};background:rgb(240,40,30)"></span>beyond'
            f'<span style="{swatch};background:rgb{UNOBSERVED_COLOR}"></span>unobserved</div>')


def version_legend_html(a: str, b: str) -> str:
    swatch = 'display:inline-block;width:11px;height:11px;margin:0 4px 0 10px'
    return (f'<div style="font-size:0.8em"><span style="{swatch};background:rgb{VERSION_COLORS["a"]}"></span>A: {a}'
            f'<span style="{swatch};background:rgb{VERSION_COLORS["b"]}"></span>B: {b}'
            f'<span style="{swatch};background:rgb{UNOBSERVED_COLOR}"></span>unobserved by the other</div>')


def change_name(k: int, o: ChangeObject) -> str:
    """The list entry of change number ``k``: kind, label, size (and how far it moved)."""
    sx, sy, sz = o.size
    moved = f" · {o.distance_m:.2f} m" if o.distance_m is not None else ""
    return f"#{k} {o.kind} {o.label} · {sx:.2f}×{sy:.2f}×{sz:.2f} m{moved}"


def box_corners(lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """(8, 3) corners of an axis-aligned box; corner i has bit 0 → x, bit 1 → y, bit 2 → z of hi."""
    i = np.arange(8)
    return np.where(np.c_[i & 1, i & 2, i & 4] > 0, hi, lo).astype(float)


_EDGES = [(a, a | bit) for a in range(8) for bit in (1, 2, 4) if not a & bit]


def draw_box(img: np.ndarray, corners: np.ndarray, world_from_cam: np.ndarray, K: np.ndarray, scale: float,
             colour: tuple[int, int, int]) -> None:
    """Draw a box's 12 edges (corners (8, 3) in the frame's world) on ``img`` (BGR, the frame
    resized by ``scale``); edges behind the camera are skipped."""
    cam = np.linalg.inv(world_from_cam)
    pc = corners @ cam[:3, :3].T + cam[:3, 3]
    uv = (pc / np.maximum(pc[:, 2:], 1e-6)) @ K.T
    for a, b in _EDGES:
        if pc[a, 2] > 0.05 and pc[b, 2] > 0.05:
            pa, pb = (uv[a, :2] * scale).round().astype(int), (uv[b, :2] * scale).round().astype(int)
            cv2.line(img, tuple(int(v) for v in pa), tuple(int(v) for v in pb), colour[::-1], 2, cv2.LINE_AA)


def _panel(frame: FrameInfo | None, caption: str, corners: np.ndarray | None, colour: tuple[int, int, int],
           width: int) -> np.ndarray:
    height = width * 3 // 4
    img = cv2.imread(str(frame.image)) if frame is not None else None
    if img is None:
        img = np.full((height, width, 3), 70, np.uint8)
        cv2.putText(img, "no frame shows it" if frame is None else "image missing", (10, height // 2),
                    cv2.FONT_HERSHEY_SIMPLEX, 0.6, (255, 255, 255), 1, cv2.LINE_AA)
    else:
        scale = width / img.shape[1]
        img = cv2.resize(img, (width, round(img.shape[0] * scale)), interpolation=cv2.INTER_AREA)
        if corners is not None and frame.world_from_cam is not None:
            draw_box(img, corners, frame.world_from_cam, frame.K, scale, colour)
        img = cv2.resize(img, (width, height)) if img.shape[0] != height else img
    bar = np.full((24, width, 3), 250, np.uint8)
    cv2.putText(bar, caption, (6, 17), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (20, 20, 20), 1, cv2.LINE_AA)
    return np.vstack([bar, img])


def frame_pair(frame_a: FrameInfo | None, frame_b: FrameInfo | None, corners_a: np.ndarray | None,
               corners_b: np.ndarray | None, captions: tuple[str, str], colour: tuple[int, int, int],
               width: int = PAIR_WIDTH) -> np.ndarray:
    """(h, 2 · width + 4, 3) uint8 RGB: frame A (before) and frame B (after) side by side, each
    with its caption and the change's box drawn where that frame sees it (corners (8, 3) in
    that frame's own world)."""
    left = _panel(frame_a, captions[0], corners_a, colour, width)
    right = _panel(frame_b, captions[1], corners_b, colour, width)
    gap = np.full((left.shape[0], 4, 3), 255, np.uint8)
    return cv2.cvtColor(np.hstack([left, gap, right]), cv2.COLOR_BGR2RGB)


@dataclass
class OpenComparison:
    """A stored comparison with its per-point states, as the sessions share it (read-only)."""

    workspace: Workspace
    comparison: Comparison
    states: dict[str, dict[str, np.ndarray]] | None  #: see :meth:`Comparison.states`; None when refused
    _shown: dict[tuple, tuple[np.ndarray, int]] = field(default_factory=dict)
    _frames: dict[str, dict[int, FrameInfo]] = field(default_factory=dict)
    _lock: threading.Lock = field(default_factory=threading.Lock)

    def best_frame(self, version: str, frames: list[int]) -> FrameInfo | None:
        """The first of ``frames`` of ``version`` (A or B), or None (each version's frames are
        read once, without its map)."""
        if not frames:
            return None
        with self._lock:
            if version not in self._frames:
                self._frames[version] = {f.idx: f for f in load_frames(self.workspace, self.comparison.site, version)}
            return self._frames[version].get(int(frames[0]))

    def shown(self, side: str, cut_m: float, unobserved: bool, budget: int) -> tuple[np.ndarray, int]:
        """(P,) indices of ``side``'s ("a" / "b") points a browser gets: at most ``cut_m`` high
        (the map's cut: the ceiling hides the rest from above), unobserved ones only when asked,
        voxel-decimated to ``budget``; and how many there were before decimating."""
        key = (side, round(float(cut_m), 3), bool(unobserved), int(budget))
        with self._lock:
            if key not in self._shown:
                st = self.states[side]
                keep = st["xyz"][:, 2] <= cut_m
                if not unobserved:
                    keep &= st["state"] != UNOBSERVED
                keep = np.flatnonzero(keep)
                if len(self._shown) >= 16:
                    self._shown.pop(next(iter(self._shown)))
                self._shown[key] = keep[decimate(st["xyz"][keep], budget)], len(keep)
            return self._shown[key]


def open_comparison(viewer: Viewer, site: str, a: str, b: str) -> OpenComparison | None:
    """The stored comparison of site/B against site/A (None when not compared), read once for
    all browsers and again when it was computed again."""
    c = load_comparison(viewer.workspace, site, a, b)
    if c is None:
        return None
    cache = viewer.comparisons
    key = (site, a, b, str(c.states_path))
    with viewer.comparison_lock:
        if key not in cache:
            for old in [k for k in cache if k[:3] == key[:3]]:
                del cache[old]
            cache[key] = OpenComparison(viewer.workspace, c, c.states() if c.status == "registered" else None)
        return cache[key]


class ComparePanel:
    """The "Compare" tab of one session."""

    def __init__(self, session: Session):
        self.session = session
        self.current: OpenComparison | None = None
        self.change: int | None = None  #: the change picked (its number, from 1)
        self._nodes: list = []
        self._boxes: list = []
        self._lock = threading.Lock()
        gui = session.client.gui
        versions = self._versions()
        self.a = gui.add_dropdown("Version A", versions)
        self.b = gui.add_dropdown("Version B", versions)
        self._default_pair()
        self.open_button = gui.add_button("Open comparison", icon=viser.Icon.GIT_COMPARE)
        self.compute_button = gui.add_button("Compare now", icon=viser.Icon.PLAYER_PLAY, visible=False)
        self.summary = gui.add_markdown("Pick two versions of the site and open their comparison.")
        self.show = gui.add_button_group("Show", SHOW)
        self.colouring = gui.add_dropdown("Colour", COLOURING)
        self.tolerance = gui.add_slider("Tolerance (m)", min=0.01, max=0.5, step=0.01,
                                        initial_value=ChangeConfig().distance_m)
        self.unobserved = gui.add_checkbox("show unobserved", initial_value=True)
        self.legend = gui.add_html("")
        self.pick = gui.add_dropdown("Change", (_NONE,))
        self.list_md = gui.add_markdown("")
        self.pair = gui.add_image(np.full((PAIR_WIDTH * 3 // 4 + 24, 2 * PAIR_WIDTH + 4, 3), 235, np.uint8),
                                  format="jpeg", visible=False)
        self.actions = gui.add_button_group("This change", ("fly to", "annotate this change"))
        self.bcf = gui.add_button("Download BCF", icon=viser.Icon.DOWNLOAD)
        self.close_button = gui.add_button("Close comparison")
        self.shown = "A and B"
        self.open_button.on_click(lambda _: self.open())
        self.compute_button.on_click(lambda _: self.compute())
        self.show.on_click(lambda e: self._show(e.target.value))
        for h in (self.colouring, self.tolerance, self.unobserved):
            h.on_update(lambda _: self.draw_points())
        self.pick.on_update(lambda _: self._picked())
        self.actions.on_click(lambda e: self.fly_to() if e.target.value == "fly to" else self.annotate_change())
        self.bcf.on_click(lambda _: self.download_bcf())
        self.close_button.on_click(lambda _: self.close())

    # -- choosing the pair -------------------------------------------------------------------------
    def _versions(self) -> list[str]:
        return self.session.viewer.versions().get(self.session.site.value, []) or [_NONE]

    def _default_pair(self) -> None:
        """B = the site's newest version, A = the one before it."""
        opts = list(self.a.options)
        self.b.value = opts[-1]
        self.a.value = opts[-2] if len(opts) > 1 else opts[0]

    def site_changed(self) -> None:
        """The session's site changed: offer its versions, and drop a comparison of another site."""
        if self.current is not None and self.current.comparison.site != self.session.site.value:
            self.close()
        opts = self._versions()
        self.a.options, self.b.options = opts, opts
        self._default_pair()

    @property
    def site(self) -> str:
        return self.session.site.value

    def open(self) -> OpenComparison | None:
        """Open the stored comparison of the chosen A and B (offer to compute it when missing)."""
        s, a, b = self.session, self.a.value, self.b.value
        if a == b or _NONE in (a, b):
            self.summary.content = "Pick two different versions: A (before) and B (after)."
            return None
        try:
            opened = open_comparison(s.viewer, self.site, a, b)
        except MapreviewError as exc:
            s.notify("Cannot open the comparison", str(exc), error=True)
            return None
        if opened is None:
            self.compute_button.visible = True
            self.summary.content = (f"**{b}** has not been compared with **{a}** yet: press *Compare now*, or run "
                                    f"`mapreview compare {self.site} {a} {b}`.")
            return None
        self.compute_button.visible = False
        c = opened.comparison
        if c.status != "registered":
            self.close()
            self.summary.content = f"**{b} was not registered to {a}**: {md_text(c.reason)}"
            return opened
        with self._lock:
            self.current, self.change = opened, None
            s.show_version(self.site, a)  # the comparison lies in A's world frame: A's frames and annotations
            for layer in ("mesh", "point cloud"):  # the comparison's points replace the map's
                s.layer_on[layer].value = False
            self.summary.content = _summary(c)
            names = [change_name(k, o) for k, o in enumerate(c.changes, start=1)]
            self.pick.options = [_PICK, *names] if names else [_NONE]
            self.pick.value = self.pick.options[0]
            self.list_md.content = (f"{len(names)} change object(s): " + ", ".join(
                f"{sum(o.kind == k for o in c.changes)} {k}" for k in ("added", "removed", "moved"))
                                    if names else "No change object: the versions agree where both looked.")
            self.pair.visible = False
            self.draw_points()
            self._draw_boxes()
        return opened

    def compute(self) -> None:
        """Run the compare stage for the chosen pair (in this request's thread), then open it."""
        s, a, b = self.session, self.a.value, self.b.value
        self.compute_button.disabled = True
        s.notify("Comparing", f"{self.site}: {b} against {a} (this takes a while) …")
        try:
            compare_versions(s.viewer.workspace, self.site, a, b)
        except MapreviewError as exc:
            s.notify("Comparison failed", str(exc), error=True)
            return
        finally:
            self.compute_button.disabled = False
        self.open()

    def close(self) -> None:
        """Remove the comparison from the scene and show the map again."""
        with self._lock:
            for h in self._nodes + self._boxes:
                h.remove()
            self._nodes, self._boxes = [], []
            was_open, self.current, self.change = self.current is not None, None, None
            self.pick.options = [_NONE]
            self.list_md.content, self.legend.content = "", ""
            self.pair.visible = False
        if was_open:
            for layer in ("mesh", "point cloud"):
                self.session.layer_on[layer].value = True
        self.summary.content = "Pick two versions of the site and open their comparison."

    # -- drawing -------------------------------------------------------------------------------------
    def _show(self, which: str) -> None:
        self.shown = which
        self.draw_points()

    def draw_points(self) -> None:
        """The analysed points of A and / or B, by version or by distance (the tolerance's)."""
        cur = self.current
        if cur is None or cur.states is None:
            return
        scene = self.session.client.scene
        tol = float(self.tolerance.value)
        nodes = []
        for side in "ab":
            if self.shown != "A and B" and self.shown[0].lower() != side:
                continue
            st = cur.states[side]
            keep, passed = cur.shown(side, float(self.session.cut.value), self.unobserved.value,
                             int(self.session.budget.value) // (1 if self.shown != "A and B" else 2))
            if self.colouring.value == "distance":
                colors = distance_colors(st["distance_m"][keep], st["state"][keep], tol)
            else:
                colors = np.tile(np.array(VERSION_COLORS[side], np.uint8), (len(keep), 1))
                colors[st["state"][keep] == UNOBSERVED] = UNOBSERVED_COLOR
            nodes.append(scene.add_point_cloud(f"/compare/{side}", st["xyz"][keep], colors,
                                               point_size=_point_size(passed, len(keep))))
        for h in self._nodes:
            if h.name not in {n.name for n in nodes}:
                h.remove()
        self._nodes = nodes
        c = cur.comparison
        self.legend.content = (heat_legend_html(tol) if self.colouring.value == "distance"
                               else version_legend_html(c.version_a, c.version_b))

    def _draw_boxes(self) -> None:
        scene = self.session.client.scene
        for h in self._boxes:
            h.remove()
        self._boxes = []
        for k, o in enumerate(self.current.comparison.changes, start=1):
            colour = KIND_COLORS.get(o.kind, (0, 0, 0))
            box = scene.add_box(f"/compare/changes/{k}/box", colour, tuple(np.maximum(o.size, 0.02)), wireframe=True,
                                position=tuple(o.centre))
            box.on_click(lambda _, n=k: self.select(n))
            self._boxes += [box, scene.add_label(f"/compare/changes/{k}/label", f"#{k} {o.kind} {o.label}",
                                                 position=tuple(o.centre + [0, 0, o.size[2] / 2 + 0.15]))]
            if o.from_min is not None:
                was = (o.from_min + o.from_max) / 2
                self._boxes += [
                    scene.add_box(f"/compare/changes/{k}/from", colour, tuple(np.maximum(o.from_max - o.from_min, 0.02)),
                                  wireframe=True, opacity=0.5, position=tuple(was)),
                    scene.add_line_segments(f"/compare/changes/{k}/path", np.array([[was, o.centre]]), colour,
                                            thickness=0.02)]

    # -- one change ------------------------------------------------------------------------------------
    def _picked(self) -> None:
        if self.current is None or self.pick.value in (_NONE, _PICK):
            return
        k = int(self.pick.value.split()[0][1:])
        if k != self.change:
            self.select(k)

    def selected(self) -> ChangeObject | None:
        if self.current is None or self.change is None:
            return None
        return self.current.comparison.changes[self.change - 1]

    def select(self, k: int) -> None:
        """Pick change ``k``: fly there and show the frames of A and B that show it best."""
        c = self.current.comparison
        o = c.changes[k - 1]
        self.change = k
        name = change_name(k, o)
        if self.pick.value != name:
            self.pick.value = name
        self.pair.image = self.before_after(o)
        self.pair.visible = True
        self.fly_to()

    def before_after(self, o: ChangeObject) -> np.ndarray:
        """The best frame of A and of B for change ``o``, side by side, its box on both (a moved
        object's old place on A, its new place on B)."""
        c = self.current.comparison
        frame_a = self.current.best_frame(c.version_a, o.frames_a)
        frame_b = self.current.best_frame(c.version_b, o.frames_b)
        was = box_corners(o.from_min, o.from_max) if o.from_min is not None else box_corners(o.box_min, o.box_max)
        now = box_corners(o.box_min, o.box_max)
        b_from_a = np.linalg.inv(c.a_from_b)
        now_in_b = now @ b_from_a[:3, :3].T + b_from_a[:3, 3]
        captions = (f"A {c.version_a}" + (f", frame {frame_a.idx}" if frame_a else "") + " (before)",
                    f"B {c.version_b}" + (f", frame {frame_b.idx}" if frame_b else "") + " (after)")
        return frame_pair(frame_a, frame_b, was, now_in_b, captions, KIND_COLORS.get(o.kind, (255, 0, 255)))

    def fly_to(self) -> None:
        """Look at the picked change from above the side its best frame of A saw it from."""
        o, s = self.selected(), self.session
        if o is None:
            return
        centre = o.centre
        frame = self.current.best_frame(self.current.comparison.version_a, o.frames_a)
        if frame is not None and frame.world_from_cam is not None:
            away = frame.world_from_cam[:3, 3] - centre
        else:
            away = np.array([0.0, -1.0, 0.0])
        away[2] = 0
        away /= max(np.linalg.norm(away), 1e-6)
        reach = max(2.0, 2.5 * float(np.max(o.size)))
        s.fly_to(centre + reach * away + [0, 0, 0.8 * reach], centre)

    def annotate_change(self) -> None:
        """Pre-fill a polygon drawing with the picked change's footprint, a title and category."""
        o, s = self.selected(), self.session
        if o is None:
            s.notify("No change picked", "Pick a change object in the list first.", error=True)
            return
        c = self.current.comparison
        z = float(o.box_min[2]) + 0.02
        outline = [np.array([x, y, z]) for x, y in o.outline] if len(o.outline) >= 3 else \
            [box_corners(o.box_min, o.box_max)[i] * [1, 1, 0] + [0, 0, z] for i in (0, 1, 3, 2)]
        moved = f" ({o.distance_m:.2f} m)" if o.distance_m is not None else ""
        s.annotate.prefill("polygon", outline, title=f"{o.kind} {o.label} #{self.change}{moved}",
                           category=KIND_CATEGORY[o.kind],
                           note=f"Change #{self.change} of {c.version_b} against {c.version_a}: {o.kind} {o.label}, "
                                f"{o.volume_m3:.2f} m³.", link=(c.site, c.version_a, c.version_b, self.change))
        s.notify("Drawing pre-filled", "The change's outline is in the Annotate tab: adjust it and save.")

    def annotations(self) -> list:
        """The annotations made in this comparison (on A, remembering B)."""
        c = self.current.comparison
        return [a for a in self.session.viewer.annotations(c.site, c.version_a) if a.compare_version == c.version_b]

    def download_bcf(self) -> None:
        s = self.session
        if self.current is None:
            s.notify("No comparison open", "Open a comparison first.", error=True)
            return
        c = self.current.comparison
        anns = self.annotations()
        if not anns:
            s.notify("Nothing to export", f"No annotation of {c.version_b} against {c.version_a} yet.", error=True)
            return
        s.download_bcf(c.version_a, anns, f"{c.site}-{c.version_a}-vs-{c.version_b}.bcf")


def _point_size(passed: int, shown: int) -> float:
    """Metres: the analysis voxel's, grown (up to 3x) where decimation thinned the points."""
    return ChangeConfig().voxel_m * float(np.clip(np.sqrt(passed / max(shown, 1)), 1.0, 3.0))


def _summary(c: Comparison) -> str:
    reg = c.registration
    feats = c.summary.get("features") or {}
    how = (f"by {feats['frames']} of {feats['tried']} frames localised in {c.version_a}'s model"
           if feats.get("used") else f"by ICP on floor and walls (from {reg['start']})")
    return (f"**{c.version_b}** registered to **{c.version_a}** {how}: residual {reg['residual_m'] * 100:.1f} cm, "
            f"{reg['inlier_share']:.0%} of floor and walls agree, yaw {reg['yaw_deg']:.2f}°, shift "
            f"{reg['translation_m']:.2f} m. Unobserved by the other drive: "
            + ", ".join(f"{v} {c.summary.get('unobserved_share', {}).get(k, 0):.0%}"
                        for k, v in (("a", c.version_a), ("b", c.version_b))) + ".")

