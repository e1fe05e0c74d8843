"""The map as an IFC 4 building model (ifcopenshell), for BIM and CAFM tools.

One IfcProject (the site) / IfcSite / IfcBuilding / IfcBuildingStorey (the version, at
elevation 0) holds the map's elements (:mod:`reconstruction.elements`):

- each floor region as an **IfcSlab** (FLOOR): its outline extruded down by a nominal thickness
  from z = 0;
- each straight wall as an **IfcWall**: a box on the seen face (nominal thickness behind it, the
  seen height) and its axis;
- each object standing on the floor as an **IfcBuildingElementProxy** (ObjectType ``obstacle``)
  with the map's own triangles (IfcTriangulatedFaceSet, coloured per face by the scan), and the
  rest of the map (ceiling, clutter) as one more proxy (ObjectType ``other``).

Every element carries the property set ``Mapreview_Map`` (Label, Confidence, MapVertices,
ElementKey, and what is nominal); the IfcSite carries the map's own (site, version, units,
scale and up sources, warnings). Z up, metres, the map's own frame (no georeference).

GUIDs are fixed by the site, version, map run and element key (:func:`element_guid`), so a BCF
file written for the same map refers to the same elements (:mod:`backend.bcf`).
"""

from __future__ import annotations

import uuid
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from backend.lod import simplify_mesh
from perception.labels import LABEL_COLORS, Label
from reconstruction.elements import MapElements, Slab, Surface, Wall

#: The IFC class each kind of element becomes.
IFC_CLASS = {"slab": "IfcSlab", "wall": "IfcWall", "obstacle": "IfcBuildingElementProxy",
             "other": "IfcBuildingElementProxy"}
PSET = "Mapreview_Map"
#: Triangles in an IFC export unless asked otherwise: the obstacles' and other surfaces' together
#: (text IFC takes ~100 bytes a triangle; BIM tools slow down past a few hundred thousand).
DEFAULT_IFC_FACES = 300_000


@dataclass(frozen=True)
class IfcIds:
    """What names the map's model: the GUIDs follow from these."""

    site: str
    version: str
    map_run: int


def _compress(u: uuid.UUID) -> str:
    import ifcopenshell.guid

    return ifcopenshell.guid.compress(u.hex)


def project_uuid(site: str) -> uuid.UUID:
    """The site's project: the same UUID names it in IFC (IfcProject) and BCF (ProjectId)."""
    return uuid.uuid5(uuid.NAMESPACE_URL, f"mapreview:{site}")


def element_guid(ids: IfcIds, key: str) -> str:
    """The IFC GlobalId (22 characters) of element ``key`` of a map, or of its ``storey``."""
    return _compress(uuid.uuid5(uuid.NAMESPACE_URL, f"mapreview:{ids.site}/{ids.version}/map-{ids.map_run}/{key}"))


def project_guid(site: str) -> str:
    return _compress(project_uuid(site))


def write_ifc(out: Path, elements: MapElements, ids: IfcIds, site_properties: dict[str, str | float | int],
              max_faces: int = DEFAULT_IFC_FACES, progress: Callable[[str, float], None] | None = None) -> dict:
    """Write ``elements`` as an IFC 4 file ``out``; returns what it holds (per class counts,
    triangles written and fused) for the sidecar.

    ``max_faces``: the surfaces' triangles in all, each surface simplified in proportion
    (:func:`backend.lod.simplify_mesh`) when they have more. ``progress(step, fraction)`` is told
    as elements are written.
    """
    import ifcopenshell
    import ifcopenshell.api.aggregate
    import ifcopenshell.api.context
    import ifcopenshell.api.project
    import ifcopenshell.api.pset
    import ifcopenshell.api.root
    import ifcopenshell.api.spatial
    import ifcopenshell.api.unit

    api = ifcopenshell.api
    f = api.project.create_file(version="IFC4")
    project = api.root.create_entity(f, ifc_class="IfcProject", name=ids.site)
    project.GlobalId = project_guid(ids.site)
    api.unit.assign_unit(f, units=[api.unit.add_si_unit(f, unit_type=t)
                                   for t in ("LENGTHUNIT", "AREAUNIT", "VOLUMEUNIT", "PLANEANGLEUNIT")])
    model = api.context.add_context(f, context_type="Model")
    body = api.context.add_context(f, context_type="Model", context_identifier="Body", target_view="MODEL_VIEW",
                                   parent=model)
    axis = api.context.add_context(f, context_type="Model", context_identifier="Axis", target_view="GRAPH_VIEW",
                                   parent=model)
    site = api.root.create_entity(f, ifc_class="IfcSite", name=ids.site)
    building = api.root.create_entity(f, ifc_class="IfcBuilding", name=ids.site)
    storey = api.root.create_entity(f, ifc_class="IfcBuildingStorey", name=f"{ids.version} (mapped)")
    site.GlobalId, building.GlobalId, storey.GlobalId = (element_guid(ids, k) for k in ("site", "building", "storey"))
    storey.Elevation = 0.0
    api.aggregate.assign_object(f, products=[site], relating_object=project)
    api.aggregate.assign_object(f, products=[building], relating_object=site)
    api.aggregate.assign_object(f, products=[storey], relating_object=building)
    placement = None  # each placed in the one above it, all at the map's origin
    for spatial in (site, building, storey):
        spatial.ObjectPlacement = placement = _placement(f, placement, np.eye(4))
    _pset(f, site, site_properties)
    writer = _Writer(f, body, axis, storey.ObjectPlacement)
    surfaces = [*elements.obstacles, *elements.other]
    fused = sum(len(s.faces) for s in surfaces)
    share = min(1.0, max_faces / fused) if fused else 1.0
    products, written = [], 0
    todo = elements.all()
    for i, element in enumerate(todo):
        kind = element.key.rsplit("-", 1)[0]
        product = api.root.create_entity(f, ifc_class=IFC_CLASS[kind], name=element.key.replace("-", " "),
                                         predefined_type="FLOOR" if kind == "slab" else None)
        product.GlobalId = element_guid(ids, element.key)
        props: dict[str, str | float | int | bool] = {
            "Label": element.label.name.lower(), "Confidence": round(element.confidence, 4),
            "MapVertices": element.vertices, "ElementKey": element.key}
        if isinstance(element, Slab):
            writer.slab(product, element)
            props |= {"Area": round(element.area, 3), "ThicknessNominal": True}
        elif isinstance(element, Wall):
            writer.wall(product, element)
            props |= {"Length": round(element.length, 3), "SeenHeight": round(element.z_max, 3),
                      "ThicknessNominal": True}
        else:
            product.ObjectType = kind
            written += writer.surface(product, element, share)
            props |= {"Height": round(element.z_max, 3), "Triangles": len(element.faces)}
        _pset(f, product, props)
        products.append(product)
        if progress is not None:
            progress(f"IFC {element.key}", (i + 1) / max(len(todo), 1))
    if products:
        api.spatial.assign_container(f, products=products, relating_structure=storey)
    f.write(str(out))
    return {"elements": dict(Counter(p.is_a() for p in products)), "triangles": written, "triangles_fused": fused, "project_guid": project.GlobalId,
            "storey_guid": storey.GlobalId}


def _pset(f, product, properties: dict) -> None:
    import ifcopenshell.api.pset

    pset = ifcopenshell.api.pset.add_pset(f, product=product, name=PSET)
    ifcopenshell.api.pset.edit_pset(f, pset=pset, properties=properties)


def _placement(f, relative_to, matrix: np.ndarray):
    """An IfcLocalPlacement of the (4, 4) ``matrix`` (its axes and origin) relative to another."""
    m = np.asarray(matrix, float)
    position = f.createIfcAxis2Placement3D(f.createIfcCartesianPoint(tuple(map(float, m[:3, 3]))),
                                           f.createIfcDirection(tuple(map(float, m[:3, 2]))),
                                           f.createIfcDirection(tuple(map(float, m[:3, 0]))))
    return f.createIfcLocalPlacement(relative_to, position)


class _Writer:
    """Geometry of each element kind, in the storey's placement (the map's frame)."""

    def __init__(self, f, body, axis, storey_placement) -> None:
        self.f, self.body, self.axis, self.storey = f, body, axis, storey_placement
        self.styles: dict[Label, object] = {}

    def _style(self, item, label: Label) -> None:
        f = self.f
        if label not in self.styles:
            r, g, b = (c / 255 for c in LABEL_COLORS[label])
            shading = f.createIfcSurfaceStyleShading(f.createIfcColourRgb(None, r, g, b), 0.0)
            self.styles[label] = f.createIfcSurfaceStyle(label.name.lower(), "BOTH", [shading])
        f.createIfcStyledItem(item, [self.styles[label]], None)

    def _assign(self, product, reps: list) -> None:
        product.Representation = self.f.createIfcProductDefinitionShape(None, None, reps)

    def slab(self, product, slab: Slab) -> None:
        f = self.f
        pts = [f.createIfcCartesianPoint((float(x), float(y))) for x, y in slab.outline]
        curve = f.createIfcPolyline(pts + pts[:1])
        profile = f.createIfcArbitraryClosedProfileDef("AREA", None, curve)
        solid = f.createIfcExtrudedAreaSolid(profile, f.createIfcAxis2Placement3D(
            f.createIfcCartesianPoint((0.0, 0.0, -slab.thickness)), None, None),
            f.createIfcDirection((0.0, 0.0, 1.0)), slab.thickness)
        self._style(solid, Label.FLOOR)
        product.ObjectPlacement = _placement(f, self.storey, np.eye(4))
        self._assign(product, [f.createIfcShapeRepresentation(self.body, "Body", "SweptSolid", [solid])])

    def wall(self, product, wall: Wall) -> None:
        f = self.f
        start, end = wall.start, wall.end
        x = np.r_[(end - start) / max(wall.length, 1e-9), 0.0]
        y = np.r_[wall.inward, 0.0]
        if np.cross(x, y)[2] < 0:  # local axes x along, y into the wall, z up: right-handed
            start, end, x = end, start, -x
        matrix = np.eye(4)
        matrix[:3, 0], matrix[:3, 1], matrix[:3, 2] = x, y, (0.0, 0.0, 1.0)
        matrix[:2, 3] = start
        matrix[2, 3] = wall.z_min
        product.ObjectPlacement = _placement(f, self.storey, matrix)
        length, height = wall.length, max(wall.z_max - wall.z_min, 1e-3)
        # the rectangle's centre in local (x, y): along the wall, half the thickness in
        profile = f.createIfcRectangleProfileDef("AREA", None, f.createIfcAxis2Placement2D(
            f.createIfcCartesianPoint((length / 2, wall.thickness / 2)), None), length, wall.thickness)
        solid = f.createIfcExtrudedAreaSolid(profile, f.createIfcAxis2Placement3D(
            f.createIfcCartesianPoint((0.0, 0.0, 0.0)), None, None), f.createIfcDirection((0.0, 0.0, 1.0)), height)
        self._style(solid, Label.WALL)
        axis = f.createIfcPolyline([f.createIfcCartesianPoint((0.0, 0.0)), f.createIfcCartesianPoint((length, 0.0))])
        self._assign(product, [f.createIfcShapeRepresentation(self.axis, "Axis", "Curve2D", [axis]),
                               f.createIfcShapeRepresentation(self.body, "Body", "SweptSolid", [solid])])

    def surface(self, product, surface: Surface, share: float) -> int:
        """The surface's triangles (simplified to ``share`` of them), coloured per face; returns
        how many were written."""
        f = self.f
        xyz, faces, rgb = surface.xyz, surface.faces, surface.rgb
        if share < 1.0:
            keep, faces = simplify_mesh(xyz, faces, max(int(len(faces) * share / 2), 4))
            xyz, rgb = xyz[keep], rgb[keep]
            if not len(faces):  # too small to keep at this budget: its hull's corners would be wrong
                keep, faces = simplify_mesh(surface.xyz, surface.faces, 4)
                xyz, rgb = surface.xyz[keep], surface.rgb[keep]
        product.ObjectPlacement = _placement(f, self.storey, np.eye(4))
        points = f.createIfcCartesianPointList3D(np.round(xyz, 5).tolist())
        mesh = f.createIfcTriangulatedFaceSet(points, None, False, (faces + 1).tolist(), None)
        face_rgb = rgb[faces].mean(axis=1) / 255
        palette, index = np.unique(np.round(face_rgb * 31) / 31, axis=0, return_inverse=True)
        f.createIfcIndexedColourMap(mesh, None, f.createIfcColourRgbList(palette.tolist()),
                                    (index.ravel() + 1).tolist())
        self._style(mesh, surface.label)
        self._assign(product, [f.createIfcShapeRepresentation(self.body, "Body", "Tessellation", [mesh])])
        return len(faces)
