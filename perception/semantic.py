"""Learned per-pixel semantics and depth from the two models shipped with mapreview.

- **ADE20K segmenter** (:class:`Ade20kSegmenter`): DeepLabV3 with a MobileNetV2 backbone,
  trained on ADE20K (TensorFlow DeepLab model zoo, Apache-2.0; int8, as MLPerf Mobile ships it).
  512 x 512 RGB in, 32 classes' logits at 128 x 128 out (:data:`ADE20K_CLASSES`). Its class
  probabilities (a softmax of the logits, resized bilinearly to the image) are evidence, not
  only its argmax: the floor's probability weighs in with the floor module's own
  (:mod:`perception.floor`).
- **FastDepth** (:class:`FastDepth`): a MobileNet encoder-decoder trained on NYU Depth v2 (MIT),
  224 x 224 RGB in, metric depth out (one byte a pixel, 0.0717 m a step): coarse, a prior for a
  single image.

Both run with onnxruntime on the CPU from files inside the package (:data:`SHIPPED`), their
licences beside them, checked against the pinned sha256 on first use.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass
from functools import cache
from pathlib import Path

import cv2
import numpy as np

from perception.depth import Depth, SceneHint
from perception.image import PerceptionError

WEIGHTS = Path(__file__).resolve().parent / "weights"

#: ADE20K's classes as this model numbers them (MLPerf Mobile's 31 and "other").
ADE20K_CLASSES = ("other", "wall", "building", "sky", "floor", "tree", "ceiling", "road", "bed", "windowpane",
                  "grass", "cabinet", "sidewalk", "person", "earth", "door", "table", "mountain", "plant",
                  "curtain", "chair", "car", "water", "painting", "sofa", "shelf", "house", "sea", "mirror", "rug",
                  "field", "armchair")
#: What a robot drives on: the floor and what lies flat on it.
FLOOR_CLASSES = ("floor", "rug", "road", "sidewalk", "earth", "field")


@dataclass(frozen=True)
class ShippedModel:
    """A model file inside the package, with its licence and pinned digest."""

    name: str
    path: Path
    licence: Path
    sha256: str
    about: str


SHIPPED: dict[str, ShippedModel] = {m.name: m for m in (
    ShippedModel("ade20k", WEIGHTS / "deeplabv3-mnv2-ade20k" / "deeplabv3_mnv2_ade20k_int8.onnx",
                 WEIGHTS / "deeplabv3-mnv2-ade20k" / "LICENSE.md",
                 "01c351c6cd1e2e793d8544a22c002c2927f4fd61706d29f6fcfd25d665e90a8e",
                 "DeepLabV3-MobileNetV2 ADE20K int8 (mlcommons/mobile_models v0_7; Apache-2.0)"),
    ShippedModel("fastdepth", WEIGHTS / "fastdepth-224" / "fastdepth_224_int8.onnx",
                 WEIGHTS / "fastdepth-224" / "LICENSE.MIT.txt",
                 "c636ad1aa5dc6b59ba5c4325a4fbd8eeada9be0e310902707073c689686cbb12",
                 "FastDepth-224 NYU Depth v2 int8 (openmv; MIT)"),
)}


@cache
def shipped_session(name: str):
    """The onnxruntime session of shipped model ``name`` (checked once against its sha256)."""
    from perception.models import session

    spec = SHIPPED[name]
    if not spec.path.is_file():
        raise PerceptionError(f"{spec.path}: the shipped {name} model is missing (a broken install? reinstall "
                              f"mapreview)")
    digest = hashlib.sha256(spec.path.read_bytes()).hexdigest()
    if digest != spec.sha256:
        raise PerceptionError(f"{spec.path}: sha256 {digest}, expected {spec.sha256} (a damaged file; reinstall "
                              f"mapreview)")
    sess = session(spec.path)
    return sess


@dataclass
class Semantics:
    """Class probabilities of one image: ``prob`` (h, w, C) float32 at the model's output size
    (128 x 128, the image's aspect squeezed); :meth:`share` resizes to any image size."""

    prob: np.ndarray

    def share(self, classes: tuple[str, ...], shape: tuple[int, int]) -> np.ndarray:
        """(H, W) float32 0..1: the probability of any of ``classes``, resized to ``shape``."""
        idx = [ADE20K_CLASSES.index(c) for c in classes]
        p = self.prob[..., idx].sum(axis=2)
        return cv2.resize(p, (shape[1], shape[0]), interpolation=cv2.INTER_LINEAR).clip(0, 1)

    def argmax(self, shape: tuple[int, int]) -> np.ndarray:
        """(H, W) int: the most likely class per pixel, at ``shape`` (from probabilities resized
        bilinearly, as the model's own argmax is)."""
        up = cv2.resize(self.prob, (shape[1], shape[0]), interpolation=cv2.INTER_LINEAR)
        return up.argmax(axis=2)


class Ade20kSegmenter:
    """The shipped ADE20K DeepLabV3 (see the module doc)."""

    size = 512

    def __init__(self) -> None:
        self.session = shipped_session("ade20k")
        self.input = self.session.get_inputs()[0].name

    def semantics(self, rgb: np.ndarray, flip: bool = False) -> Semantics:
        """Class probabilities of the (H, W, 3) uint8 RGB image; ``flip``: the mean of the
        image's and its mirror image's (twice the time, steadier)."""
        x = cv2.resize(rgb, (self.size, self.size), interpolation=cv2.INTER_AREA)
        batch = [x, x[:, ::-1]] if flip else [x]
        probs = []
        for i, img in enumerate(batch):
            logits = self.session.run(["logits"], {self.input: np.ascontiguousarray(img[None], np.uint8)})[0][0]
            z = logits - logits.max(axis=0, keepdims=True)
            e = np.exp(z)
            p = (e / e.sum(axis=0, keepdims=True)).transpose(1, 2, 0)  # (h, w, C)
            probs.append(p[:, ::-1] if i else p)
        return Semantics(np.ascontiguousarray(np.mean(probs, axis=0), np.float32))


class FastDepth:
    """The shipped FastDepth (see the module doc): metric depth, larger = farther."""

    size = 224
    metres_per_step = 0.07169981
    uses_floor = False

    def __init__(self) -> None:
        self.session = shipped_session("fastdepth")
        self.input = self.session.get_inputs()[0].name

    def metres(self, rgb: np.ndarray) -> np.ndarray:
        """(H, W) float32 depth in metres of the (H, W, 3) uint8 RGB image (NaN where the net
        says 0: nothing it can tell)."""
        h, w = rgb.shape[:2]
        x = cv2.resize(rgb, (self.size, self.size), interpolation=cv2.INTER_AREA)[None]
        out = self.session.run(None, {self.input: np.ascontiguousarray(x, np.uint8)})[0][0, :, :, 0]
        d = out.astype(np.float32) * np.float32(self.metres_per_step)
        d[out == 0] = np.nan
        return cv2.resize(d, (w, h), interpolation=cv2.INTER_LINEAR)

    def estimate(self, rgb: np.ndarray, hint: SceneHint) -> Depth:
        return Depth(self.metres(rgb), True, "fastdepth")
