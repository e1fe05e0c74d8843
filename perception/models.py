"""Model files for the ONNX backends: a path the user gives, or a pinned download into a cache.

No weights ship with mapreview, and none can be fetched on the machines it is built on, so a
missing file is an error that says where to get one. Downloads are checked against the pinned
sha256 where one is pinned; where none is (yet), the digest of what was downloaded is written
beside the file (``NAME.sha256``) so that it can be pinned.
"""

from __future__ import annotations

import hashlib
import os
import shutil
import urllib.request
from dataclasses import dataclass
from pathlib import Path

from perception.image import PerceptionError


@dataclass(frozen=True)
class ModelSpec:
    """A model file known by name."""

    name: str
    filename: str
    url: str
    sha256: str | None  #: None: not pinned yet (see the module doc)
    about: str


#: Known exports with a public download (the exporter's release asset, ~100 MB). SAM-family
#: models have no such ONNX release: export them (e.g. with samexporter) and give the paths.
MODELS: dict[str, ModelSpec] = {m.name: m for m in (
    ModelSpec("depth-anything-v2-small", "depth_anything_v2_vits.onnx",
              "https://github.com/fabio-sim/Depth-Anything-ONNX/releases/download/v2.0.0/depth_anything_v2_vits.onnx",
              None, "Depth Anything V2 ViT-S, input 'image' (1, 3, 518, 518), output 'depth' (relative inverse depth)"),
)}


def cache_dir() -> Path:
    """``$MAPREVIEW_MODELS``, else ``~/.cache/mapreview/models``."""
    return Path(os.environ.get("MAPREVIEW_MODELS", Path.home() / ".cache" / "mapreview" / "models"))


def resolve_model(name_or_path: str | Path, download: bool = False) -> Path:
    """The model file for a path or a known model name (:data:`MODELS`).

    Raises:
        PerceptionError: when the file is not there (and ``download`` is off or fails), naming
            the file, the URL and the setting to use.
    """
    path = Path(name_or_path)
    if path.suffix == ".onnx" or path.exists():
        if not path.is_file():
            raise PerceptionError(f"{path}: model file not found")
        return path
    spec = MODELS.get(str(name_or_path))
    if spec is None:
        raise PerceptionError(f"unknown model {name_or_path!r}: give a path to an .onnx file or one of "
                              f"{', '.join(sorted(MODELS))}")
    target = cache_dir() / spec.filename
    if target.is_file():
        return target
    if not download:
        raise PerceptionError(f"{spec.name} ({spec.about}) is not in the cache: download {spec.url} to {target} "
                              f"(or set MAPREVIEW_MODELS to its folder, or give the file's path)")
    return fetch(spec, target)


def fetch(spec: ModelSpec, target: Path) -> Path:
    """Download ``spec.url`` to ``target`` (via ``target.part``), checking the pinned sha256."""
    target.parent.mkdir(parents=True, exist_ok=True)
    part = target.with_name(target.name + ".part")
    digest = hashlib.sha256()
    try:
        with urllib.request.urlopen(spec.url, timeout=60) as src, part.open("wb") as dst:
            while chunk := src.read(1 << 20):
                digest.update(chunk)
                dst.write(chunk)
    except OSError as exc:
        part.unlink(missing_ok=True)
        raise PerceptionError(f"{spec.name}: download of {spec.url} failed ({exc}); download it by hand to "
                              f"{target}") from None
    got = digest.hexdigest()
    if spec.sha256 is not None and got != spec.sha256:
        part.unlink()
        raise PerceptionError(f"{spec.name}: {spec.url} has sha256 {got}, expected {spec.sha256}; not kept")
    shutil.move(part, target)
    if spec.sha256 is None:
        target.with_name(target.name + ".sha256").write_text(got + "\n")
    return target


def session(path: Path):
    """An onnxruntime CPU session for ``path``, with a clear error for a broken file."""
    import onnxruntime as ort

    try:
        return ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    except Exception as exc:  # onnxruntime raises its own exception types for bad files
        raise PerceptionError(f"{path}: not a usable ONNX model ({str(exc).splitlines()[0]})") from None
