"""Segmentation and depth backends chosen by name; heavy ones are imported only when chosen."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

from perception.depth import DepthBackend, GeometricDepth
from perception.image import PerceptionError
from perception.segmentation import FelzenszwalbSegmenter, Segmenter


@dataclass(frozen=True)
class BackendConfig:
    """Which backends perception uses, and their model files (paths or known model names)."""

    segmentation: Literal["felzenszwalb", "sam-onnx"] = "felzenszwalb"
    depth: Literal["geometric", "depth-anything-v2"] = "geometric"
    sam_encoder: str | None = None
    sam_decoder: str | None = None
    depth_model: str = "depth-anything-v2-small"


def load_segmenter(cfg: BackendConfig) -> Segmenter:
    """The segmentation backend ``cfg.segmentation``."""
    if cfg.segmentation == "felzenszwalb":
        return FelzenszwalbSegmenter()
    if cfg.segmentation == "sam-onnx":
        if not (cfg.sam_encoder and cfg.sam_decoder):
            raise PerceptionError("segmentation 'sam-onnx' needs an encoder and a decoder ONNX file "
                                  "(--sam-encoder, --sam-decoder; e.g. MobileSAM exported with samexporter)")
        from perception.onnx_backends import SamAutomaticMaskGenerator

        return SamAutomaticMaskGenerator(cfg.sam_encoder, cfg.sam_decoder)
    raise PerceptionError(f"unknown segmentation backend {cfg.segmentation!r} (felzenszwalb, sam-onnx)")


def load_depth(cfg: BackendConfig) -> DepthBackend:
    """The depth backend ``cfg.depth``."""
    if cfg.depth == "geometric":
        return GeometricDepth()
    if cfg.depth == "depth-anything-v2":
        from perception.onnx_backends import DepthAnythingV2

        return DepthAnythingV2(cfg.depth_model)
    raise PerceptionError(f"unknown depth backend {cfg.depth!r} (geometric, depth-anything-v2)")
