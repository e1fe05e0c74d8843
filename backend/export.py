"""``mapreview export``: a version's fused map as GLB or PLY, with a JSON sidecar.

- **GLB** (trimesh): glTF's axes (Y up, metres; the map's world (x, y, z) Z up becomes
  (x, z, -y)), one node per label (``floor``, ``wall``, ``obstacle``, ``other``) so BIM tools can
  toggle them, vertex colours, and the site, version, export time, scale source in the scene's
  ``extras``.
- **PLY**: ``OUT`` is the mesh and ``OUT`` with ``.points.ply`` the point cloud, both in the
  map's own frame (Z up, metres) with ``label`` and ``confidence`` per vertex (:mod:`backend.plyio`).
- **LAS / LAZ** (:mod:`backend.las_export`): the point cloud, its labels as ASPRS classes, the
  confidence as an extra dimension, in the map's own frame; ``max_points`` decimates it.
- **E57** (:mod:`backend.e57_export`): the point cloud, one scan per label, and every posed frame
  as a pinhole image with its pose; ``max_points`` decimates the cloud.
- **IFC 4** (:mod:`backend.ifc_export`): the floor slabs, walls and objects of the map
  (:mod:`reconstruction.elements`) with property sets, in metres (an unscaled map is refused);
  ``max_faces`` bounds the objects' triangles (:data:`backend.ifc_export.DEFAULT_IFC_FACES`
  unless given).
- **Sidecar** ``OUT.json`` (``map.glb.json``: one per export, never shared): the coordinate
  convention, units and the alignment's warnings, the label ids, the frames (image,
  intrinsics, camera-to-world pose in the exported frame) and the files written.

Existing files are never replaced unless ``overwrite``; with ``root`` (the viewer's export
folder) any path outside it is refused.
"""

from __future__ import annotations

import json
from collections.abc import Callable
from dataclasses import replace
from datetime import UTC, datetime
from importlib import metadata
from pathlib import Path

import numpy as np

from backend.artifacts import checked
from backend.e57_export import CAMERA_AXES, PinholeImage, write_e57
from backend.errors import MapreviewError
from backend.ifc_export import DEFAULT_IFC_FACES, IfcIds, element_guid, write_ifc
from backend.las_export import CLASS_NAMES, write_las
from backend.lod import decimate, simplify_mesh
from backend.plyio import PlyMap, read_ply, write_ply
from backend.workspace import Workspace
from perception.labels import LABEL_COLORS, Label
from reconstruction.align import Alignment
from reconstruction.elements import ElementConfig, face_labels, map_elements
from reconstruction.fusion import MAP_LABELS
from reconstruction.sfm import camera_matrix

FORMATS = ("glb", "ply", "las", "laz", "e57", "ifc")
#: Z-up map frame -> glTF's Y-up frame (a rotation of -90 degrees about x).
GLTF_FROM_MAP = np.array([[1.0, 0, 0], [0, 0, 1.0], [0, -1.0, 0]])


def _targets(out: Path, fmt: str) -> list[Path]:
    files = [out, out.with_name(out.name + ".json")]  # one per format: map.glb.json, map.ply.json
    if fmt == "ply":
        files.insert(1, out.with_name(out.stem + ".points.ply"))
    return files


def parse_labels(text: str | None) -> set[Label] | None:
    """``floor,wall`` -> {Label.FLOOR, Label.WALL}; None for all labels."""
    if not text:
        return None
    names = {lab.name.lower(): lab for lab in MAP_LABELS}
    out = set()
    for part in text.split(","):
        if part.strip().lower() not in names:
            raise MapreviewError(f"unknown label {part.strip()!r}; the map's labels are {', '.join(names)}")
        out.add(names[part.strip().lower()])
    return out


def export_map(workspace: Workspace, site: str, version: str, fmt: str, out: Path, *, overwrite: bool = False,
               labels: set[Label] | None = None, root: Path | None = None, max_faces: int | None = None,
               max_points: int | None = None, progress: Callable[[str, float], None] | None = None) -> list[Path]:
    """Write the map of site/version to ``out`` (and its companions); returns the files written.

    ``max_faces``: simplify the mesh to at most that many faces (vertex clustering,
    :func:`simplified`) for tools that cannot take the full one; ``max_points``: decimate the
    point cloud of a LAS / LAZ / E57 export to at most that many points (one per voxel); else the
    point cloud is kept whole. ``progress(step, fraction)`` hears of each step (fraction 0..1 of
    the export).

    Raises:
        MapreviewError: unknown format, no fused map, a file that exists (without ``overwrite``),
            a folder that does not, a path outside ``root``.
    """
    if fmt not in FORMATS:
        raise MapreviewError(f"unknown export format {fmt!r}; choose one of {', '.join(FORMATS)}")
    if max_faces is not None and max_faces < 100:
        raise MapreviewError(f"--max-faces {max_faces}: a map needs at least 100 faces")
    if max_points is not None and max_points < 1:
        raise MapreviewError(f"--max-points {max_points}: at least one point")
    out = Path(out)
    if out.suffix.lower() != f".{fmt}":
        out = out.with_name(out.name + f".{fmt}")
    if root is not None:
        base = Path(root).resolve()
        if not out.resolve().is_relative_to(base):
            raise MapreviewError(f"{out}: exports go inside {base}")
    if not out.parent.is_dir():
        raise MapreviewError(f"{out.parent}: no such folder (create it first)")
    targets = _targets(out, fmt)
    existing = [str(p) for p in targets if p.exists()]
    if existing and not overwrite:
        raise MapreviewError(f"{', '.join(existing)}: already exists (use --force to replace)")
    store = workspace.store()
    with store.reader() as con:
        vid = store.require_version(con, site, version)
        row = con.execute("SELECT mesh_path, cloud_path, voxel_m, summary, run_id FROM maps WHERE version_id = ?",
                          [vid]).fetchone()
        if row is None:
            raise MapreviewError(f"{site}/{version} has no fused map; run `mapreview process {site} {version}`")
        rec = con.execute("SELECT alignment FROM reconstructions WHERE version_id = ?", [vid]).fetchone()
        created = con.execute("SELECT created_at FROM versions WHERE version_id = ?", [vid]).fetchone()[0]
        frames = con.execute("SELECT idx, image_path, cam_from_world, camera_model, camera_params, width, height "
                             "FROM frames WHERE version_id = ? AND registered ORDER BY idx", [vid]).fetchall()
    vdir = workspace.version_dir(site, version)

    def map_file(rel: str) -> Path:
        with store.reader() as con:
            return checked(con, int(row[4]), vdir, site, version, rel)[0]

    alignment = Alignment.from_dict(json.loads(rec[0])) if rec else None
    metric = alignment is not None and alignment.metric
    if fmt == "ifc" and not metric:
        raise MapreviewError(f"{site}/{version} is unscaled (SfM units): an IFC model is in metres; process it "
                             f"again with --camera-height M (the camera's height over the floor)")
    tell = progress or (lambda step, fraction: None)
    tell("reading the map", 0.0)
    mesh, full_faces = None, int(json.loads(row[3]).get("faces", 0))
    if fmt in ("glb", "ply", "ifc"):  # the point formats never read the (larger) mesh
        mesh = read_ply(map_file(row[0]))
        full_faces = 0 if mesh.faces is None else len(mesh.faces)
        if max_faces is not None and full_faces > max_faces and fmt != "ifc":
            tell("simplifying the mesh", 0.2)
            mesh = simplified(mesh, max_faces)
    units = "metres" if metric else "SfM units (unscaled)"
    keep = labels or set(MAP_LABELS)
    info = {"site": site, "version": version, "exported_at": datetime.now(UTC).isoformat(timespec="seconds"),
            "generator": f"mapreview {_version()}",
            "units": units,
            "scale_source": alignment.scale_source if alignment else None,
            "scale_uncertainty": alignment.scale_uncertainty if alignment else None,
            "up_source": alignment.up_source if alignment else None,
            "warnings": alignment.warnings() if alignment else [], "voxel_m": row[2],
            "labels": {lab.name.lower(): int(lab) for lab in MAP_LABELS if lab in keep},
            "faces": full_faces if mesh is None or mesh.faces is None else len(mesh.faces), "faces_fused": full_faces}
    tell(f"writing {fmt.upper()}", 0.3)
    if fmt == "ifc":
        info.update(_write_ifc(out, mesh, keep, IfcIds(site, version, int(row[4])), alignment, info, max_faces,
                               lambda step, fraction: tell(step, 0.3 + 0.65 * fraction)))
        frame_from_map = np.eye(3)
        convention = "IFC: Z up, metres, right-handed, floor at z = 0 (the map's own frame; no georeference)"
    elif fmt == "glb":
        _write_glb(out, mesh, keep, info)
        frame_from_map = GLTF_FROM_MAP
        convention = f"glTF: Y up, {units}, right-handed; the map's (x, y, z) with Z up is (x, z, -y) here"
    elif fmt in ("las", "laz", "e57"):
        cloud = read_ply(map_file(row[1]))
        cloud = cloud.subset(np.isin(cloud.labels, [int(k) for k in keep]))
        if max_points is not None and len(cloud.xyz) > max_points:
            cloud = cloud.subset(np.isin(np.arange(len(cloud.xyz)), decimate(cloud.xyz, max_points)))
        info["points"] = len(cloud.xyz)
        if fmt == "e57":
            images = [PinholeImage(f"frame {f[0]}", vdir / f[1], camera_matrix(f[3], f[4]), _world_from_cam(f[2]))
                      for f in frames]
            try:
                info["scans"] = write_e57(out, cloud, images)
            except ValueError as exc:
                out.unlink(missing_ok=True)
                raise MapreviewError(str(exc)) from None
            info["images"] = len(images)
            info["e57"] = {"scans": "one per map label, named by it", "confidence": "not carried (see LAS or PLY)",
                           "images": f"pinhole, JPEG; {CAMERA_AXES}; the lens's distortion is in 'frames' below"}
        else:
            write_las(out, cloud, f"mapreview {site}/{version}", created.date(), f"mapreview {_version()}")
            info["classification"] = {str(code): CLASS_NAMES[code] for code in sorted(CLASS_NAMES)}
            info["extra_dimensions"] = {"confidence": "float32, the label's confidence 0..1"}
        frame_from_map = np.eye(3)
        convention = f"Z up, {units}, right-handed, floor at z = 0 (the map's own frame; no CRS)"
    else:
        vertex_keep = np.isin(mesh.labels, [int(k) for k in keep])
        sub = mesh.subset(vertex_keep)
        comments = [f"mapreview map {site}/{version}", f"frame: Z up, {units}, floor at z = 0"]
        write_ply(out, sub.xyz, sub.rgb, sub.normals, sub.labels, sub.confidence, sub.faces, comments)
        cloud = read_ply(map_file(row[1]))
        sub = cloud.subset(np.isin(cloud.labels, [int(k) for k in keep]))
        write_ply(targets[1], sub.xyz, sub.rgb, sub.normals, sub.labels, sub.confidence, None, comments)
        frame_from_map = np.eye(3)
        convention = f"Z up, {units}, right-handed, floor at z = 0 (the map's own frame)"
    info["coordinate_frame"] = convention
    info["frames"] = [_frame_entry(f, frame_from_map) for f in frames]
    info["files"] = [p.name for p in targets]
    targets[-1].write_text(json.dumps(info, indent=1))
    tell("done", 1.0)
    return targets


def _write_ifc(out: Path, mesh: PlyMap, keep: set[Label], ids: IfcIds, alignment: Alignment, info: dict,
               max_faces: int | None, progress: Callable[[str, float], None]) -> dict:
    """The map's elements (those of the labels kept) as IFC; returns the sidecar's IFC entries."""
    cfg = ElementConfig()
    found = map_elements(mesh, cfg)
    elements = replace(found, slabs=found.slabs if Label.FLOOR in keep else [],
                       walls=found.walls if Label.WALL in keep else [],
                       obstacles=found.obstacles if Label.OBSTACLE in keep else [],
                       other=found.other if Label.OTHER in keep else [])
    if not elements.all():
        raise MapreviewError(f"{out}: the map has no elements of the labels asked for ({', '.join(info['labels'])})")
    site_properties = {"Site": ids.site, "Version": ids.version, "MapRun": ids.map_run, "Units": info["units"],
                       "ScaleSource": str(alignment.scale_source), "UpSource": str(alignment.up_source),
                       "Warnings": "; ".join(info["warnings"]) or "none", "Generator": info["generator"],
                       "ExportedAt": info["exported_at"]}
    written = write_ifc(out, elements, ids, site_properties, max_faces or DEFAULT_IFC_FACES, progress)
    return {"ifc": written | {
        "nominal": {"slab_thickness_m": cfg.slab_thickness_m, "wall_thickness_m": cfg.wall_thickness_m,
                    "wall_height": "as seen (a low camera rarely sees a wall's top)"},
        "wall_vertices_on_no_wall": found.wall_vertices_unplaced,
        "obstacle_triangles_in_no_element": found.obstacle_faces_dropped,
        "guids": {e.key: element_guid(ids, e.key) for e in elements.all()}}}


def _world_from_cam(pose: list[float], frame_from_map: np.ndarray = np.eye(3)) -> np.ndarray:
    """(4, 4) camera to export frame of a stored cam_from_world (12 floats, the map's frame)."""
    T = np.asarray(pose, float).reshape(3, 4)
    world_from_cam = np.eye(4)
    world_from_cam[:3, :3] = frame_from_map @ T[:, :3].T
    world_from_cam[:3, 3] = frame_from_map @ (-T[:, :3].T @ T[:, 3])
    return world_from_cam


def _frame_entry(row: tuple, frame_from_map: np.ndarray) -> dict:
    idx, image, pose, model, params, w, h = row
    world_from_cam = _world_from_cam(pose, frame_from_map)
    return {"idx": idx, "image": image, "width": w, "height": h, "K": camera_matrix(model, params).tolist(),
            "camera_model": model, "camera_params": list(params),  # COLMAP's, with the lens's distortion
            "world_from_cam": world_from_cam.tolist(), "camera_axes": "OpenCV (x right, y down, z forward)"}


def simplified(mesh: PlyMap, max_faces: int) -> PlyMap:
    """The mesh vertex-clustered (:func:`backend.lod.simplify_mesh`) to at most ``max_faces``
    faces (aiming at 90-100 % of it, a few tries): each kept vertex is one of the originals, with
    its colour, normal, label and confidence."""
    best = None
    budget = max(max_faces // 2, 3)  # a surface mesh has about twice as many faces as vertices
    for _ in range(6):
        keep, faces = simplify_mesh(mesh.xyz, mesh.faces, budget)
        if len(faces) <= max_faces and (best is None or len(faces) > len(best[1])):
            best = keep, faces
        if max_faces * 0.9 <= len(faces) <= max_faces:
            break
        budget = max(int(budget * 0.97 * max_faces / max(len(faces), 1)), 3)
    if best is None:
        raise MapreviewError(f"could not simplify the map to {max_faces} faces (still {len(faces)})")
    keep, faces = best
    return PlyMap(mesh.xyz[keep], mesh.rgb[keep], mesh.normals[keep], mesh.labels[keep], mesh.confidence[keep], faces)


def matte_mesh(xyz: np.ndarray, faces: np.ndarray, normals: np.ndarray, rgb: np.ndarray):
    """A vertex-coloured trimesh with a matte, non-metallic, double-sided glTF material.

    ``xyz`` / ``normals`` (N, 3) in the frame the caller wants, ``faces`` (F, 3) vertex indices,
    ``rgb`` (N, 3) uint8 sRGB, written linear as glTF's ``COLOR_0`` asks (else readers show the
    colours washed out). Without a material, glTF readers (three.js, BIM tools) use the format's
    default, fully metallic, which shows a scanned map black under plain lights; double-sided so a
    wall seen from behind (a map looked at from outside) is still drawn.
    """
    import trimesh
    from trimesh.visual.material import PBRMaterial

    visual = trimesh.visual.TextureVisuals(material=PBRMaterial(
        baseColorFactor=[255, 255, 255, 255], metallicFactor=0.0, roughnessFactor=1.0, doubleSided=True))
    c = np.asarray(rgb, np.float32) / 255
    linear = np.where(c <= 0.04045, c / 12.92, ((c + 0.055) / 1.055) ** 2.4)
    visual.vertex_attributes["color"] = np.c_[np.round(linear * 255).astype(np.uint8), np.full(len(c), 255, np.uint8)]
    return trimesh.Trimesh(xyz, faces, vertex_normals=normals, visual=visual, process=False)


def _write_glb(out: Path, mesh: PlyMap, keep: set[Label], info: dict) -> None:
    import trimesh

    if mesh.faces is None or not len(mesh.faces):
        raise MapreviewError(f"{out}: the map has no faces to export")
    face_label = face_labels(mesh)  # its vertices' majority label
    scene = trimesh.Scene()
    xyz = mesh.xyz @ GLTF_FROM_MAP.T
    normals = mesh.normals @ GLTF_FROM_MAP.T
    for label in MAP_LABELS:
        if label not in keep:
            continue
        faces = mesh.faces[face_label == label]
        if not len(faces):
            continue
        used, inverse = np.unique(faces, return_inverse=True)
        part = matte_mesh(xyz[used], inverse.reshape(-1, 3), normals[used], mesh.rgb[used])
        name = label.name.lower()
        part.metadata = {"label": name, "label_id": int(label), "label_color": list(LABEL_COLORS[label]),
                         "mean_confidence": float(mesh.confidence[used].mean())}
        scene.add_geometry(part, node_name=name, geom_name=name)
    if not scene.geometry:
        raise MapreviewError(f"{out}: no faces carry the labels asked for ({', '.join(info['labels'])})")
    scene.metadata.update({k: v for k, v in info.items() if k != "frames"})
    out.write_bytes(scene.export(file_type="glb"))


def _version() -> str:
    try:
        return metadata.version("mapreview")
    except metadata.PackageNotFoundError:
        return "dev"
