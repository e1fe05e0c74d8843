"""``mapreview eval changes SITE``: the comparison of a synthetic site's versions against its truth.

The site must come from ``mapreview demo`` (the fixed demo, or ``--layout random``): its
versions' source folders hold the rendered drives with ``drive.json`` (true poses) and, beside
them, ``site.json`` with the true changes and what each drive saw of them
(:func:`data.layout.observe_changes`). The first and the last version are compared (the stage
runs when it has not).

**Truth in A's frame**: each drive's map is tied to the true world by a similarity fitted to its
camera centres (Umeyama); the true boxes are mapped into A's map frame with A's.
**Registration error**: B's camera centres mapped by the registration, against their true
positions mapped into A's frame (RMS, metres), and the angle between the registration's
rotation and the true one (degrees).
**Matching** (DESIGN.md): a change object and a true change match when one of the object's
places (removed: where it was; added: where it is; moved: both) overlaps the same kind of place
of the true change in the floor plane (IoU > 0) or their centres lie within 0.5 m. A true change
counts when a detector could see it (``expected`` is not ``unobserved``); it is *found* when an
object matches it, *correct* when a matching object has the true change's type (or the type
its visibility allows: a move seen on one side only is a removal or an addition). An object that
matches no countable true change is *false*; one that stands where the other drive never looked
(the truth's seen grid; or an unobserved true change) is also *unobserved_reported*.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from backend.compare import compare_versions, load_comparison
from backend.errors import MapreviewError
from backend.workspace import Workspace
from data.layout import SeenGrid
from reconstruction.align import camera_centers
from reconstruction.changes import ChangeObject
from reconstruction.pose_metrics import rotation_angle_deg, umeyama

#: Centres of a change object and a true change within this match (metres).
CENTRE_MATCH_M = 0.5
#: A reported place counts as unobserved by the other drive below this seen share.
UNSEEN_SHARE = 0.2


def _site_versions(workspace: Workspace, site: str) -> list[tuple[str, Path]]:
    with workspace.store().reader() as con:
        rows = con.execute("SELECT v.name, v.source FROM versions v JOIN sites s USING (site_id) WHERE s.name = ? "
                           "ORDER BY v.created_at, v.version_id", [site]).fetchall()
    if len(rows) < 2:
        raise MapreviewError(f"site {site!r} in {workspace.root} needs two versions to evaluate changes "
                             f"(it has {len(rows)}); run `mapreview demo` (or `demo --layout random --seed S`)")
    return [(n, Path(src)) for n, src in rows]


def _gt_from_map(workspace: Workspace, site: str, version: str, source: Path) -> tuple[float, np.ndarray, np.ndarray]:
    """Similarity (s, R, t) with x_gt = s R x_map + t, fitted to the version's camera centres."""
    drive = json.loads((source / "drive.json").read_text())
    truth = {}
    for rec in drive["frames"]:
        T = np.eye(4)
        T[:3] = np.asarray(rec["cam_from_world"], float)
        truth[rec["color"]] = np.linalg.inv(T)[:3, 3]
    with workspace.store().version_reader(site, version) as (con, vid):
        rows = con.execute("SELECT source_name, cam_from_world FROM frames WHERE version_id = ? AND registered",
                           [vid]).fetchall()
    matched = [(np.asarray(pose, float).reshape(3, 4), truth[name]) for name, pose in rows if name in truth]
    if len(matched) < 3:
        raise MapreviewError(f"{site}/{version}: fewer than 3 posed frames match {source / 'drive.json'}")
    return umeyama(camera_centers(np.array([p for p, _ in matched])), np.array([g for _, g in matched]))


def _box_in(box: list[float], s: float, R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """An (x0, y0, x1, y1) floor box mapped by x' = s R x + t (its corners' bounding box)."""
    x0, y0, x1, y1 = box
    corners = np.array([[x0, y0, 0], [x1, y0, 0], [x1, y1, 0], [x0, y1, 0]], float)
    p = corners @ (s * R).T + t
    return np.r_[p[:, :2].min(axis=0), p[:, :2].max(axis=0)]


def _match(a: np.ndarray, b: np.ndarray) -> bool:
    overlap = np.minimum(a[2:], b[2:]) - np.maximum(a[:2], b[:2])
    centres = np.linalg.norm((a[:2] + a[2:]) / 2 - (b[:2] + b[2:]) / 2)
    return bool((overlap > 0).all() or centres <= CENTRE_MATCH_M)


@dataclass
class ChangeTruth:
    """A synthetic site's true changes in A's map frame, and what each drive saw."""

    site: str
    version_a: str
    version_b: str
    changes: list[dict]  #: site.json's changes
    places: list[dict[str, np.ndarray]]  #: per change: "from" / "to" -> (x0, y0, x1, y1) in A's map frame
    gt_from_a: tuple[float, np.ndarray, np.ndarray]  #: x_truth = s R x_A + t
    a_from_gt: tuple[float, np.ndarray, np.ndarray]
    gt_from_b: tuple[float, np.ndarray, np.ndarray]
    grids: dict[str, SeenGrid]  #: version -> the floor cells its drive saw (truth frame)
    driven_m: float  #: the mean path length of the two drives

    def score(self, objects: list[ChangeObject]) -> dict:
        """Match change objects to the true changes (module doc): counts and a table per change."""
        reported = [_object_places(o) for o in objects]
        per_change = []
        matched: set[int] = set()
        for ch, places in zip(self.changes, self.places):
            hits = [k for k, op in enumerate(reported) if any(s in op and _match(op[s], p) for s, p in places.items())]
            counts = ch.get("expected", ch["change"]) != "unobserved"
            kinds = [objects[k].kind for k in hits]
            correct = any(k in (ch["change"], ch.get("expected")) for k in kinds)
            if counts:
                matched.update(hits)
            per_change.append({"object": ch["object"], "change": ch["change"],
                               "expected": ch.get("expected", ch["change"]), "counted": counts,
                               "found": bool(hits) and counts, "correct": correct and counts, "reported_as": kinds,
                               "distance_m": ch.get("distance_m")})
        unobserved_true = [k for k, ch in enumerate(self.changes) if ch.get("expected") == "unobserved"]
        false, unobserved_reported = [], []
        for k, (o, op) in enumerate(zip(objects, reported)):
            other = self.version_b if o.kind in ("removed", "moved") else self.version_a
            where = op.get("from") if o.kind in ("removed", "moved") else op["to"]
            unseen = other in self.grids and \
                self.grids[other].share_seen(_box_in(list(where), *self.gt_from_a)) < UNSEEN_SHARE
            on_unobserved = any(any(s in op and _match(op[s], p) for s, p in self.places[i].items())
                                for i in unobserved_true)
            if unseen or on_unobserved:
                unobserved_reported.append(k + 1)
            if k not in matched:
                false.append(k + 1)
        counted = [p for p in per_change if p["counted"]]
        return {
            "changes_true": len(counted), "changes_all": len(per_change),
            "changes_found": sum(p["found"] for p in counted), "changes_correct": sum(p["correct"] for p in counted),
            "false_changes": len(false), "false_objects": false,
            "false_per_10m": len(false) / self.driven_m * 10 if self.driven_m > 0 else None,
            "driven_m": self.driven_m, "unobserved_reported": len(unobserved_reported),
            "unobserved_objects": unobserved_reported, "change_objects": len(objects), "per_change": per_change,
        }


def _object_places(o: ChangeObject) -> dict[str, np.ndarray]:
    box = np.r_[o.box_min[:2], o.box_max[:2]]
    if o.kind == "moved":
        return {"from": np.r_[o.from_min[:2], o.from_max[:2]], "to": box}
    return {"from" if o.kind == "removed" else "to": box}


def change_truth(workspace: Workspace, site: str = "demo") -> ChangeTruth:
    """The truth of the site's first and last versions (raises when the site has none)."""
    versions = _site_versions(workspace, site)
    (name_a, src_a), (name_b, src_b) = versions[0], versions[-1]
    site_json = src_a.parent / "site.json"
    if not site_json.exists():
        raise MapreviewError(f"{site_json}: missing; eval changes needs a synthetic site with ground truth "
                             f"(`mapreview demo`, or `demo --layout random --seed S`)")
    truth = json.loads(site_json.read_text())
    sa, Ra, ta = _gt_from_map(workspace, site, name_a, src_a)
    # A's map from the truth: x_a = (R_a^T (x - t_a)) / s_a.
    a_from_gt = (1.0 / sa, Ra.T, -Ra.T @ ta / sa)
    places = []
    for ch in truth["changes"]:
        p = {}
        if "footprint_from" in ch:
            p["from"] = _box_in(ch["footprint_from"], *a_from_gt)
        if "footprint_to" in ch:
            p["to"] = _box_in(ch["footprint_to"], *a_from_gt)
        places.append(p)
    grids = {v: SeenGrid.load(src / "seen-grid.npz") for v, src in ((name_a, src_a), (name_b, src_b))
             if (src / "seen-grid.npz").exists()}
    path = truth.get("path_length_m") or {}
    driven = float(np.mean([path.get(v, 0.0) for v in (name_a, name_b)])) if path else float("nan")
    return ChangeTruth(site, name_a, name_b, truth["changes"], places, (sa, Ra, ta), a_from_gt,
                       _gt_from_map(workspace, site, name_b, src_b), grids, driven)


def eval_changes(workspace: Workspace, site: str = "demo") -> dict:
    """Compare the site's first and last versions (if not done) and score the change objects."""
    truth = change_truth(workspace, site)
    name_a, name_b = truth.version_a, truth.version_b
    compare_versions(workspace, site, name_a, name_b)
    comp = load_comparison(workspace, site, name_a, name_b)
    result = {"site": site, "version_a": name_a, "version_b": name_b, "registered": comp.status == "registered",
              "registration_reason": comp.reason}
    with workspace.store().version_reader(site, name_b) as (con, vid):
        poses = con.execute("SELECT cam_from_world FROM frames WHERE version_id = ? AND registered", [vid]).fetchall()
    centres_b = camera_centers(np.array([np.asarray(p, float).reshape(3, 4) for (p,) in poses]))
    T = comp.a_from_b
    est = centres_b @ T[:3, :3].T + T[:3, 3]
    sb, Rb, tb = truth.gt_from_b
    s_a, R_a, t_a = truth.a_from_gt
    true_a = (centres_b @ (sb * Rb).T + tb) @ (s_a * R_a).T + t_a
    result["registration_error_m"] = float(np.sqrt(((est - true_a) ** 2).sum(axis=1).mean()))
    R_true = R_a @ Rb  # rotation of a_from_gt o gt_from_b
    R_est = T[:3, :3] / np.cbrt(np.linalg.det(T[:3, :3]))
    result["registration_error_deg"] = float(rotation_angle_deg((R_est @ R_true.T)[None])[0])
    result.update(truth.score(comp.changes))
    result["compare_seconds"] = comp.summary.get("seconds", {}).get("total")
    return result


def format_changes(r: dict) -> str:
    """The figures of :func:`eval_changes` as a readable table."""
    lines = [f"{r['site']}: {r['version_b']} against {r['version_a']}"
             + ("" if r["registered"] else f": NOT registered ({r['registration_reason']})"),
             f"  registration error  {r['registration_error_m'] * 100:.2f} cm, {r['registration_error_deg']:.3f} deg",
             f"  true changes        {r['changes_true']} observable of {r['changes_all']}",
             f"  found / correct     {r['changes_found']} / {r['changes_correct']}",
             f"  false objects       {r['false_changes']} ({r['false_per_10m']:.2f} per 10 m of {r['driven_m']:.1f} m)"
             if r["false_per_10m"] is not None else f"  false objects       {r['false_changes']}",
             f"  unobserved reported {r['unobserved_reported']}",
             f"  {'object':<10} {'change':<8} {'visible as':<11} {'found':<6} {'correct':<8} reported as"]
    for p in r["per_change"]:
        lines.append(f"  {p['object']:<10} {p['change']:<8} {p['expected']:<11} {str(p['found']):<6} "
                     f"{str(p['correct']):<8} {', '.join(p['reported_as']) or '-'}")
    return "\n".join(lines)



