"""What people add to a map: review verdicts on frames and annotations drawn on the map.

Both are written to the store at once, each in its own transaction, so nothing is lost when the
viewer stops. Annotations are soft-deleted (``deleted_at``) and versioned by ``updated_at``:
:func:`annotations_revision` changes whenever any annotation of a version does, which is how
viewers notice what other viewers (or other processes) changed.
"""

from __future__ import annotations

import json
import uuid
from dataclasses import dataclass, field
from datetime import datetime

import numpy as np

from backend.errors import MapreviewError
from backend.store import utcnow
from backend.workspace import Workspace

#: Review verdicts, each judging the frame's fused obstacle verdict: of an obstacle verdict
#: ``true_positive`` / ``false_positive``, of a free one ``true_negative`` / ``false_negative`` (a
#: missed obstacle); ``wrong_label`` of either (the verdict stands, a label on the frame is wrong).
VERDICTS = ("true_positive", "false_positive", "true_negative", "false_negative", "wrong_label")
#: The verdicts that fit a frame, by its fused obstacle verdict (True: obstacle).
FITTING = {True: ("true_positive", "false_positive", "wrong_label"),
           False: ("true_negative", "false_negative", "wrong_label")}


def review_truth(verdict: str, reviewed_obstacle: bool | None) -> bool | None:
    """What a review says of the truth: is there an obstacle in the driving path? ``wrong_label``
    keeps the verdict reviewed; None where that is unknown (a review stored before schema 5)."""
    said = {"true_positive": True, "false_positive": False, "true_negative": False, "false_negative": True}
    return said.get(verdict, reviewed_obstacle)
#: ``note``: a topic without a drawing (only a view), as BCF files from other tools carry them.
KINDS = ("polyline", "polygon", "freehand", "measurement", "note")
STATUSES = ("open", "in progress", "resolved")
CATEGORIES = ("missing in drawing", "new object", "removed object", "moved object", "blocked route", "false detection",
              "other")


def add_review(workspace: Workspace, site: str, version: str, frame_idx: int, verdict: str, author: str,
               note: str | None = None) -> int:
    """Store a review verdict on a frame's fused obstacle verdict; returns its id.

    Raises:
        MapreviewError: an unknown verdict or frame, no author, a frame not perceived yet, or a
            verdict that does not fit the frame's (e.g. "false positive" on a free frame).
    """
    if verdict not in VERDICTS:
        raise MapreviewError(f"unknown review verdict {verdict!r}; choose one of {', '.join(VERDICTS)}")
    if not author.strip():
        raise MapreviewError("a review needs an author")
    store = workspace.store()
    with store.transaction() as con:
        vid = store.require_version(con, site, version)
        if con.execute("SELECT 1 FROM frames WHERE version_id = ? AND idx = ?", [vid, frame_idx]).fetchone() is None:
            raise MapreviewError(f"{site}/{version} has no frame {frame_idx}")
        row = con.execute("SELECT verdict FROM detections WHERE version_id = ? AND frame_idx = ? AND module = 'fused'",
                          [vid, frame_idx]).fetchone()
        if row is None or row[0] is None:
            raise MapreviewError(f"{site}/{version} frame {frame_idx} has no obstacle verdict to review "
                                 "(not perceived yet: `mapreview process`)")
        obstacle = bool(row[0])
        if verdict not in FITTING[obstacle]:
            raise MapreviewError(f"{site}/{version} frame {frame_idx} was found {'obstacle' if obstacle else 'free'}: "
                                 f"review it as one of {', '.join(FITTING[obstacle])}, not {verdict}")
        return int(con.execute(
            "INSERT INTO reviews (version_id, frame_idx, verdict, author, note, created_at, reviewed_obstacle) "
            "VALUES (?, ?, ?, ?, ?, ?, ?) RETURNING review_id",
            [vid, frame_idx, verdict, author.strip(), note, utcnow(), obstacle]).fetchone()[0])


def latest_reviews(workspace: Workspace, site: str, version: str) -> dict[int, dict]:
    """frame index -> its latest review ``{"verdict", "author", "note", "created_at", "obstacle"}``
    (``obstacle``: what the review says of the truth, :func:`review_truth`)."""
    with workspace.store().version_reader(site, version) as (con, vid):
        rows = con.execute("SELECT frame_idx, verdict, author, note, created_at, reviewed_obstacle FROM reviews "
                           "WHERE version_id = ? "
                           "QUALIFY row_number() OVER (PARTITION BY frame_idx ORDER BY review_id DESC) = 1",
                           [vid]).fetchall()
    return {i: {"verdict": v, "author": a, "note": n, "created_at": t, "obstacle": review_truth(v, o)}
            for i, v, a, n, t, o in rows}


@dataclass
class Annotation:
    """A drawing on the map. ``points`` (N, 3) in the world frame, metres; ``camera`` is the view
    it was drawn from: ``{"position", "look_at", "up"}`` (world frame)."""

    kind: str
    points: list[list[float]]
    title: str
    author: str
    note: str = ""
    status: str = "open"
    category: str | None = None
    camera: dict | None = None
    annotation_id: str = field(default_factory=lambda: uuid.uuid4().hex)
    created_at: datetime | None = None
    updated_at: datetime | None = None
    #: Drawn in a comparison: the other version, and the change object it marks (its number).
    compare_version: str | None = None
    change_id: int | None = None
    #: What a BCF import kept of the topic (its files, original GUID and status); None otherwise.
    bcf: dict | None = None
    #: The stored revision this copy was read at (1 when created, one more per save); 0: not read
    #: from the store (a new annotation, or a BCF topic imported again, which replaces it).
    revision: int = 0
    #: Who saved or deleted it last when that was not its author (None: its author).
    updated_by: str | None = None

    def check(self) -> None:
        """Raise MapreviewError naming what is wrong with this annotation."""
        if self.kind not in KINDS:
            raise MapreviewError(f"unknown annotation kind {self.kind!r}; choose one of {', '.join(KINDS)}")
        if self.status not in STATUSES:
            raise MapreviewError(f"unknown annotation status {self.status!r}; choose one of {', '.join(STATUSES)}")
        least = {"polygon": 3, "note": 0}.get(self.kind, 2)
        if self.kind == "measurement" and len(self.points) != 2:
            raise MapreviewError(f"a measurement has two points, not {len(self.points)}")
        if len(self.points) < least or any(len(p) != 3 for p in self.points):
            raise MapreviewError(f"a {self.kind} needs at least {least} points of 3 coordinates")
        if not self.title.strip():
            raise MapreviewError("an annotation needs a title")
        if not self.author.strip():
            raise MapreviewError("an annotation needs an author")

    @property
    def length_m(self) -> float:
        """Length of the line through the points (closed for a polygon), metres."""
        return path_length(np.asarray(self.points, float), closed=self.kind == "polygon")


def path_length(points: np.ndarray, closed: bool = False) -> float:
    """Length (metres) of the line through (N, 3) points, back to the first when ``closed``."""
    points = np.asarray(points, float).reshape(-1, 3)  # a note may have none
    p = np.vstack([points, points[:1]]) if closed else points
    return float(np.linalg.norm(np.diff(p, axis=0), axis=1).sum())


class EditConflict(MapreviewError):
    """An edit or deletion of an annotation read at an older revision than the store's: somebody
    else changed or deleted it meanwhile (the message says who and when)."""


class NotYours(MapreviewError):
    """A change of somebody else's annotation by a user who may change only their own."""


def _conflict(con, ann_id: str, read_at: int, action: str) -> EditConflict:
    title, by, when, revision, deleted = con.execute(
        "SELECT title, coalesce(updated_by, author), updated_at, revision, deleted_at FROM annotations "
        "WHERE annotation_id = ?", [ann_id]).fetchone()
    what = f"deleted by {by} at {deleted:%H:%M:%S} UTC" if deleted is not None else \
        f"changed by {by} at {when:%H:%M:%S} UTC (revision {revision})"
    return EditConflict(f"'{title}' was {what} after you opened it (revision {read_at}); your {action} was not saved")


def _check_owner(title: str, author: str, editor: str | None, own_only: bool, action: str) -> None:
    if own_only and editor != author:
        raise NotYours(f"'{title}' was written by {author}: only {author} or an admin may {action} it")


def save_annotation(workspace: Workspace, site: str, version: str, ann: Annotation, *,
                    keep_times: bool = False, editor: str | None = None, own_only: bool = False) -> Annotation:
    """Insert or update (by ``annotation_id``) an annotation; returns it with its times and its
    new revision set (``keep_times``: the annotation's own creation / modification times, as a
    BCF import has them). ``editor``: who saves it (default: its author); kept as ``updated_by``
    when that is somebody else. ``own_only``: the editor may change only an annotation they wrote
    (a new one is theirs).

    Raises:
        EditConflict: ``ann`` was read at a revision (> 0) older than the store's (somebody
            else saved or deleted it since); nothing is written.
        NotYours: ``own_only`` and the stored annotation is somebody else's.
    """
    if own_only and not editor:
        raise MapreviewError("an edit limited to one's own annotations needs the editor's name")
    ann.check()
    store = workspace.store()
    now = utcnow()
    created = ann.created_at if keep_times and ann.created_at else now
    updated = ann.updated_at if keep_times and ann.updated_at else (created if keep_times else now)
    with store.transaction() as con:
        vid = store.require_version(con, site, version)
        old = con.execute("SELECT created_at, version_id, revision, deleted_at, author, title FROM annotations "
                          "WHERE annotation_id = ?", [ann.annotation_id]).fetchone()
        if old is not None and old[1] != vid:
            other = con.execute("SELECT s.name, v.name FROM versions v JOIN sites s USING (site_id) "
                                "WHERE v.version_id = ?", [old[1]]).fetchone()
            raise MapreviewError(f"annotation {ann.annotation_id} belongs to {other[0]}/{other[1]}, not {site}/{version}")
        if old is not None and ann.revision and (old[2] != ann.revision or old[3] is not None):
            raise _conflict(con, ann.annotation_id, ann.revision, "edit")
        if old is None:
            _check_owner(ann.title, ann.author.strip(), editor, own_only, "write")
        else:
            _check_owner(old[5], old[4], editor, own_only, "change")
        by = editor.strip() if editor and editor.strip() != ann.author.strip() else None
        values = [ann.kind, json.dumps(ann.points), ann.title.strip(), ann.note, ann.status, ann.category,
                  ann.author.strip(), json.dumps(ann.camera) if ann.camera else None, ann.compare_version,
                  ann.change_id, json.dumps(ann.bcf) if ann.bcf else None]
        if old is None:
            con.execute("INSERT INTO annotations (annotation_id, version_id, kind, points, title, note, status, "
                        "category, author, camera, compare_version, change_id, bcf, created_at, updated_at, "
                        "updated_by) VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?)",
                        [ann.annotation_id, vid, *values, created, updated, by])
            ann.created_at, ann.revision = created, 1
        else:
            con.execute("UPDATE annotations SET kind = ?, points = ?, title = ?, note = ?, status = ?, category = ?, "
                        "author = ?, camera = ?, compare_version = ?, change_id = ?, bcf = ?, updated_at = ?, "
                        "deleted_at = NULL, revision = ?, updated_by = ? WHERE annotation_id = ?",
                        [*values, updated, old[2] + 1, by, ann.annotation_id])
            ann.created_at = created if keep_times else old[0]
            ann.revision = old[2] + 1
    ann.updated_at, ann.updated_by = updated, by
    return ann


def delete_annotation(workspace: Workspace, site: str, version: str, annotation_id: str,
                      revision: int = 0, *, editor: str | None = None, own_only: bool = False) -> None:
    """Mark an annotation deleted (it stays in the store, out of every list); ``editor`` and
    ``own_only`` as for :func:`save_annotation`.

    Raises:
        EditConflict: ``revision`` (> 0: the one the deleter saw) is older than the store's.
        NotYours: ``own_only`` and the annotation is somebody else's.
    """
    if own_only and not editor:
        raise MapreviewError("a deletion limited to one's own annotations needs the editor's name")
    store = workspace.store()
    now = utcnow()
    with store.transaction() as con:
        vid = store.require_version(con, site, version)
        row = con.execute("SELECT title, revision, author FROM annotations WHERE annotation_id = ? AND version_id = ? "
                          "AND deleted_at IS NULL", [annotation_id, vid]).fetchone()
        if row is None:
            gone = con.execute("SELECT 1 FROM annotations WHERE annotation_id = ? AND version_id = ?",
                               [annotation_id, vid]).fetchone()
            if gone is not None and revision:
                raise _conflict(con, annotation_id, revision, "deletion")
            raise MapreviewError(f"{site}/{version} has no annotation {annotation_id}")
        if revision and row[1] != revision:
            raise _conflict(con, annotation_id, revision, "deletion")
        _check_owner(row[0], row[2], editor, own_only, "delete")
        by = editor.strip() if editor and editor.strip() != row[2] else None
        con.execute("UPDATE annotations SET deleted_at = ?, updated_at = ?, revision = revision + 1, updated_by = ? "
                    "WHERE annotation_id = ?", [now, now, by, annotation_id])


def list_annotations(workspace: Workspace, site: str, version: str, status: str | None = None) -> list[Annotation]:
    """The version's annotations (oldest first), optionally of one status."""
    with workspace.store().version_reader(site, version) as (con, vid):
        rows = con.execute("SELECT annotation_id, kind, points, title, note, status, category, author, camera, "
                           "created_at, updated_at, compare_version, change_id, bcf, revision, updated_by FROM annotations "
                           "WHERE version_id = ? AND deleted_at IS NULL AND (? IS NULL OR status = ?) "
                           "ORDER BY created_at, annotation_id", [vid, status, status]).fetchall()
    return [Annotation(kind=k, points=json.loads(p), title=t, author=a, note=n or "", status=s, category=c,
                       camera=json.loads(cam) if cam else None, annotation_id=i, created_at=ca, updated_at=ua,
                       compare_version=cv, change_id=ci, bcf=json.loads(b) if b else None, revision=r,
                       updated_by=u)
            for i, k, p, t, n, s, c, a, cam, ca, ua, cv, ci, b, r, u in rows]


def annotations_revision(workspace: Workspace, site: str, version: str) -> tuple:
    """A value that changes whenever an annotation of the version is added, changed or deleted."""
    with workspace.store().version_reader(site, version) as (con, vid):
        return tuple(con.execute("SELECT count(*), max(updated_at) FROM annotations WHERE version_id = ?",
                                 [vid]).fetchone())
