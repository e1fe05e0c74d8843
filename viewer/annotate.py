"""Annotations drawn on the map: polylines, polygons, freehand strokes and two-click distance
measurements whose points are where the click rays hit the mesh. Each is saved to the store the
moment it is made (:mod:`backend.review`) with its title, note, status, category, author and the
camera it was drawn from; every browser on the same version redraws within a second
(:meth:`viewer.app.Viewer.annotations_changed` and the store poll)."""

from __future__ import annotations

import threading
from typing import TYPE_CHECKING

import numpy as np

from backend.errors import MapreviewError
from backend.review import (
    CATEGORIES,
    KINDS,
    STATUSES,
    Annotation,
    EditConflict,
    delete_annotation,
    path_length,
    save_annotation,
)
from viewer.markup import md_text

if TYPE_CHECKING:
    from viewer.session import Session

TOOLS = ("off", *KINDS)
STATUS_COLORS = {"open": (220, 30, 30), "in progress": (245, 150, 0), "resolved": (30, 160, 60)}
_NONE = "(none)"


def smooth_stroke(points: np.ndarray, iterations: int = 2) -> np.ndarray:
    """Chaikin corner cutting of an (N, 3) stroke (end points kept): a freehand line through the
    clicked points. Returns (M, 3)."""
    p = np.asarray(points, float)
    for _ in range(iterations):
        if len(p) < 3:
            break
        q = 0.75 * p[:-1] + 0.25 * p[1:]
        r = 0.25 * p[:-1] + 0.75 * p[1:]
        p = np.vstack([p[:1], np.stack([q, r], axis=1).reshape(-1, 3), p[-1:]])
    return p


class AnnotatePanel:
    """The drawing tools and the annotation list of one session."""

    def __init__(self, session: Session):
        self.session = session
        gui = session.client.gui
        self.points: list[np.ndarray] = []
        self.editing: Annotation | None = None
        #: A drawing pre-filled from a comparison: (site, version A, version B, change number).
        self.link: tuple[str, str, str, int] | None = None
        self.annotations: list[Annotation] = []
        self._drawn: list = []
        self._preview: list = []
        self._lock = threading.Lock()  # refreshes come from the GUI and from the viewer's poll
        self.tool = gui.add_dropdown("Tool", TOOLS)
        self.progress = gui.add_markdown("Pick a tool, then click the map to place points.")
        self.draw_buttons = gui.add_button_group("Drawing", ("undo point", "clear"))
        self.title = gui.add_text("Title", initial_value="")
        self.note = gui.add_text("Note", initial_value="", multiline=True)
        self.status = gui.add_dropdown("Status", STATUSES)
        self.category = gui.add_dropdown("Category", CATEGORIES)
        self.save_button = gui.add_button("Save annotation")
        with gui.add_folder("Annotations"):
            self.show = gui.add_dropdown("Show", ("all", *STATUSES))
            self.pick = gui.add_dropdown("Annotation", (_NONE,))
            self.list_md = gui.add_markdown("")
            self.actions = gui.add_button_group("Selected", ("edit", "reshape", "fly to", "delete"))
        self.tool.on_update(lambda _: self._tool_changed())
        self.draw_buttons.on_click(lambda e: self._undo() if e.target.value == "undo point" else self._clear())
        self.save_button.on_click(lambda _: self.save())
        self.show.on_update(lambda _: self.refresh())
        self.pick.on_update(lambda _: self._describe())
        self.actions.on_click(lambda e: self._act(e.target.value))

    @property
    def drawing(self) -> bool:
        return self.tool.value != "off"

    # -- drawing -----------------------------------------------------------------------------------
    def _tool_changed(self) -> None:
        self.points = []
        self._draw_preview()

    def add_point(self, point: np.ndarray) -> None:
        """A clicked surface point (world, metres) joins the shape being drawn."""
        if self.tool.value == "measurement" and len(self.points) == 2:
            self.points = []
        self.points.append(np.asarray(point, float))
        self._draw_preview()

    def _undo(self) -> None:
        self.points = self.points[:-1]
        self._draw_preview()

    def _clear(self) -> None:
        self.points = []
        self.link = None
        self._draw_preview()

    def prefill(self, kind: str, points: list[np.ndarray], *, title: str, category: str, note: str = "",
                link: tuple[str, str, str, int] | None = None) -> None:
        """Start a drawing of ``kind`` with ``points`` ((3,) each, world frame, metres) and the
        text fields filled in; ``link`` ties it to a comparison's change (site, A, B, number)."""
        self.editing = None
        self.tool.value = kind  # clears the points
        self.points = [np.asarray(p, float) for p in points]
        self.title.value, self.note.value, self.category.value = title, note, category
        self.link = link
        self._draw_preview()

    def shape(self) -> np.ndarray:
        """The (N, 3) points the current drawing saves: a freehand stroke is smoothed and laid
        on the surface; the other kinds keep their clicked points."""
        p = np.asarray(self.points, float).reshape(-1, 3)
        if self.tool.value == "freehand" and len(p) >= 2:
            lm = self.session.loaded
            p = self.session.picker.snap_path(smooth_stroke(p), step_m=lm.frustum_scale / 3)
        return p

    def _draw_preview(self) -> None:
        for h in self._preview:
            h.remove()
        self._preview = []
        scene = self.session.client.scene
        p = self.shape()
        for i, q in enumerate(np.asarray(self.points).reshape(-1, 3)):
            self._preview.append(scene.add_icosphere(f"/drawing/p{i}", radius=0.03, color=(255, 0, 255),
                                                     position=tuple(q)))
        closed = self.tool.value == "polygon" and len(p) >= 3
        if len(p) >= 2:
            self._preview.append(scene.add_line_segments("/drawing/line", _segments(p, closed), (255, 0, 255),
                                                         thickness=0.03))
        n = len(self.points)
        text = f"{self.tool.value}: {n} point(s)" if self.drawing else "Pick a tool, then click the map to place points."
        if len(p) >= 2:
            length = path_length(p, closed)
            text += f", **{length:.2f} m**" + (" (distance)" if self.tool.value == "measurement" else " long")
        if self.editing is not None:  # reshape: a tool is on; edit: the fields only
            text += f"  \n{'reshaping' if self.drawing else 'editing'} “{md_text(self.editing.title)}”"
        if self.link is not None:
            text += f"  \nfor change #{self.link[3]} of {self.link[2]} against {self.link[1]}"
        self.progress.content = text

    # -- saving ------------------------------------------------------------------------------------
    def save(self) -> Annotation | None:
        """Store the drawing (a new annotation, or the one being edited / reshaped)."""
        s = self.session
        lm = s.loaded
        p = self.shape()
        kind = self.tool.value if self.drawing else (self.editing.kind if self.editing else "polyline")
        if self.editing is not None and not len(p):
            p = np.asarray(self.editing.points)  # an edit of the text fields only
        title = self.title.value.strip()
        if kind == "measurement" and not title and len(p) == 2:
            title = f"distance {np.linalg.norm(p[1] - p[0]):.2f} m"
        ann = self.editing or Annotation(kind=kind, points=[], title="", author=s.author_name, camera=s.camera_state())
        ann.kind, ann.points, ann.title = kind, np.round(p, 4).tolist(), title  # an edit keeps its author
        ann.note, ann.status, ann.category = self.note.value, self.status.value, self.category.value
        if self.link is not None and self.link[:2] == (lm.view.site, lm.view.version):
            ann.compare_version, ann.change_id = self.link[2], self.link[3]
        try:
            save_annotation(s.viewer.workspace, lm.view.site, lm.view.version, ann, editor=s.author_name,
                            own_only=not s.user.may_change_anything)
        except EditConflict as exc:
            self._show_conflict(ann.annotation_id, "Your edit was not saved", str(exc))
            return None
        except MapreviewError as exc:
            s.notify("Annotation not saved", str(exc), error=True)
            return None
        self.editing = None
        self.points = []
        self.link = None
        self.tool.value = "off"
        self.title.value = ""
        self.note.value = ""
        self._draw_preview()
        s.viewer.annotations_changed(lm.view.site, lm.view.version)
        return ann

    # -- the list -----------------------------------------------------------------------------------
    def drop_drawn(self) -> None:
        """No version shown: its annotations and the drawing in progress leave the scene."""
        with self._lock:
            for h in self._drawn + self._preview:
                h.remove()
            self._drawn, self._preview, self.annotations, self.points = [], [], [], []
            self.session._layers["annotations"] = self._drawn

    def refresh(self) -> None:
        """Re-read the version's annotations and redraw them (other browsers' included)."""
        s = self.session
        if s.loaded is None:
            return
        with self._lock:
            self._redraw(s.viewer.annotations(s.loaded.view.site, s.loaded.view.version))

    def _redraw(self, everything: list[Annotation]) -> None:
        s = self.session
        self.annotations = [a for a in everything if self.show.value in ("all", a.status)]
        for h in self._drawn:
            h.remove()
        self._drawn = []
        scene = s.client.scene
        for a in self.annotations:
            p = np.asarray(a.points, float).reshape(-1, 3)
            if not len(p):  # a note without a place (e.g. a BCF topic without a viewpoint): listed only
                continue
            colour = STATUS_COLORS[a.status]
            if len(p) >= 2:
                self._drawn.append(scene.add_line_segments(f"/annotations/{a.annotation_id}/line",
                                                           _segments(p, a.kind == "polygon"), colour, thickness=0.025))
            text = a.title if a.kind != "measurement" else f"{a.title} ({a.length_m:.2f} m)"
            self._drawn.append(scene.add_label(f"/annotations/{a.annotation_id}/label", text,
                                               position=tuple(p[0] + [0, 0, 0.15])))
        s._layers["annotations"] = self._drawn
        s._set_visible("annotations")
        keep = self.pick.value
        self.pick.options = [self._name(a) for a in self.annotations] or [_NONE]
        if keep in self.pick.options:
            self.pick.value = keep
        self._describe()

    @staticmethod
    def _name(a: Annotation) -> str:
        return f"{a.title} · {a.annotation_id[:6]}"

    def selected(self) -> Annotation | None:
        for a in self.annotations:
            if self._name(a) == self.pick.value:
                return a
        return None

    def _describe(self) -> None:
        a = self.selected()
        if a is None:
            self.list_md.content = f"{len(self.annotations)} annotation(s)."
            return
        self.list_md.content = (f"{len(self.annotations)} annotation(s).  \n**{md_text(a.title)}** — {a.kind}, "
                                f"{a.status}, {md_text(a.category or 'no category')}, {_length(a)}by "
                                f"{md_text(a.author)}{self._changed_by(a)}, {a.updated_at:%Y-%m-%d %H:%M} UTC  \n"
                                f"{md_text(a.note)}")

    @staticmethod
    def _changed_by(a: Annotation) -> str:
        return f" (changed by {md_text(a.updated_by)})" if a.updated_by else ""

    def _act(self, action: str) -> None:
        s, a = self.session, self.selected()
        if a is None:
            return
        if action in ("edit", "reshape"):
            self.editing = a
            self.title.value, self.note.value = a.title, a.note
            self.status.value = a.status
            if a.category in CATEGORIES:
                self.category.value = a.category
            self.tool.value = a.kind if action == "reshape" else "off"
            self.points = []
            self._draw_preview()
        elif action == "fly to" and a.camera:
            s.fly_to(a.camera["position"], a.camera["look_at"], a.camera.get("up", (0, 0, 1)))
        elif action == "delete":
            try:
                delete_annotation(s.viewer.workspace, s.loaded.view.site, s.loaded.view.version, a.annotation_id,
                                  a.revision, editor=s.author_name, own_only=not s.user.may_change_anything)
            except EditConflict as exc:
                self._show_conflict(a.annotation_id, "Not deleted", str(exc))
                return
            except MapreviewError as exc:
                s.notify("Not deleted", str(exc), error=True)
                return
            s.viewer.annotations_changed(s.loaded.view.site, s.loaded.view.version)

    def _show_conflict(self, annotation_id: str, title: str, why: str) -> None:
        """Somebody else changed (or deleted) the annotation first: say so, and show theirs. An
        edit in progress continues from their version (the fields keep what this user typed;
        saving again applies it over theirs)."""
        s = self.session
        s.notify(title, why + ". Their version is shown; save again to apply yours over it.", error=True)
        self.refresh()
        theirs = next((a for a in self.annotations if a.annotation_id == annotation_id), None)
        if theirs is not None:
            self.pick.value = self._name(theirs)
            self._describe()
            if self.editing is not None and self.editing.annotation_id == annotation_id:
                self.editing.revision = theirs.revision
        else:
            self.editing = None


def _length(a: Annotation) -> str:
    """The drawing's length for the list ('' for a note without a line)."""
    return f"{a.length_m:.2f} m, " if len(a.points) >= 2 else ""


def _segments(points: np.ndarray, closed: bool) -> np.ndarray:
    """(N, 3) points -> (S, 2, 3) line segments (closing the loop when asked)."""
    p = np.vstack([points, points[:1]]) if closed else points
    return np.stack([p[:-1], p[1:]], axis=1)
