"""BCF (BIM Collaboration Format) 2.1 and 3.0: a version's annotations out as topics, topics in.

One topic per annotation: its GUID is the annotation's id; title, status, type (the category),
author, creation and modification dates, description (the note), the note again as a comment,
a viewpoint with the camera it was drawn from, the drawing as BCF lines and, selected, the IFC
elements it touches (:func:`reconstruction.elements.touched`; their GUIDs are those of the same
map's IFC export, :mod:`backend.ifc_export`, and the markup's header names its IfcProject and
IfcBuildingStorey), and a snapshot (a plan view of the map around the drawing, at most 1500 px). BCF coordinates are the map's world
frame: Z up, metres (the GLB export is Y up: glTF (x, y, z) = BCF (x, z, -y)).

**Nothing is lost on import**: a topic's own files (markup, viewpoints, snapshots, documents)
are kept with the annotation (its ``bcf`` field), and exporting to the same BCF version writes
them back with only mapreview's own fields updated; importing a file again updates its topics
by GUID. Exporting a topic to the other BCF version rebuilds its markup from the fields both
versions share (title, status, type, dates, authors, description, labels, comments, viewpoints
with cameras and lines, snapshots).
"""

from __future__ import annotations

import base64
import io
import re
import uuid
import xml.etree.ElementTree as ET
import zipfile
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path

import cv2
import numpy as np

from backend.errors import MapreviewError
from backend.review import CATEGORIES, STATUSES, Annotation, list_annotations, save_annotation
from backend.workspace import Workspace, inside
from reconstruction.elements import touched

BCF_VERSIONS = ("2.1", "3.0")
#: Largest side of a snapshot (pixels).
SNAPSHOT_PX = 1500
_STATUS_OUT = {"open": "Open", "in progress": "In Progress", "resolved": "Resolved"}
_STATUS_IN = {"open": "open", "active": "in progress", "in progress": "in progress", "reopened": "open",
              "resolved": "resolved", "closed": "resolved", "done": "resolved"}


@dataclass
class ImportResult:
    added: int
    updated: int


def _guid(annotation_id: str) -> str:
    try:
        return str(uuid.UUID(annotation_id))
    except ValueError:
        return str(uuid.uuid5(uuid.NAMESPACE_URL, annotation_id))


def _date(t: datetime | None) -> str:
    t = t or datetime.now(UTC).replace(tzinfo=None)
    return t.replace(microsecond=0).isoformat() + "Z"


def _parse_date(text: str | None) -> datetime | None:
    if not text:
        return None
    try:
        t = datetime.fromisoformat(text.strip().replace("Z", "+00:00"))
    except ValueError:
        return None
    return t.astimezone(UTC).replace(tzinfo=None) if t.tzinfo else t


def _sub(parent: ET.Element, tag: str, text: str | None = None, **attrs) -> ET.Element:
    e = ET.SubElement(parent, tag, {k: v for k, v in attrs.items() if v is not None})
    if text is not None:
        e.text = text
    return e


def _xyz(parent: ET.Element, tag: str, v) -> None:
    e = _sub(parent, tag)
    for name, x in zip("XYZ", v):
        _sub(e, name, repr(float(x)))


def _xml(root: ET.Element) -> bytes:
    ET.indent(root)
    return ET.tostring(root, encoding="utf-8", xml_declaration=True)


# -- writing ------------------------------------------------------------------------------------------------
def _visinfo(ann: Annotation, guid: str, version: str, components: list[tuple[str, str]] = ()) -> bytes:
    """``components``: (IFC GUID, mapreview element key) of the elements the drawing touches."""
    root = ET.Element("VisualizationInfo", {"Guid": guid})
    if components:
        comps = _sub(root, "Components")
        selection = _sub(comps, "Selection")
        for ifc_guid, key in components:
            c = _sub(selection, "Component", IfcGuid=ifc_guid)
            _sub(c, "OriginatingSystem", "mapreview")
            _sub(c, "AuthoringToolId", key)
        _sub(comps, "Visibility", DefaultVisibility="true")
    cam = ann.camera or {}
    if not cam:  # a view from 10 m above the drawing (every viewpoint needs a camera in 3.0)
        centre = np.mean(ann.points, axis=0) if ann.points else np.zeros(3)
        cam = {"position": (centre + [0, 0, 10]).tolist(), "look_at": centre.tolist(), "up": [0, 1, 0]}
    pos = np.asarray(cam["position"], float)
    direction = np.asarray(cam["look_at"], float) - pos
    direction /= max(np.linalg.norm(direction), 1e-9)
    pc = _sub(root, "PerspectiveCamera")
    _xyz(pc, "CameraViewPoint", pos)
    _xyz(pc, "CameraDirection", direction)
    _xyz(pc, "CameraUpVector", cam.get("up", (0, 0, 1)))
    _sub(pc, "FieldOfView", repr(float(cam.get("fov_deg", 60.0))))
    if version == "3.0":
        _sub(pc, "AspectRatio", repr(float(cam.get("aspect", 16 / 9))))
    pts = ann.points
    if len(pts) >= 2:
        lines = _sub(root, "Lines")
        pairs = list(zip(pts[:-1], pts[1:])) + ([(pts[-1], pts[0])] if ann.kind == "polygon" else [])
        for a, b in pairs:
            line = _sub(lines, "Line")
            _xyz(line, "StartPoint", a)
            _xyz(line, "EndPoint", b)
    return _xml(root)


def _markup(ann: Annotation, guid: str, version: str, viewpoint: str, snapshot: str | None, vp_guid: str,
            labels: list[str], model: tuple[str, str] | None = None) -> bytes:
    """``model``: the IFC GUIDs of the map's IfcProject and IfcBuildingStorey, named in the header."""
    root = ET.Element("Markup")
    if model is not None:
        header = _sub(root, "Header")
        files = header if version == "2.1" else _sub(header, "Files")
        _sub(files, "File", IfcProject=model[0], IfcSpatialStructureElement=model[1],
             **{"isExternal" if version == "2.1" else "IsExternal": "true"})
    status = _STATUS_OUT.get(ann.status, ann.status)
    topic = _sub(root, "Topic", Guid=guid, TopicType=ann.category or "Issue", TopicStatus=status)
    _sub(topic, "Title", ann.title)
    if version == "2.1":
        for lab in labels:
            _sub(topic, "Labels", lab)
    elif labels:
        ls = _sub(topic, "Labels")
        for lab in labels:
            _sub(ls, "Label", lab)
    _sub(topic, "CreationDate", _date(ann.created_at))
    _sub(topic, "CreationAuthor", ann.author)
    _sub(topic, "ModifiedDate", _date(ann.updated_at or ann.created_at))
    _sub(topic, "ModifiedAuthor", ann.author)
    if ann.note:
        _sub(topic, "Description", ann.note)
    comment_parent = root if version == "2.1" else _sub(topic, "Comments")
    if ann.note:
        c = _sub(comment_parent, "Comment", Guid=str(uuid.uuid5(uuid.UUID(guid), "comment")))
        _sub(c, "Date", _date(ann.created_at))
        _sub(c, "Author", ann.author)
        _sub(c, "Comment", ann.note)
        _sub(c, "Viewpoint", Guid=vp_guid)
    vp_parent = root if version == "2.1" else _sub(topic, "Viewpoints")
    vp = _sub(vp_parent, "Viewpoints" if version == "2.1" else "ViewPoint", Guid=vp_guid)
    _sub(vp, "Viewpoint", viewpoint)
    if snapshot:
        _sub(vp, "Snapshot", snapshot)
    return _xml(root)


def _update_markup(text: bytes, ann: Annotation) -> bytes:
    """A kept markup with mapreview's own fields (title, status, type, description) updated, and
    made schema-valid where other tools wrote what the schema forbids (a topic without its
    required creation author; BCF 2.0's comment ``Status``, ``VerbalStatus`` and ``Topic``, which
    2.1 dropped: they stay in the store with the imported file)."""
    root = ET.fromstring(text)
    topic = root.find("Topic")
    if topic.find("CreationAuthor") is None:
        after = list(topic).index(topic.find("CreationDate")) + 1 if topic.find("CreationDate") is not None else 1
        e = ET.Element("CreationAuthor")
        e.text = ann.author
        topic.insert(after, e)
    wrapper = topic.find("RelatedTopics")  # BCF 2.0 wrapped them; 2.1 lists them in the topic
    if wrapper is not None:
        at = list(topic).index(wrapper)
        topic.remove(wrapper)
        for k, rel in enumerate(wrapper.findall("RelatedTopic")):
            topic.insert(at + k, rel)
    comment_order = {"Date": 0, "Author": 1, "Comment": 2, "Viewpoint": 3, "ModifiedDate": 4, "ModifiedAuthor": 5}
    for comment in root.findall("Comment"):  # BCF 2.0's comments: status fields, a Topic link, no text
        kept = sorted((c for c in comment if c.tag in comment_order), key=lambda c: comment_order[c.tag])
        if not any(c.tag == "Comment" for c in kept):
            kept.insert(2, ET.Element("Comment"))
        for c in list(comment):
            comment.remove(c)
        comment.extend(kept)
    header = root.find("Header")
    if header is not None and len(header) == 0:
        root.remove(header)
    order = {"Header": 0, "Topic": 1, "Comment": 2, "Viewpoints": 3}  # the schema's sequence
    children = sorted(root, key=lambda c: order.get(c.tag, 4))
    for c in list(root):
        root.remove(c)
    root.extend(children)
    original = (ann.bcf or {}).get("status")
    if original is None or _STATUS_IN.get(original.lower()) != ann.status:
        topic.set("TopicStatus", _STATUS_OUT.get(ann.status, ann.status))
    if ann.category:
        topic.set("TopicType", ann.category)
    topic.find("Title").text = ann.title
    desc = topic.find("Description")
    if desc is not None:
        desc.text = ann.note
    return ET.tostring(root, encoding="utf-8", xml_declaration=True)


def snapshot_png(points_xyz: np.ndarray, colors: np.ndarray, ann: Annotation, max_px: int = SNAPSHOT_PX) -> bytes:
    """A plan view (from above, north up) of the map around an annotation, its drawing in magenta.

    Args:
        points_xyz: (N, 3) map points, metres; colors: (N, 3) uint8 RGB.
    """
    pts = np.asarray(ann.points, float).reshape(-1, 3)
    centre = pts[:, :2].mean(axis=0) if len(pts) else np.asarray((ann.camera or {}).get("look_at", (0, 0, 0)))[:2]
    half = max(2.0, float(np.abs(pts[:, :2] - centre).max()) * 1.5 if len(pts) else 2.0)
    px = min(max_px, 800)
    scale = px / (2 * half)
    img = np.full((px, px, 3), 255, np.uint8)
    if len(points_xyz):
        low = points_xyz[:, 2] < 2.0
        uv = ((points_xyz[low, :2] - centre) * [scale, -scale] + px / 2).astype(int)
        ok = (uv >= 0).all(axis=1) & (uv < px).all(axis=1)
        order = np.argsort(points_xyz[low][ok, 2])  # higher points drawn last
        img[uv[ok][order, 1], uv[ok][order, 0]] = colors[low][ok][order][:, ::-1]
    if len(pts) >= 2:
        uv = ((pts[:, :2] - centre) * [scale, -scale] + px / 2).astype(np.int32)
        cv2.polylines(img, [uv], ann.kind == "polygon", (255, 0, 255), 3)
    ok, buf = cv2.imencode(".png", img)
    return buf.tobytes()


def export_bcf(workspace: Workspace, site: str, version: str, out: Path, *, bcf_version: str = "2.1",
               overwrite: bool = False, annotations: list[Annotation] | None = None) -> Path:
    """Write the version's annotations (or the ones given) as a BCF file; returns its path."""
    from backend.mapview import load_map_view

    if bcf_version not in BCF_VERSIONS:
        raise MapreviewError(f"unknown BCF version {bcf_version!r}; choose one of {', '.join(BCF_VERSIONS)}")
    out = Path(out)
    if out.exists() and not overwrite:
        raise MapreviewError(f"{out}: exists; pass --force to replace it")
    if not out.parent.is_dir():
        raise MapreviewError(f"{out.parent}: no such folder")
    anns = list_annotations(workspace, site, version) if annotations is None else annotations
    view = load_map_view(workspace, site, version)
    elements, model, ids = [], None, None
    if view.mesh is not None and view.map_run is not None and anns:
        from backend.ifc_export import IfcIds, element_guid, project_guid
        from reconstruction.elements import map_elements

        elements = map_elements(view.mesh).all()
        ids = IfcIds(site, version, view.map_run)
        model = (project_guid(site), element_guid(ids, "storey"))
    cloud = (view.mesh.xyz, view.mesh.rgb) if view.mesh is not None else (np.zeros((0, 3)), np.zeros((0, 3), np.uint8))
    if len(cloud[0]) > 400_000:
        keep = np.random.default_rng(0).choice(len(cloud[0]), 400_000, replace=False)
        cloud = (cloud[0][keep], cloud[1][keep])
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", zipfile.ZIP_DEFLATED) as z:
        if bcf_version == "2.1":
            z.writestr("bcf.version", _xml(_version_xml("2.1")))
            project = ET.Element("ProjectExtension")
            p = _sub(project, "Project", ProjectId=str(uuid.uuid5(uuid.NAMESPACE_URL, f"mapreview:{site}")))
            _sub(p, "Name", f"{site}/{version}")
            _sub(project, "ExtensionSchema", "")
            z.writestr("project.bcfp", _xml(project))
        else:
            z.writestr("bcf.version", _xml(_version_xml("3.0")))
            ext = ET.Element("Extensions")
            types = _sub(ext, "TopicTypes")
            for c in sorted(set(CATEGORIES) | {a.category for a in anns if a.category} | {"Issue"}):
                _sub(types, "TopicType", c)
            statuses = _sub(ext, "TopicStatuses")
            for s in sorted(set(_STATUS_OUT.values()) | {_STATUS_OUT.get(a.status, a.status) for a in anns}):
                _sub(statuses, "TopicStatus", s)
            z.writestr("extensions.xml", _xml(ext))
            project = ET.Element("ProjectInfo")
            p = _sub(project, "Project", ProjectId=str(uuid.uuid5(uuid.NAMESPACE_URL, f"mapreview:{site}")))
            _sub(p, "Name", f"{site}/{version}")
            z.writestr("project.bcfp", _xml(project))
        for ann in anns:
            kept = ann.bcf or {}
            guid = kept.get("guid") or _guid(ann.annotation_id)
            if kept.get("version") != bcf_version:
                guid = guid.lower()  # 3.0 allows lower-case GUIDs only
            if kept.get("version") == bcf_version and kept.get("markup"):
                z.writestr(f"{guid}/markup.bcf", _update_markup(base64.b64decode(kept["markup"]), ann))
                for name, data in kept.get("files", {}).items():
                    raw = base64.b64decode(data)
                    z.writestr(f"{guid}/{name}", _repair_visinfo(raw) if name.lower().endswith(".bcfv") else raw)
                continue
            vp_guid = str(uuid.uuid5(uuid.UUID(guid), "viewpoint"))
            labels = ["mapreview"] + ([f"compared with {ann.compare_version}"] if ann.compare_version else [])
            components = [(element_guid(ids, e.key), e.key) for e in touched(elements, np.asarray(ann.points))] \
                if elements and ann.points else []
            z.writestr(f"{guid}/viewpoint.bcfv", _visinfo(ann, vp_guid, bcf_version, components))
            z.writestr(f"{guid}/snapshot.png", snapshot_png(*cloud, ann))
            z.writestr(f"{guid}/markup.bcf", _markup(ann, guid, bcf_version, "viewpoint.bcfv", "snapshot.png", vp_guid,
                                                     labels, model))
    tmp = out.with_name(out.name + ".part")
    tmp.write_bytes(buf.getvalue())
    tmp.replace(out)
    return out


def _repair_visinfo(raw: bytes) -> bytes:
    """A kept viewpoint made schema-valid where other tools write what the schema forbids (as
    buildingSMART's own test files do: lower-case hex colours, empty ``Lines``, ``Coloring``, ``Selection``);
    unchanged otherwise."""
    fixed = re.sub(rb'Color="([0-9a-fA-F]{6,8})"', lambda m: b'Color="' + m.group(1).upper() + b'"', raw)
    root = ET.fromstring(fixed)
    changed = False
    if not root.get("Guid"):  # required; BCF 2.0 had none
        root.set("Guid", str(uuid.uuid5(uuid.NAMESPACE_OID, fixed.decode("utf-8", "replace"))))
        changed = True
    comps = root.find("Components")
    if comps is not None and comps.find("Component") is not None:  # BCF 2.0's flat list: Selected / Visible flags
        flat = comps.findall("Component")
        for c in flat:
            comps.remove(c)

        def component(c: ET.Element) -> ET.Element:
            e = ET.Element("Component", {k: v for k, v in c.attrib.items() if k in ("IfcGuid",)})
            e.extend(child for child in c if child.tag in ("OriginatingSystem", "AuthoringToolId"))
            return e

        selected = [component(c) for c in flat if c.get("Selected", "false").lower() == "true"]
        visible = [component(c) for c in flat if c.get("Visible", "true").lower() == "true"]
        if selected:
            comps.insert(0, ET.Element("Selection"))
            comps[0].extend(selected)
        vis = ET.SubElement(comps, "Visibility", {"DefaultVisibility": "false"})
        if visible:
            ET.SubElement(vis, "Exceptions").extend(visible)
        changed = True
    for parent in list(root.iter()):
        for child in list(parent):
            if child.tag in ("Lines", "Coloring", "Selection", "ClippingPlanes") and len(child) == 0:  # need an entry
                parent.remove(child)
                changed = True
    return ET.tostring(root, encoding="utf-8", xml_declaration=True) if changed else fixed


def _version_xml(version: str) -> ET.Element:
    root = ET.Element("Version", {"VersionId": version})
    if version == "2.1":
        _sub(root, "DetailedVersion", "2.1")
    return root


# -- reading ------------------------------------------------------------------------------------------------
def _text(e: ET.Element | None, tag: str) -> str | None:
    f = e.find(tag) if e is not None else None
    return f.text.strip() if f is not None and f.text else None


def _vec(e: ET.Element | None) -> list[float] | None:
    if e is None:
        return None
    try:
        return [float(e.find(k).text) for k in "XYZ"]
    except (AttributeError, TypeError, ValueError):
        return None


def _strip_ns(root: ET.Element) -> ET.Element:
    for e in root.iter():
        if isinstance(e.tag, str) and "}" in e.tag:
            e.tag = e.tag.split("}", 1)[1]
    return root


def _viewpoint(data: bytes) -> tuple[dict | None, list[list[float]]]:
    """The camera ({"position", "look_at", "up", "fov_deg"}) and the line points of a visinfo."""
    root = _strip_ns(ET.fromstring(data))
    camera = None
    for tag in ("PerspectiveCamera", "OrthogonalCamera"):
        c = root.find(tag)
        if c is not None:
            pos, d, up = _vec(c.find("CameraViewPoint")), _vec(c.find("CameraDirection")), _vec(c.find("CameraUpVector"))
            if pos and d:
                camera = {"position": pos, "look_at": (np.asarray(pos) + np.asarray(d)).tolist(), "up": up or [0, 0, 1]}
                fov = _text(c, "FieldOfView")
                if fov:
                    camera["fov_deg"] = float(fov)
            break
    points: list[list[float]] = []
    for line in root.iter("Line"):
        a, b = _vec(line.find("StartPoint")), _vec(line.find("EndPoint"))
        if a and b:
            if not points or np.linalg.norm(np.subtract(points[-1], a)) > 1e-9:
                points.append(a)
            points.append(b)
    return camera, points


def read_bcf(path: Path) -> tuple[str, list[tuple[Annotation, dict]]]:
    """The BCF version of a file and its topics as annotations (with what was kept of each).

    Raises:
        MapreviewError: the file is no BCF archive, or a topic's markup is unreadable.
    """
    path = Path(path)
    if not path.is_file():
        raise MapreviewError(f"{path}: no such file")
    try:
        z = zipfile.ZipFile(path)
    except (zipfile.BadZipFile, OSError) as exc:
        raise MapreviewError(f"{path}: not a BCF file (BCF is a zip archive: {exc})") from None
    with z:
        names = z.namelist()
        try:
            version = _strip_ns(ET.fromstring(z.read("bcf.version"))).get("VersionId", "2.1") \
                if "bcf.version" in names else "2.1"
        except ET.ParseError as exc:
            raise MapreviewError(f"{path}: bcf.version is not XML ({exc})") from None
        if version not in BCF_VERSIONS:
            raise MapreviewError(f"{path}: BCF version {version} is not supported (only {', '.join(BCF_VERSIONS)})")
        folders = sorted({n.split("/")[0] for n in names if n.count("/") == 1 and n.endswith("/markup.bcf")})
        if not folders:
            raise MapreviewError(f"{path}: no topics (no GUID/markup.bcf inside); not a BCF file")
        topics = []
        for folder in folders:
            markup = z.read(f"{folder}/markup.bcf")
            try:
                root = _strip_ns(ET.fromstring(markup))
            except ET.ParseError as exc:
                raise MapreviewError(f"{path}: {folder}/markup.bcf is not XML ({exc})") from None
            topic = root.find("Topic")
            if topic is None or not topic.get("Guid"):
                raise MapreviewError(f"{path}: {folder}/markup.bcf has no Topic with a Guid")
            files = {n.split("/", 1)[1]: base64.b64encode(z.read(n)).decode() for n in names
                     if n.startswith(folder + "/") and not n.endswith("/") and n != f"{folder}/markup.bcf"}
            for name in files:  # kept to be written again into exported archives: none may leave its folder
                try:
                    inside(Path(folder), name)
                except MapreviewError:
                    raise MapreviewError(f"{path}: {folder}/{name} leads out of its topic's folder; "
                                         "not a BCF file to import") from None
            vps = list(root.iter("ViewPoint")) + list(root.iter("Viewpoints"))
            camera, points = None, []
            for vp in vps:  # the first camera and the first drawing of the topic's viewpoints
                name = _text(vp, "Viewpoint")
                if name and name in files:
                    try:
                        cam, pts = _viewpoint(base64.b64decode(files[name]))
                    except ET.ParseError:
                        continue
                    camera = camera or cam
                    points = points or pts
            comments = [c for c in root.iter("Comment") if c.find("Date") is not None]
            status_text = topic.get("TopicStatus") or "Open"
            guid = topic.get("Guid")
            try:
                ann_id = uuid.UUID(guid).hex
            except ValueError:
                ann_id = uuid.uuid5(uuid.NAMESPACE_URL, guid).hex
            note = _text(topic, "Description") or (_text(comments[0], "Comment") if comments else None) or ""
            ann = Annotation(
                kind="polyline" if len(points) >= 2 else "note", points=points if len(points) >= 2 else [],
                title=_text(topic, "Title") or "(untitled)", author=_text(topic, "CreationAuthor") or "unknown",
                note=note, status=_STATUS_IN.get(status_text.lower(), "open"),
                category=topic.get("TopicType") or None, camera=camera, annotation_id=ann_id,
                created_at=_parse_date(_text(topic, "CreationDate")),
                updated_at=_parse_date(_text(topic, "ModifiedDate")))
            kept = {"version": version, "guid": guid, "status": status_text,
                    "markup": base64.b64encode(markup).decode(), "files": files,
                    "comments": len(comments), "viewpoints": len(vps),
                    "snapshots": sum(n.lower().endswith((".png", ".jpg", ".jpeg")) for n in files)}
            ann.bcf = kept
            topics.append((ann, kept))
    return version, topics


def import_bcf(workspace: Workspace, site: str, version: str, path: Path) -> ImportResult:
    """Read a BCF file's topics into site/version's annotations (updated by GUID, never doubled).

    Raises:
        MapreviewError: the file is not BCF, or site/version does not exist (nothing is stored then).
    """
    _, topics = read_bcf(path)
    known = {a.annotation_id for a in list_annotations(workspace, site, version)}
    added = updated = 0
    for ann, _ in topics:
        if ann.status not in STATUSES:
            ann.status = "open"
        save_annotation(workspace, site, version, ann, keep_times=True)
        if ann.annotation_id in known:
            updated += 1
        else:
            added += 1
    return ImportResult(added, updated)
