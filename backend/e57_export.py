"""The map as E57 (pye57 over libE57), the exchange format of terrestrial and mobile scanners:
the labelled point cloud and every posed frame as a pinhole image, as mobile-mapping exports
carry them.

- **data3D**: one scan per map label (named ``floor``, ``wall``, ``obstacle``, ``other``): E57
  has no per-point class field, and pye57 writes no extension fields, so the label is the scan a
  point is in. Cartesian x, y, z in the map's own frame (Z up, floor at z = 0, metres when the
  map is metric) and 8-bit colour; no intensity. The confidence is not carried (LAS / PLY carry
  it); the sidecar says so.
- **images2D**: one pinhole image per registered frame: its JPEG, size, focal length (pixels
  of :data:`PIXEL_SIZE_M` metres), principal point, and its pose (camera to map, a quaternion
  and a translation) with the camera's axes as OpenCV's (x right, y down, z forward), as each
  image's description says.
"""

from __future__ import annotations

import uuid
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from backend.plyio import PlyMap
from perception.labels import Label
from reconstruction.fusion import MAP_LABELS

#: The nominal pixel size (m) the focal length is given in (E57 states it in metres).
PIXEL_SIZE_M = 1e-5
CAMERA_AXES = "pose: camera to map; camera axes as OpenCV's (x right, y down, z forward)"


@dataclass(frozen=True)
class PinholeImage:
    """A posed frame for images2D."""

    name: str
    image: Path  #: the frame's image file (JPEG kept as it is, others encoded as JPEG)
    K: np.ndarray  #: (3, 3) pixels, for the image's own size
    world_from_cam: np.ndarray  #: (4, 4) camera to map, OpenCV camera axes


def _jpeg(path: Path) -> tuple[bytes, int, int]:
    """The image as JPEG bytes, and its width and height."""
    data = path.read_bytes()
    img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
    if img is None:
        raise ValueError(f"{path}: not a readable image")
    if path.suffix.lower() not in (".jpg", ".jpeg"):
        data = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, 92])[1].tobytes()
    return data, img.shape[1], img.shape[0]


def _pose(imf, libe57, T: np.ndarray):
    from scipy.spatial.transform import Rotation

    x, y, z, w = Rotation.from_matrix(T[:3, :3]).as_quat()
    pose = libe57.StructureNode(imf)
    rotation = libe57.StructureNode(imf)
    for name, v in zip("wxyz", (w, x, y, z)):
        rotation.set(name, libe57.FloatNode(imf, float(v)))
    translation = libe57.StructureNode(imf)
    for name, v in zip("xyz", T[:3, 3]):
        translation.set(name, libe57.FloatNode(imf, float(v)))
    pose.set("rotation", rotation)
    pose.set("translation", translation)
    return pose


def write_e57(out: Path, cloud: PlyMap, images: list[PinholeImage]) -> dict[str, int]:
    """Write ``cloud`` (one scan per label) and ``images`` to ``out``; returns points per scan."""
    import pye57
    from pye57 import libe57

    counts = {}
    e57 = pye57.E57(str(out), mode="w")
    try:
        for label in MAP_LABELS:
            sel = cloud.labels == int(label)
            if not sel.any():
                continue
            xyz = cloud.xyz[sel].astype(np.float64)
            rgb = cloud.rgb[sel]
            e57.write_scan_raw({"cartesianX": xyz[:, 0], "cartesianY": xyz[:, 1], "cartesianZ": xyz[:, 2],
                                "cartesianInvalidState": np.zeros(len(xyz), np.int8),
                                "colorRed": rgb[:, 0], "colorGreen": rgb[:, 1], "colorBlue": rgb[:, 2]},
                               name=Label(label).name.lower())
            counts[Label(label).name.lower()] = int(sel.sum())
        imf = e57.image_file
        vector = e57.root["images2D"]  # pye57's header made it, empty
        for im in images:
            jpeg, w, h = _jpeg(im.image)
            node = libe57.StructureNode(imf)
            node.set("guid", libe57.StringNode(imf, f"{{{uuid.uuid4()}}}"))
            node.set("name", libe57.StringNode(imf, im.name))
            node.set("description", libe57.StringNode(imf, CAMERA_AXES))
            node.set("pose", _pose(imf, libe57, im.world_from_cam))
            pinhole = libe57.StructureNode(imf)
            node.set("pinholeRepresentation", pinhole)
            vector.append(node)
            pinhole = libe57.StructureNode(node.get("pinholeRepresentation"))
            blob = libe57.BlobNode(imf, len(jpeg))
            pinhole.set("jpegImage", blob)
            blob.write(np.frombuffer(jpeg, np.uint8).copy(), 0, len(jpeg))
            pinhole.set("imageWidth", libe57.IntegerNode(imf, w))
            pinhole.set("imageHeight", libe57.IntegerNode(imf, h))
            pinhole.set("focalLength", libe57.FloatNode(imf, float(im.K[0, 0]) * PIXEL_SIZE_M))
            pinhole.set("pixelWidth", libe57.FloatNode(imf, PIXEL_SIZE_M))
            pinhole.set("pixelHeight", libe57.FloatNode(imf, PIXEL_SIZE_M * float(im.K[1, 1] / im.K[0, 0])))
            pinhole.set("principalPointX", libe57.FloatNode(imf, float(im.K[0, 2])))
            pinhole.set("principalPointY", libe57.FloatNode(imf, float(im.K[1, 2])))
    finally:
        e57.close()
    return counts
