"""IFC 4 export of the demo map, read back with ifcopenshell: the spatial structure, units, one
element per map element with its property set and fixed GUID, walls where the demo's walls are,
the slab under the floor the drive saw, the objects' coloured triangles within their budget."""

from __future__ import annotations

import json

import ifcopenshell
import ifcopenshell.geom
import ifcopenshell.util.element
import ifcopenshell.util.placement
import numpy as np
import pytest
from shapely.geometry import Point, Polygon

from backend.evaluate_changes import change_truth
from backend.export import export_map
from backend.ifc_export import DEFAULT_IFC_FACES, IfcIds, element_guid, project_guid
from backend.mapview import load_map_view
from backend.workspace import Workspace
from data.scene import DEMO_LAYOUT
from perception.labels import Label
from reconstruction.elements import map_elements


@pytest.fixture(scope="module")
def demo_ifc(demo_run, tmp_path_factory):
    ws = Workspace(demo_run.workspace)
    out = tmp_path_factory.mktemp("ifc") / "v1.ifc"
    steps = []
    files = export_map(ws, "demo", "v1", "ifc", out, progress=lambda step, fraction: steps.append((step, fraction)))
    view = load_map_view(ws, "demo", "v1")
    return ws, files, ifcopenshell.open(str(out)), map_elements(view.mesh), view, steps


def test_the_ifc_holds_one_storey_in_metres_and_every_element_with_its_properties(demo_ifc):
    ws, files, f, elements, view, steps = demo_ifc
    assert [p.name for p in files] == ["v1.ifc", "v1.ifc.json"]
    assert f.schema == "IFC4"
    for cls in ("IfcProject", "IfcSite", "IfcBuilding", "IfcBuildingStorey"):
        assert len(f.by_type(cls)) == 1, cls
    assert f.by_type("IfcProject")[0].GlobalId == project_guid("demo")
    length = [u for u in f.by_type("IfcSIUnit") if u.UnitType == "LENGTHUNIT"]
    assert [(u.Name, u.Prefix) for u in length] == [("METRE", None)]
    storey = f.by_type("IfcBuildingStorey")[0]
    contained = {e.GlobalId for rel in storey.ContainsElements for e in rel.RelatedElements}
    ids = IfcIds("demo", "v1", view.map_run)
    want = {"IfcSlab": elements.slabs, "IfcWall": elements.walls,
            "IfcBuildingElementProxy": elements.obstacles + elements.other}
    sidecar = json.loads(files[1].read_text())
    assert sidecar["ifc"]["elements"] == {cls: len(v) for cls, v in want.items()}
    assert len(elements.walls) >= 5
    for cls, expected in want.items():
        got = {e.GlobalId: e for e in f.by_type(cls)}
        assert set(got) == {element_guid(ids, e.key) for e in expected}, cls
        assert set(got) <= contained
        for element in expected:
            pset = ifcopenshell.util.element.get_psets(got[element_guid(ids, element.key)])["Mapreview_Map"]
            assert pset["ElementKey"] == element.key
            assert pset["Label"] == element.label.name.lower()
            assert pset["Confidence"] == pytest.approx(element.confidence, abs=1e-4)
            assert pset["MapVertices"] == element.vertices
    site = ifcopenshell.util.element.get_psets(f.by_type("IfcSite")[0])["Mapreview_Map"]
    assert (site["Site"], site["Version"], site["Units"], site["MapRun"]) == ("demo", "v1", "metres", view.map_run)
    assert steps[0] == ("reading the map", 0.0) and steps[-1] == ("done", 1.0)
    assert [s for s, _ in steps].count("IFC wall-0") == 1
    assert all(a[1] <= b[1] for a, b in zip(steps, steps[1:]))


def test_the_ifc_walls_stand_on_the_demo_walls(demo_ifc):
    ws, files, f, elements, view, steps = demo_ifc
    s, R, t = change_truth(ws).gt_from_a  # the truth's frame from v1's
    true = np.array(DEMO_LAYOUT.walls, float)
    for wall in f.by_type("IfcWall"):
        M = ifcopenshell.util.placement.get_local_placement(wall.ObjectPlacement)
        axis = next(r for r in wall.Representation.Representations if r.RepresentationIdentifier == "Axis")
        ends = np.array([p.Coordinates for p in axis.Items[0].Points], float)
        world = np.c_[ends, np.zeros(2), np.ones(2)] @ M.T
        a, b = ((s * R @ world[:, :3].T).T + t)[:, :2]
        d = (b - a) / np.linalg.norm(b - a)
        best = []
        for p, q in true:
            e = (q - p) / np.linalg.norm(q - p)
            normal = np.array([-e[1], e[0]])
            best.append((abs((a - p) @ normal) + abs((b - p) @ normal), abs(float(d @ e))))
        offset, cos = min(best)
        assert offset / 2 <= 0.05 and cos >= np.cos(np.radians(2)), wall.Name
        body = next(r for r in wall.Representation.Representations if r.RepresentationIdentifier == "Body")
        solid = body.Items[0]
        assert solid.SweptArea.YDim == pytest.approx(0.1) and solid.Depth > 1.0  # nominal thickness, seen height


def test_the_ifc_slab_lies_under_the_floor_and_the_objects_keep_their_triangles(demo_ifc):
    ws, files, f, elements, view, steps = demo_ifc
    settings = ifcopenshell.geom.settings()
    settings.set("use-world-coords", True)
    slab = f.by_type("IfcSlab")[0]
    assert slab.PredefinedType == "FLOOR"
    verts = np.array(ifcopenshell.geom.create_shape(settings, slab).geometry.verts).reshape(-1, 3)
    assert verts[:, 2].min() == pytest.approx(-0.2, abs=1e-6) and verts[:, 2].max() == pytest.approx(0.0, abs=1e-6)
    outline = Polygon(elements.slabs[0].outline)
    assert ifcopenshell.util.element.get_psets(slab)["Mapreview_Map"]["Area"] == pytest.approx(outline.area, rel=1e-3)
    floor = view.mesh.xyz[view.mesh.labels == Label.FLOOR][::50, :2]
    inside = np.mean([outline.buffer(0.05).contains(Point(p)) for p in floor])
    assert inside >= 0.97
    proxies = f.by_type("IfcBuildingElementProxy")
    meshes = [r.Items[0] for p in proxies for r in p.Representation.Representations]
    assert all(m.is_a("IfcTriangulatedFaceSet") for m in meshes)
    triangles = sum(len(m.CoordIndex) for m in meshes)
    sidecar = json.loads(files[1].read_text())["ifc"]
    assert triangles == sidecar["triangles"] <= DEFAULT_IFC_FACES
    assert sidecar["triangles_fused"] == sum(len(e.faces) for e in elements.obstacles + elements.other)
    assert len(f.by_type("IfcIndexedColourMap")) == len(meshes)
    lo, hi = view.mesh.xyz.min(axis=0) - 1e-3, view.mesh.xyz.max(axis=0) + 1e-3
    for m in meshes[:5]:
        xyz = np.array(m.Coordinates.CoordList)
        assert (xyz >= lo).all() and (xyz <= hi).all()
    assert {p.ObjectType for p in proxies} == {"obstacle", "other"}
    # the demo's obstacles (8 in v1, 6 of them seen whole enough) stand inside an object's outline
    s, R, t = change_truth(ws).gt_from_a
    outlines = [Polygon([(s * R @ np.r_[xy, 0.0] + t)[:2] for xy in o.outline]).buffer(0.05)
                for o in elements.obstacles]
    inside = [name for name, spec in DEMO_LAYOUT.obstacles["v1"].items()
              if any(o.contains(Point(spec[3].x, spec[3].y)) for o in outlines)]
    assert len(inside) >= 6, inside
    assert len(elements.obstacles) <= 3 * len(DEMO_LAYOUT.obstacles["v1"])  # objects, not fragments
