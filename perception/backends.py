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

    #: ``ade20k``: the shipped ADE20K network's classes (:mod:`perception.semantic`) find the
    #: floor (:mod:`perception.semantic_floor`); the partition stays Felzenszwalb's.
    segmentation: Literal["felzenszwalb", "sam-onnx", "ade20k"] = "felzenszwalb"
    #: ``fastdepth``: the shipped FastDepth network (metric, coarse).
    depth: Literal["geometric", "depth-anything-v2", "fastdepth"] = "geometric"
    sam_encoder: str | None = None
    sam_decoder: str | None = None
    depth_model: str = "depth-anything-v2-small"


def load_segmenter(cfg: BackendConfig) -> Segmenter:
    """The segmentation backend ``cfg.segmentation``."""
    if cfg.segmentation in ("felzenszwalb", "ade20k"):
        return FelzenszwalbSegmenter()
    if cfg.segmentation == "sam-onnx":
        if not (cfg.sam_encoder and cfg.sam_decoder):
            raise PerceptionError("segmentation 'sam-onnx' needs an encoder and a decoder ONNX file "
                                  "(--sam-encoder, --sam-decoder; e.g. MobileSAM exported with samexporter)")
        from perception.onnx_backends import SamAutomaticMaskGenerator

        return SamAutomaticMaskGenerator(cfg.sam_encoder, cfg.sam_decoder)
    raise PerceptionError(f"unknown segmentation backend {cfg.segmentation!r} (felzenszwalb, sam-onnx, ade20k)")


def load_semantics(cfg: BackendConfig):
    """The semantic network of ``cfg.segmentation`` (:class:`perception.semantic.Ade20kSegmenter`),
    or None for the backends without classes."""
    if cfg.segmentation != "ade20k":
        return None
    from perception.semantic import Ade20kSegmenter

    return Ade20kSegmenter()


def load_depth(cfg: BackendConfig) -> DepthBackend:
    """The depth backend ``cfg.depth``."""
    if cfg.depth == "geometric":
        return GeometricDepth()
    if cfg.depth == "depth-anything-v2":
        from perception.onnx_backends import DepthAnythingV2

        return DepthAnythingV2(cfg.depth_model)
    if cfg.depth == "fastdepth":
        from perception.semantic import FastDepth

        return FastDepth()
    raise PerceptionError(f"unknown depth backend {cfg.depth!r} (geometric, depth-anything-v2, fastdepth)")
