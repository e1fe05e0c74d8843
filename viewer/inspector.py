"""The frame inspector: a frame's image with perception's overlay (floor mask, edge / depth / fused
vanishing points, obstacle masks nearest first), each obstacle module's feature next to its
decision boundary and its verdict, the fused verdict, and the review buttons that store a verdict
with author and time. Frames are stepped with a slider, buttons or the arrow keys, through a
filter (obstacle verdicts, modules that disagree, false positives, unregistered frames)."""

from __future__ import annotations

import html
from typing import TYPE_CHECKING

import cv2
import numpy as np
import viser

from backend.errors import MapreviewError
from backend.mapview import MODULES, FrameInfo, frame_modules
from backend.review import FITTING, add_review
from perception.labels import LABEL_COLORS, Label
from perception.obstacles import LinearBoundary
from perception.overlay import OVERLAY_LEGEND
from viewer.markup import md_text
from viewer.picking import project

if TYPE_CHECKING:
    from viewer.session import Session

FILTERS = ("all frames", "obstacle verdict", "modules disagree", "false positives", "missed obstacles", "wrong labels",
           "reviewed", "unregistered")
#: Each review verdict as its button says it.
VERDICT_NAMES = {"true_positive": "true positive", "false_positive": "false positive", "true_negative": "correctly free",
                 "false_negative": "missed obstacle", "wrong_label": "wrong label"}
#: Frustum colours (RGB): obstacle / free verdicts, and the reviews that say the verdict is wrong.
FRUSTUM_COLORS = {"obstacle": LABEL_COLORS[Label.OBSTACLE], "free": (40, 40, 40), "false_positive": (240, 150, 0),
                  "false_negative": (150, 60, 210)}
#: Width (pixels) of the image the inspector shows, and of its panel (docked left).
IMAGE_WIDTH = 480
PANEL_WIDTH = IMAGE_WIDTH + 40
#: The layers hidden while the camera views from a frame.
PATH_LAYERS = ("frustums", "camera path")
#: The frame's image over the map lies this far in front of its camera (metres).
OVERLAY_DISTANCE_M = 0.05


def frustum_color(obstacle: bool, review: dict | None) -> tuple[int, int, int]:
    """A frame's frustum colour: its verdict's, or its review's where that says the verdict is wrong."""
    verdict = (review or {}).get("verdict")
    return FRUSTUM_COLORS.get(verdict) or FRUSTUM_COLORS["obstacle" if obstacle else "free"]


def frame_filter(name: str, frames: list[FrameInfo], reviews: dict[int, dict]) -> list[FrameInfo]:
    """The frames a filter keeps, in drive order."""
    keep = {
        "all frames": lambda f: True,
        "obstacle verdict": lambda f: f.obstacle,
        "modules disagree": lambda f: f.disagree,
        "false positives": lambda f: reviews.get(f.idx, {}).get("verdict") == "false_positive",
        "missed obstacles": lambda f: reviews.get(f.idx, {}).get("verdict") == "false_negative",
        "wrong labels": lambda f: reviews.get(f.idx, {}).get("verdict") == "wrong_label",
        "reviewed": lambda f: f.idx in reviews,
        "unregistered": lambda f: not f.registered,
    }[name]
    return [f for f in frames if keep(f)]


def inspector_image(frame: FrameInfo, mark: np.ndarray | None = None, width: int = IMAGE_WIDTH) -> np.ndarray:
    """(h, width, 3) uint8 RGB: the overlay (or the plain frame before perception), with a world
    point ``mark`` (3,) drawn where the frame saw it."""
    img = cv2.imread(str(frame.overlay)) if frame.overlay is not None else None
    if img is None:
        img = cv2.imread(str(frame.image))
    if img is None:
        img = np.full((frame.height, frame.width, 3), 60, np.uint8)
        cv2.putText(img, "image missing", (10, 30), cv2.FONT_HERSHEY_SIMPLEX, 0.8, (255, 255, 255), 2)
    scale = width / img.shape[1]
    img = cv2.resize(img, (width, round(img.shape[0] * scale)), interpolation=cv2.INTER_AREA)
    if mark is not None and frame.world_from_cam is not None:
        uv = project(mark, frame.world_from_cam, frame.K)
        if uv is not None:
            s = width / frame.width
            c = (round(uv[0] * s), round(uv[1] * s))
            cv2.circle(img, c, 9, (255, 0, 255), 2, cv2.LINE_AA)
            cv2.drawMarker(img, c, (255, 0, 255), cv2.MARKER_CROSS, 8, 1)
    return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)


def overlay_legend_html() -> str:
    """The overlay's marks as a legend of colour swatches (HTML), shown under the image."""
    items = "".join(
        f'<span style="display:inline-flex;align-items:center;margin:0 10px 2px 0;white-space:nowrap">'
        f'<span style="width:12px;height:12px;background:rgb{c};border:1px solid #333;margin-right:4px"></span>'
        f"{html.escape(words)}</span>" for c, words in OVERLAY_LEGEND)
    return f'<div style="font-size:0.8em;line-height:1.3;padding:2px 8px">{items}</div>'


def _verdict(v: bool | None) -> str:
    return "–" if v is None else ("**obstacle**" if v else "free")


class Inspector:
    """The inspector panel of one session (docked left)."""

    def __init__(self, session: Session):
        self.session = session
        gui = session.client.gui
        self.frames: list[FrameInfo] = []
        self.current: FrameInfo | None = None
        self.panel = gui.add_panel()
        with self.panel.add_tab("Frame inspector", viser.Icon.PHOTO):
            self.filter = gui.add_dropdown("Frames", FILTERS)
            self.slider = gui.add_slider("Frame", min=0, max=1, step=1, initial_value=0)
            self.step = gui.add_button_group("Step", ("◀ prev", "next ▶"))
            self.image = gui.add_image(np.full((IMAGE_WIDTH * 3 // 4, IMAGE_WIDTH, 3), 235, np.uint8), format="jpeg")
            gui.add_html(overlay_legend_html())
            self.details = gui.add_markdown("Click a camera frustum, or pick a frame with the slider.")
            self.view_button = gui.add_button("View from this frame", icon=viser.Icon.CAMERA)
            self.overlay_opacity = gui.add_slider("Frame over the map", min=0.0, max=1.0, step=0.05, initial_value=0.0,
                                                  hint="Viewing from the frame: its image over the map, this opaque")
            self.verdict = gui.add_button_group("Review", tuple(VERDICT_NAMES[v] for v in FITTING[True]))
            self.review_md = gui.add_markdown("")
        self.panel.dock_left()
        self.panel.set_width(PANEL_WIDTH)
        self.filter.on_update(lambda _: self.refresh_frames())
        self.slider.on_update(lambda _: self._slider_moved())
        self.step.on_click(lambda e: self.step_by(-1 if e.target.value.startswith("◀") else 1))
        self.view_button.on_click(lambda _: self.view_from_frame())
        self.overlay_opacity.on_update(lambda _: self._draw_overlay())
        session.client.camera.on_update(lambda _: self._camera_moved())
        self.viewing: FrameInfo | None = None  # the frame the camera is at ("View from this frame")
        self._overlay: list = []
        self._arrived = False  # the camera reached the frame viewed from
        by_name = {name: v for v, name in VERDICT_NAMES.items()}
        self.verdict.on_click(lambda e: self.review(by_name[e.target.value]))
        gui.add_command("Next frame", hotkey="arrowright").on_trigger(lambda _: self.step_by(1))
        gui.add_command("Previous frame", hotkey="arrowleft").on_trigger(lambda _: self.step_by(-1))
        self._syncing = False

    # -- the frame list ------------------------------------------------------------------------------
    def refresh_frames(self) -> None:
        """Apply the filter to the loaded version's frames (keeps the current frame when it stays)."""
        lm = self.session.loaded
        if lm is None:
            return
        self.frames = frame_filter(self.filter.value, lm.view.frames, lm.reviews())
        n = len(self.frames)
        self._syncing = True
        self.slider.max = max(n - 1, 1)
        self.slider.disabled = n <= 1
        self._syncing = False
        if not n:
            self.current = None
            self.details.content = f"No frame matches “{self.filter.value}”."
            return
        keep = self.current if self.current is not None and self.current in self.frames else self.frames[0]
        self.open(keep.idx)

    def _slider_moved(self) -> None:
        if not self._syncing and self.frames:
            self.open(self.frames[min(int(self.slider.value), len(self.frames) - 1)].idx)

    def step_by(self, delta: int) -> None:
        if not self.frames:
            return
        pos = self.frames.index(self.current) if self.current in self.frames else 0
        self.open(self.frames[int(np.clip(pos + delta, 0, len(self.frames) - 1))].idx)

    # -- one frame ---------------------------------------------------------------------------------------
    def open(self, idx: int, mark: np.ndarray | None = None) -> None:
        """Show frame ``idx`` (with world point ``mark`` drawn on it, when given)."""
        lm = self.session.loaded
        frame = lm.view.frame(idx)
        self.current = frame
        if frame in self.frames:
            self._syncing = True
            self.slider.value = self.frames.index(frame)
            self._syncing = False
        self.image.image = inspector_image(frame, mark)
        self.details.content = self._details(frame, frame_modules(self.session.viewer.workspace, lm.view.site,
                                                                   lm.view.version, idx))
        # The reviews that fit the verdict: "missed obstacle" on a free frame, "false positive" on an obstacle.
        names = tuple(VERDICT_NAMES[v] for v in FITTING[frame.obstacle])
        if self.verdict.options != names:
            self.verdict.options = names
        self._show_review(lm.reviews().get(idx))
        self.panel.expand()
        self.session.minimap_soon()

    def _details(self, frame: FrameInfo, modules: dict[str, dict]) -> str:
        b = self.session.loaded.view.boundaries
        state = "registered" if frame.registered else f"**not registered**: {md_text(frame.unregistered_reason or '?')}"
        lines = [f"**Frame {frame.idx}** · {md_text(frame.image.name)} · {state}", ""]
        if not modules:
            return "\n".join(lines + ["Not perceived yet (`mapreview process`)."])
        if "error" in modules.get("fused", {}).get("values", {}):
            return "\n".join(lines + [f"Perception failed: {md_text(modules['fused']['values']['error'])}"])
        lines += ["| module | feature | boundary | verdict |", "|---|---|---|---|"]
        for m in MODULES:
            r = modules.get(m, {})
            v = r.get("values", {})
            if m == "depth" and v.get("rule"):  # counted from the drive's 3D points
                feature = f"{v.get('candidates', 0)} counted, {len(v.get('obstacles', []))} masks"
                bound = v["rule"]
            elif m == "depth":
                feature = f"{v.get('candidates', 0)} candidates, {len(v.get('obstacles', []))} in the path"
                bound = f"median depth {v['median_depth']:.2f}" if v.get("median_depth") is not None else "3D points"
            else:
                feature = f"{r['feature']:.3f}" if r.get("feature") is not None else "–"
                # Inside a drive the gap's boundary is the lookahead's floor row, stored per frame.
                bound = LinearBoundary(1.0, -v["threshold"]).rule if "threshold" in v else \
                    b[m]["rule"] if m in b else "–"
            lines.append(f"| {m} | {feature} | {bound} | {_verdict(r.get('verdict'))} |")
        lines.append(f"| **fused** | | | {_verdict(modules.get('fused', {}).get('verdict'))} |")
        vp = modules.get("vp", {}).get("values", {})
        pts = ", ".join(f"{k} ({p[0]:.0f}, {p[1]:.0f})" for k in ("edge", "depth", "fused") if (p := vp.get(k)))
        floor = f"Floor: {modules.get('floor', {}).get('feature') or 0:.0%} of the image"
        like = modules.get("floor", {}).get("values", {}).get("likelihood") or {}
        if like.get("floor") is not None and like.get("rest") is not None:
            floor += f"; floor likelihood {like['floor']:.2f} on it, {like['rest']:.2f} on the rest below the horizon"
        lines += ["", f"Vanishing points (analysis px): {pts or 'none'}", floor]
        return "\n".join(lines)

    def _show_review(self, review: dict | None) -> None:
        self.review_md.content = ("No review yet." if review is None else
                                  f"Reviewed **{VERDICT_NAMES[review['verdict']]}** by {md_text(review['author'])} "
                                  f"at {review['created_at']:%Y-%m-%d %H:%M} UTC")

    def review(self, verdict: str) -> None:
        """Store a review verdict on the current frame, by the session's author."""
        s = self.session
        if self.current is None:
            return
        try:
            add_review(s.viewer.workspace, s.loaded.view.site, s.loaded.view.version, self.current.idx, verdict,
                       s.author_name)
        except MapreviewError as exc:
            s.notify("Review not stored", str(exc), error=True)
            return
        review = s.loaded.reviews().get(self.current.idx)
        self._show_review(review)
        frustum = s._frustums.get(self.current.idx)
        if frustum is not None:
            frustum.color = frustum_color(self.current.obstacle, review)

    def clear(self) -> None:
        """No version shown: no frames, an empty image."""
        self._leave_frame()
        self.frames, self.current = [], None
        self.image.image = np.full((IMAGE_WIDTH * 3 // 4, IMAGE_WIDTH, 3), 235, np.uint8)
        self.details.content = "No map shown."
        self.review_md.content = ""

    def view_from_frame(self) -> None:
        """Move the browser's camera to the current frame's pose and field of view; the frustums
        and the camera path hide until the camera leaves (the frame's own and its neighbours'
        just ahead would fill the view), and the frame's image lies over the map as opaque as
        the slider says."""
        f = self.current
        if f is None or f.world_from_cam is None:
            return
        self._leave_frame()
        self.viewing = f
        for layer in PATH_LAYERS:
            for h in self.session._layers[layer]:
                h.visible = False
        R, c = f.world_from_cam[:3, :3], f.world_from_cam[:3, 3]
        self._arrived = False
        self.session.fly_to(c, c + R[:, 2], fov=float(2 * np.arctan(f.height / (2 * f.K[1, 1]))))
        self._draw_overlay()

    def _draw_overlay(self) -> None:
        """The viewed frame's image, just in front of its camera and filling its view, with the
        slider's opacity (none at 0)."""
        for h in self._overlay:
            h.remove()
        self._overlay = []
        f, alpha = self.viewing, float(self.overlay_opacity.value)
        if f is None or alpha <= 0:
            return
        img = cv2.cvtColor(cv2.imread(str(f.image)), cv2.COLOR_BGR2RGB) if f.image.exists() else None
        if img is None:
            return
        img = cv2.resize(img, (IMAGE_WIDTH, round(IMAGE_WIDTH * f.height / f.width)), interpolation=cv2.INTER_AREA)
        rgba = np.dstack([img, np.full(img.shape[:2], round(255 * alpha), np.uint8)])
        d = OVERLAY_DISTANCE_M  # in front of the map, beyond the camera's near plane
        R, c = f.world_from_cam[:3, :3], f.world_from_cam[:3, 3]
        K = f.K
        centre = c + R @ np.array([(f.width / 2 - K[0, 2]) / K[0, 0], (f.height / 2 - K[1, 2]) / K[1, 1], 1.0]) * d
        self._overlay.append(self.session.client.scene.add_image(
            "/frame-overlay", rgba, render_width=d * f.width / K[0, 0], render_height=d * f.height / K[1, 1],
            format="png", cast_shadow=False, receive_shadow=False,
            wxyz=viser.transforms.SO3.from_matrix(R).wxyz, position=tuple(centre)))  # viser: images in camera axes

    def _camera_moved(self) -> None:
        f = self.viewing
        if f is None:
            return
        away = np.linalg.norm(np.asarray(self.session.client.camera.position) - f.world_from_cam[:3, 3]) > 0.05
        if not self._arrived:  # the browser may still report where the camera was before it flew
            self._arrived = not away
        elif away:
            self._leave_frame()

    def _leave_frame(self) -> None:
        """The camera left the frame it viewed from: the frustums and path show again (as their
        switches say), the overlay goes."""
        f, self.viewing = self.viewing, None
        if f is not None:
            for layer in PATH_LAYERS:
                self.session._set_visible(layer)
        self._draw_overlay()
