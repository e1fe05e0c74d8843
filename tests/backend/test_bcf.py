"""BCF export and import: schema-valid 2.1 and 3.0 files, the official 2.1 test files read without
loss, round trips that keep every field, re-imports that update instead of doubling."""

from __future__ import annotations

import zipfile
from pathlib import Path

import pytest
from lxml import etree

from backend.bcf import export_bcf, import_bcf, read_bcf
from backend.errors import MapreviewError
from backend.review import Annotation, list_annotations, save_annotation
from backend.workspace import Workspace

SHARED_BCF = Path(__file__).resolve().parents[3] / "shared" / "bcf"
OFFICIAL = sorted((SHARED_BCF / "v2.1" / "test-cases").glob("*.bcf"))


@pytest.fixture(scope="module")
def schemas() -> dict:
    if not OFFICIAL:
        pytest.skip(f"BCF schemas and test files not found in {SHARED_BCF}")
    out = {}
    for version in ("2.1", "3.0"):
        folder = SHARED_BCF / f"v{version}" / "Schemas"
        out[version] = {name: etree.XMLSchema(etree.parse(str(folder / f"{name}.xsd")))
                        for name in ("markup", "visinfo", "version", "project", "extensions") if (folder / f"{name}.xsd").exists()}
    return out


def _workspace(tmp_path: Path, *versions: str) -> Workspace:
    ws = Workspace(tmp_path / "ws")
    with ws.store().transaction() as con:
        for v in versions:
            ws.store().ensure_version(con, "site", v, source="/nowhere", source_kind="images")
    return ws


def _ours() -> Annotation:
    return Annotation(kind="polygon", points=[[1, 0, 0.02], [2, 0, 0.02], [2, 1.5, 0.02]], title="Box moved",
                      author="ana", note="moved 1.5 m since v1", status="in progress", category="moved object",
                      camera={"position": [0, -3, 2], "look_at": [1.5, 0.5, 0], "up": [0, 0, 1]},
                      compare_version="v0", change_id=2)


def _validate(path: Path, schemas: dict, version: str) -> int:
    """Validate every XML member of a BCF file; returns how many were checked."""
    checked = 0
    with zipfile.ZipFile(path) as z:
        for name in z.namelist():
            kind = {"markup.bcf": "markup", "bcf.version": "version", "project.bcfp": "project",
                    "extensions.xml": "extensions"}.get(name.rsplit("/", 1)[-1])
            if name.endswith(".bcfv"):
                kind = "visinfo"
            if kind is None:
                continue
            doc = etree.fromstring(z.read(name))
            schema = schemas[version][kind]
            assert schema.validate(doc), f"{path.name}:{name}: {schema.error_log}"
            checked += 1
    return checked


@pytest.mark.parametrize("bcf_version", ["2.1", "3.0"])
def test_export_validates_against_the_official_schemas(tmp_path, schemas, bcf_version):
    ws = _workspace(tmp_path, "v1")
    save_annotation(ws, "site", "v1", _ours())
    for f in OFFICIAL:
        import_bcf(ws, "site", "v1", f)
    out = export_bcf(ws, "site", "v1", tmp_path / "out.bcf", bcf_version=bcf_version)
    topics = len(list_annotations(ws, "site", "v1"))
    assert _validate(out, schemas, bcf_version) >= topics + 2  # every markup, bcf.version, project (+ viewpoints)
    version, read = read_bcf(out)
    assert version == bcf_version and len(read) == topics


def test_official_files_import_with_topics_comments_viewpoints_snapshots(tmp_path):
    if not OFFICIAL:
        pytest.skip("no official BCF test files")
    assert len(OFFICIAL) == 20
    ws = _workspace(tmp_path, "v1")
    guids = set()
    for f in OFFICIAL:
        with zipfile.ZipFile(f) as z:
            names = z.namelist()
            markups = [n for n in names if n.endswith("/markup.bcf")]
            snaps = sum(n.lower().endswith((".png", ".jpg")) and "/" in n for n in names)
            comments = sum(sum(c.find("Date") is not None for c in etree.fromstring(z.read(m)).iter("Comment"))
                           for m in markups)
        _, topics = read_bcf(f)
        assert len(topics) == len(markups), f.name
        assert sum(k["snapshots"] for _, k in topics) == snaps, f.name
        assert sum(k["comments"] for _, k in topics) == comments, f.name
        guids |= {a.annotation_id for a, _ in topics}
        import_bcf(ws, "site", "v1", f)
    stored = {a.annotation_id: a for a in list_annotations(ws, "site", "v1")}
    assert set(stored) == guids
    maximum = next(a for a in stored.values() if a.title == "Maximum Content")
    assert (maximum.bcf["comments"], maximum.bcf["viewpoints"], maximum.bcf["snapshots"]) == (4, 3, 3)
    assert maximum.camera is not None and maximum.kind == "polyline"  # its first viewpoint's camera and lines


def test_round_trip_keeps_every_field_and_reimport_updates(tmp_path, schemas):
    ws = _workspace(tmp_path, "v1")
    ours = save_annotation(ws, "site", "v1", _ours())
    import_bcf(ws, "site", "v1", next(f for f in OFFICIAL if "MaximumInformation" in f.name))
    first = export_bcf(ws, "site", "v1", tmp_path / "a.bcf")
    other = _workspace(tmp_path / "other", "v2")  # another tool's project, or a colleague's workspace
    assert import_bcf(other, "site", "v2", first).added == len(list_annotations(ws, "site", "v1"))
    again = import_bcf(other, "site", "v2", first)
    assert again.added == 0 and again.updated == len(list_annotations(ws, "site", "v1"))
    assert len(list_annotations(other, "site", "v2")) == len(list_annotations(ws, "site", "v1"))
    with pytest.raises(MapreviewError, match="belongs to site/v1"):  # a topic lives in one version
        _ws2 = _workspace(tmp_path / "third", "v1", "v2")
        import_bcf(_ws2, "site", "v1", first)
        import_bcf(_ws2, "site", "v2", first)
    second = export_bcf(other, "site", "v2", tmp_path / "b.bcf")
    with zipfile.ZipFile(first) as za, zipfile.ZipFile(second) as zb:
        topic_files = sorted(n for n in za.namelist() if "/" in n)
        assert sorted(n for n in zb.namelist() if "/" in n) == topic_files
        for n in topic_files:
            assert za.read(n) == zb.read(n), n  # byte for byte: every field kept
    back = {a.annotation_id: a for a in list_annotations(other, "site", "v2")}[ours.annotation_id]
    assert (back.title, back.note, back.status, back.category, back.author) == (
        ours.title, ours.note, ours.status, ours.category, ours.author)
    assert back.points == [[1, 0, 0.02], [2, 0, 0.02], [2, 1.5, 0.02], [1, 0, 0.02]]  # the polygon's lines, closed
    assert back.created_at == ours.created_at.replace(microsecond=0)


def test_bad_bcf_is_refused_and_nothing_is_stored(tmp_path):
    ws = _workspace(tmp_path, "v1")
    save_annotation(ws, "site", "v1", _ours())
    bad = tmp_path / "bad.bcf"
    bad.write_bytes(b"this is not a zip")
    with pytest.raises(MapreviewError, match="not a BCF file"):
        import_bcf(ws, "site", "v1", bad)
    other = tmp_path / "other.bcf"
    with zipfile.ZipFile(other, "w") as z:
        z.writestr("readme.txt", "hello")
    with pytest.raises(MapreviewError, match="no topics"):
        import_bcf(ws, "site", "v1", other)
    broken = tmp_path / "broken.bcf"
    with zipfile.ZipFile(broken, "w") as z:
        z.writestr("bcf.version", "<Version VersionId='2.1'/>")
        z.writestr("0a1b2c3d-0000-4000-8000-000000000001/markup.bcf", "<Markup><Topic")
    with pytest.raises(MapreviewError, match="markup.bcf is not XML"):
        import_bcf(ws, "site", "v1", broken)
    # A topic file named to leave its folder (it would be written out again on export: a "zip slip").
    slip = tmp_path / "slip.bcf"
    guid = "0a1b2c3d-0000-4000-8000-000000000002"
    with zipfile.ZipFile(slip, "w") as z:
        z.writestr("bcf.version", "<Version VersionId='2.1'/>")
        z.writestr(f"{guid}/markup.bcf", f"<Markup><Topic Guid='{guid}'><Title>t</Title></Topic></Markup>")
        z.writestr(f"{guid}/../../outside.png", b"png")
    with pytest.raises(MapreviewError, match=f"slip.bcf: {guid}/../../outside.png leads out of its topic's folder"):
        import_bcf(ws, "site", "v1", slip)
    assert len(list_annotations(ws, "site", "v1")) == 1
    with pytest.raises(MapreviewError, match="exists"):
        export_bcf(ws, "site", "v1", bad)


@pytest.mark.parametrize("bcf_version", ["2.1", "3.0"])
def test_a_drawing_around_an_object_selects_its_ifc_elements(demo_run, tmp_path, schemas, bcf_version):
    """A polygon drawn on the floor around an object of the demo map: the topic's viewpoint
    selects that object's and the floor slab's IFC elements, by the GUIDs the IFC export of the
    same map gives them, and its header names the IFC project and storey."""
    import ifcopenshell

    from backend.export import export_map
    from backend.ifc_export import IfcIds, element_guid, project_guid
    from backend.mapview import load_map_view
    from reconstruction.elements import map_elements

    ws = Workspace(demo_run.workspace)
    view = load_map_view(ws, "demo", "v1")
    elements = map_elements(view.mesh)
    from shapely.geometry import Point, Polygon

    floor = Polygon(elements.slabs[0].outline)
    # an object standing on the seen floor (not a wall's foot, nor something beyond the floor's edge)
    box = next(e for e in elements.obstacles if e.z_max < 1.5 and floor.contains(Point(e.outline.mean(axis=0))))
    lo, hi = box.outline.min(axis=0) - 0.1, box.outline.max(axis=0) + 0.1
    ring = [[lo[0], lo[1], 0.0], [hi[0], lo[1], 0.0], [hi[0], hi[1], 0.0], [lo[0], hi[1], 0.0]]
    drawn = Annotation(kind="polygon", points=ring, title="what is this?", author="ana")
    out = export_bcf(ws, "demo", "v1", tmp_path / "v1.bcf", bcf_version=bcf_version, annotations=[drawn])
    assert _validate(out, schemas, bcf_version) >= 4
    with zipfile.ZipFile(out) as z:
        visinfo = etree.fromstring(z.read(next(n for n in z.namelist() if n.endswith(".bcfv"))))
        markup = etree.fromstring(z.read(next(n for n in z.namelist() if n.endswith("markup.bcf"))))
    selected = {c.get("IfcGuid"): c.findtext("AuthoringToolId") for c in visinfo.iter("Component")}
    ids = IfcIds("demo", "v1", view.map_run)
    assert selected[element_guid(ids, box.key)] == box.key
    assert selected[element_guid(ids, "slab-0")] == "slab-0"
    assert all(element_guid(ids, key) == guid for guid, key in selected.items())
    header = next(markup.iter("File"))
    assert header.get("IfcProject") == project_guid("demo")
    assert header.get("IfcSpatialStructureElement") == element_guid(ids, "storey")
    ifc = tmp_path / "v1.ifc"
    export_map(ws, "demo", "v1", "ifc", ifc)
    model = ifcopenshell.open(str(ifc))
    for guid, key in selected.items():
        assert model.by_guid(guid).Name == key.replace("-", " ")
    assert model.by_guid(header.get("IfcSpatialStructureElement")).is_a("IfcBuildingStorey")
