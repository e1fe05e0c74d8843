"""Review verdicts and annotations in the store: saved at once, updated, soft-deleted, listed,
with clear errors for bad input, and a revision that changes with every edit."""

from __future__ import annotations

import pytest

from backend.errors import MapreviewError
from backend.review import (
    Annotation,
    EditConflict,
    NotYours,
    add_review,
    annotations_revision,
    delete_annotation,
    latest_reviews,
    list_annotations,
    save_annotation,
)
from backend.store import utcnow
from backend.workspace import Workspace


@pytest.fixture()
def ws(tmp_path) -> Workspace:
    ws = Workspace(tmp_path / "ws")
    store = ws.store()
    with store.transaction() as con:
        vid = store.ensure_version(con, "site", "v1", source="/drive", source_kind="images")
        # Frames 0 and 1 were found obstacle, 2 free; 3 is not perceived.
        for i in range(4):
            con.execute("INSERT INTO frames (version_id, idx, image_path, source_name, width, height, sharpness) "
                        "VALUES (?, ?, ?, ?, 640, 480, 10)", [vid, i, f"f/{i}.png", f"{i}.png"])
        for i, obstacle in ((0, True), (1, True), (2, False)):
            con.execute("INSERT INTO detections (version_id, frame_idx, module, run_id, verdict) "
                        "VALUES (?, ?, 'fused', 1, ?)", [vid, i, obstacle])
    return ws


def test_reviews_keep_every_verdict_and_report_the_latest(ws):
    add_review(ws, "site", "v1", 1, "true_positive", "ann")
    add_review(ws, "site", "v1", 1, "false_positive", "bob", note="a poster")
    latest = latest_reviews(ws, "site", "v1")
    assert list(latest) == [1] and latest[1]["verdict"] == "false_positive" and latest[1]["author"] == "bob"
    assert latest[1]["created_at"] <= utcnow() and latest[1]["obstacle"] is False
    with pytest.raises(MapreviewError, match="unknown review verdict 'maybe'"):
        add_review(ws, "site", "v1", 1, "maybe", "ann")
    with pytest.raises(MapreviewError, match="has no frame 9"):
        add_review(ws, "site", "v1", 9, "true_positive", "ann")
    with pytest.raises(MapreviewError, match="needs an author"):
        add_review(ws, "site", "v1", 0, "true_positive", " ")


def test_a_review_must_fit_the_frames_verdict_and_says_what_the_truth_is(ws):
    with pytest.raises(MapreviewError, match="frame 2 was found free: review it as one of true_negative, "
                                             "false_negative, wrong_label, not false_positive"):
        add_review(ws, "site", "v1", 2, "false_positive", "ann")
    with pytest.raises(MapreviewError, match="frame 0 was found obstacle: .* not false_negative"):
        add_review(ws, "site", "v1", 0, "false_negative", "ann")
    with pytest.raises(MapreviewError, match="frame 3 has no obstacle verdict to review"):
        add_review(ws, "site", "v1", 3, "true_negative", "ann")
    assert latest_reviews(ws, "site", "v1") == {}  # nothing stored by the refusals
    add_review(ws, "site", "v1", 0, "wrong_label", "ann")
    add_review(ws, "site", "v1", 1, "true_positive", "ann")
    add_review(ws, "site", "v1", 2, "false_negative", "ann")
    truth = {i: r["obstacle"] for i, r in latest_reviews(ws, "site", "v1").items()}
    assert truth == {0: True, 1: True, 2: True}  # a wrong label keeps the verdict; a missed obstacle is one
    add_review(ws, "site", "v1", 2, "true_negative", "bob")
    assert latest_reviews(ws, "site", "v1")[2]["obstacle"] is False


def test_annotations_are_saved_updated_and_deleted(ws):
    rev0 = annotations_revision(ws, "site", "v1")
    a = save_annotation(ws, "site", "v1", Annotation(
        kind="polygon", points=[[0, 0, 0], [2, 0, 0], [2, 1, 0]], title="moved shelf", author="ann",
        category="moved object", camera={"position": [0, -3, 2], "look_at": [1, 0, 0], "up": [0, 0, 1]}))
    rev1 = annotations_revision(ws, "site", "v1")
    assert rev1 != rev0 and a.created_at is not None
    (got,) = list_annotations(ws, "site", "v1")
    assert got.title == "moved shelf" and got.status == "open" and got.camera["look_at"] == [1, 0, 0]
    assert got.length_m == pytest.approx(2 + 1 + 5 ** 0.5)  # closed: back to the first point
    got.status, got.note = "resolved", "fixed in the drawing"
    save_annotation(ws, "site", "v1", got)
    assert annotations_revision(ws, "site", "v1") != rev1
    (again,) = list_annotations(ws, "site", "v1")
    assert again.status == "resolved" and again.created_at == got.created_at and again.updated_at > a.created_at
    assert list_annotations(ws, "site", "v1", status="open") == []
    delete_annotation(ws, "site", "v1", again.annotation_id)
    assert list_annotations(ws, "site", "v1") == []
    with pytest.raises(MapreviewError, match="no annotation"):
        delete_annotation(ws, "site", "v1", again.annotation_id)


def test_an_edit_of_an_annotation_someone_changed_meanwhile_is_refused_not_lost(ws):
    save_annotation(ws, "site", "v1", Annotation(kind="polyline", points=[[0, 0, 0], [1, 0, 0]], title="crack",
                                                 author="ann"))
    (mine,) = list_annotations(ws, "site", "v1")
    (theirs,) = list_annotations(ws, "site", "v1")  # two browsers opened it at revision 1
    assert mine.revision == theirs.revision == 1
    theirs.note, theirs.author = "3 m long", "bob"
    assert save_annotation(ws, "site", "v1", theirs).revision == 2
    mine.note = "1 m long"
    with pytest.raises(EditConflict, match=r"'crack' was changed by bob at .* \(revision 2\) after you opened it "
                                           r"\(revision 1\); your edit was not saved"):
        save_annotation(ws, "site", "v1", mine)
    (stored,) = list_annotations(ws, "site", "v1")
    assert stored.note == "3 m long" and stored.revision == 2  # bob's edit stands
    with pytest.raises(EditConflict, match="your deletion was not saved"):
        delete_annotation(ws, "site", "v1", mine.annotation_id, revision=1)
    mine.revision = stored.revision  # shown theirs, this user saves over it knowingly
    assert save_annotation(ws, "site", "v1", mine).revision == 3
    delete_annotation(ws, "site", "v1", mine.annotation_id, revision=3)
    with pytest.raises(EditConflict, match=r"'crack' was deleted by ann at .* after you opened it \(revision 2\)"):
        save_annotation(ws, "site", "v1", stored)  # an edit of a deleted annotation does not bring it back
    assert list_annotations(ws, "site", "v1") == []


def test_a_user_limited_to_their_own_annotations_cannot_change_or_delete_anothers(ws):
    ann = save_annotation(ws, "site", "v1", Annotation(kind="note", points=[], title="leak", author="alice"),
                          editor="alice", own_only=True)
    (bobs,) = list_annotations(ws, "site", "v1")
    bobs.note = "not a leak"
    with pytest.raises(NotYours, match="'leak' was written by alice: only alice or an admin may change it"):
        save_annotation(ws, "site", "v1", bobs, editor="bob", own_only=True)
    with pytest.raises(NotYours, match="only alice or an admin may delete it"):
        delete_annotation(ws, "site", "v1", ann.annotation_id, revision=1, editor="bob", own_only=True)
    (stored,) = list_annotations(ws, "site", "v1")
    assert (stored.note, stored.revision, stored.updated_by) == ("", 1, None)  # nothing written
    # Nor may bob write an annotation in alice's name.
    with pytest.raises(NotYours, match="only alice or an admin may write it"):
        save_annotation(ws, "site", "v1", Annotation(kind="note", points=[], title="x", author="alice"),
                        editor="bob", own_only=True)
    # An admin (not limited) may: the author stays alice, the change is carol's.
    stored.note = "checked: condensation"
    assert save_annotation(ws, "site", "v1", stored, editor="carol").updated_by == "carol"
    (after,) = list_annotations(ws, "site", "v1")
    assert (after.author, after.updated_by, after.note, after.revision) == ("alice", "carol", "checked: condensation", 2)
    with pytest.raises(EditConflict, match=r"'leak' was changed by carol at .* \(revision 2\)"):
        delete_annotation(ws, "site", "v1", ann.annotation_id, revision=1, editor="alice", own_only=True)
    delete_annotation(ws, "site", "v1", ann.annotation_id, revision=2, editor="alice", own_only=True)
    assert list_annotations(ws, "site", "v1") == []


@pytest.mark.parametrize(("change", "message"), [
    ({"kind": "circle"}, "unknown annotation kind"),
    ({"status": "done"}, "unknown annotation status"),
    ({"points": [[0, 0, 0]]}, "at least 2 points"),
    ({"points": [[0, 0], [1, 1]]}, "of 3 coordinates"),
    ({"kind": "measurement", "points": [[0, 0, 0], [1, 0, 0], [2, 0, 0]]}, "two points"),
    ({"title": "  "}, "needs a title"),
])
def test_bad_annotations_are_refused_and_nothing_is_stored(ws, change, message):
    fields = {"kind": "polyline", "points": [[0, 0, 0], [1, 0, 0]], "title": "t", "author": "ann"} | change
    with pytest.raises(MapreviewError, match=message):
        save_annotation(ws, "site", "v1", Annotation(**fields))
    assert list_annotations(ws, "site", "v1") == []
