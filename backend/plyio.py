"""PLY files of the map: vertices (or points) with colour, normal, ``label`` and ``confidence``,
and optionally faces. Binary little-endian, written and read with plyfile; open3d, CloudCompare,
MeshLab and Blender read them (the extra properties are kept by those that know custom fields).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
from plyfile import PlyData, PlyElement

from backend.errors import MapreviewError

_VERTEX = [("x", "f4"), ("y", "f4"), ("z", "f4"), ("nx", "f4"), ("ny", "f4"), ("nz", "f4"),
           ("red", "u1"), ("green", "u1"), ("blue", "u1"), ("label", "u1"), ("confidence", "f4")]


@dataclass
class PlyMap:
    """A map geometry read from PLY: (N, ...) arrays row-aligned; faces (F, 3) or None."""

    xyz: np.ndarray
    rgb: np.ndarray
    normals: np.ndarray
    labels: np.ndarray
    confidence: np.ndarray
    faces: np.ndarray | None

    def subset(self, keep: np.ndarray) -> PlyMap:
        """The vertices where ``keep`` (N,) bool, with the faces whose three vertices are kept."""
        new = np.cumsum(keep) - 1
        faces = None
        if self.faces is not None:
            faces = new[self.faces[keep[self.faces].all(axis=1)]].astype(np.int32)
        return PlyMap(self.xyz[keep], self.rgb[keep], self.normals[keep], self.labels[keep], self.confidence[keep],
                      faces)


def write_ply(path: Path, xyz: np.ndarray, rgb: np.ndarray, normals: np.ndarray, labels: np.ndarray,
              confidence: np.ndarray, faces: np.ndarray | None = None, comments: list[str] | None = None) -> None:
    """Write vertices (world frame, metres) with their attributes, and faces if given."""
    v = np.empty(len(xyz), dtype=_VERTEX)
    for i, name in enumerate("xyz"):
        v[name] = xyz[:, i]
        v["n" + name] = normals[:, i]
    for i, name in enumerate(("red", "green", "blue")):
        v[name] = rgb[:, i]
    v["label"], v["confidence"] = labels, confidence
    elements = [PlyElement.describe(v, "vertex")]
    if faces is not None:
        f = np.empty(len(faces), dtype=[("vertex_indices", "i4", (3,))])
        f["vertex_indices"] = faces
        elements.append(PlyElement.describe(f, "face"))
    ply = PlyData(elements, text=False, byte_order="<", comments=comments or [])
    with open(path, "wb") as out:
        out.write(ply.header.encode("ascii") + b"\n")
        out.write(v.astype(ply["vertex"].dtype("<"), copy=False).tobytes())
        if faces is not None:
            # plyfile writes list properties one row at a time (40 s for the demo's 3.7 M
            # triangles); each triangle's bytes are its count (uchar 3) and three int32s.
            tri = np.empty(len(faces), dtype=[("n", "u1"), ("i", "<i4", (3,))])
            tri["n"], tri["i"] = 3, faces
            out.write(tri.tobytes())


def read_ply(path: Path) -> PlyMap:
    """Read a PLY written by :func:`write_ply` (a clear error for anything else)."""
    try:
        # Our faces are triangles: telling plyfile so reads them as one (F, 3) array (60x faster).
        ply = PlyData.read(str(path), known_list_len={"face": {"vertex_indices": 3}})
        v = ply["vertex"].data
        cols = {name: v[name] for name, _ in _VERTEX}
        faces = np.array(ply["face"].data["vertex_indices"], np.int32).reshape(-1, 3) if "face" in ply else None
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise MapreviewError(f"{path}: not a mapreview PLY ({exc})") from None
    xyz = np.c_[cols["x"], cols["y"], cols["z"]].astype(np.float32)
    return PlyMap(xyz, np.c_[cols["red"], cols["green"], cols["blue"]].astype(np.uint8),
                  np.c_[cols["nx"], cols["ny"], cols["nz"]].astype(np.float32), cols["label"].astype(np.uint8),
                  cols["confidence"].astype(np.float32), faces)
