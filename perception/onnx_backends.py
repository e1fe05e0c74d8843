"""ONNX backends for the real foundation models: Depth Anything V2 and a SAM-family automatic
mask generator. Both run on onnxruntime's CPU provider from files the user supplies
(:mod:`perception.models`); their inputs and outputs are looked up by the names the common
exports use.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from perception.depth import Depth, SceneHint
from perception.image import PerceptionError
from perception.models import resolve_model, session
from perception.segmentation import Segments, masks_to_segments

IMAGENET_MEAN = np.array([0.485, 0.456, 0.406], np.float32)
IMAGENET_STD = np.array([0.229, 0.224, 0.225], np.float32)


def _input_size(sess, default: int) -> tuple[int, int]:
    """(H, W) the model's first input expects; ``default`` for dynamic axes."""
    shape = sess.get_inputs()[0].shape
    h, w = shape[-2], shape[-1]
    return (h if isinstance(h, int) else default, w if isinstance(w, int) else default)


class DepthAnythingV2:
    """Depth Anything V2 (relative inverse depth) as a depth backend.

    Pre-processing: RGB resized to the model's input (518 × 518 for the common exports;
    sides a multiple of 14), ImageNet normalisation, NCHW float32. Post-processing: the
    output (any of (1, H, W), (1, 1, H, W), (H, W)) is resized back to the image, its values
    normalised to 0..1 between the 2nd and 98th percentiles (disparity ``d``), and converted to
    relative depth ``1 / (d + shift)`` (larger = farther; ``shift`` bounds the farthest depth
    at ``1 / shift`` times the nearest's reciprocal).
    """

    uses_floor = False

    def __init__(self, model: str | Path = "depth-anything-v2-small", shift: float = 0.05) -> None:
        self.path = resolve_model(model)
        self.sess = session(self.path)
        self.input_name = self.sess.get_inputs()[0].name
        self.size = _input_size(self.sess, 518)
        self.shift = shift

    def inverse_depth(self, rgb: np.ndarray) -> np.ndarray:
        """(H, W) float32 relative inverse depth, the model's raw output resized to the image."""
        h, w = rgb.shape[:2]
        x = cv2.resize(rgb, (self.size[1], self.size[0]), interpolation=cv2.INTER_CUBIC).astype(np.float32) / 255.0
        x = ((x - IMAGENET_MEAN) / IMAGENET_STD).transpose(2, 0, 1)[None]
        out = np.asarray(self.sess.run(None, {self.input_name: x})[0], np.float32)
        out = out.reshape(out.shape[-2:])
        return cv2.resize(out, (w, h), interpolation=cv2.INTER_LINEAR)

    def estimate(self, rgb: np.ndarray, hint: SceneHint) -> Depth:
        disp = self.inverse_depth(rgb)
        lo, hi = np.percentile(disp, [2, 98])
        d = np.clip((disp - lo) / max(float(hi - lo), 1e-6), 0, 1)
        return Depth((1.0 / (d + self.shift)).astype(np.float32), False, "depth-anything-v2")


@dataclass(frozen=True)
class AmgConfig:
    """The usual "segment everything" recipe (SAM's automatic mask generator)."""

    points_per_side: int = 16
    pred_iou_thresh: float = 0.80
    stability_thresh: float = 0.90
    #: Stability: IoU of the mask thresholded at +offset and at -offset (logits).
    stability_offset: float = 1.0
    #: Masks overlapping a better one by more than this IoU are dropped.
    nms_iou: float = 0.7
    min_area: float = 0.0005  #: share of the image


@dataclass
class SamAutomaticMaskGenerator:
    """A SAM-family image encoder + prompt decoder ONNX pair, prompted with a point grid.

    Two export families are recognised by the decoder's inputs:
    - SAM / MobileSAM (``orig_im_size`` among the decoder inputs): the encoder takes the image
      resized so its longer side is 1024, normalised with SAM's pixel mean / std (0..255),
      padded to 1024 × 1024; the decoder returns masks at the original size;
    - SAM2 (``high_res_feats_0`` / ``high_res_feats_1``): the encoder takes the image stretched
      to its input size with ImageNet normalisation; the decoder returns low-resolution masks of
      the stretched image.
    Encoder outputs are passed to the decoder by name (``image_embeddings`` / ``image_embed``).
    """

    encoder: str | Path
    decoder: str | Path
    cfg: AmgConfig = field(default_factory=AmgConfig)

    def __post_init__(self) -> None:
        self.enc = session(resolve_model(self.encoder))
        self.dec = session(resolve_model(self.decoder))
        self.dec_inputs = {i.name: i for i in self.dec.get_inputs()}
        self.sam1 = "orig_im_size" in self.dec_inputs
        if not self.sam1 and "high_res_feats_0" not in self.dec_inputs:
            raise PerceptionError(f"{self.decoder}: decoder inputs {sorted(self.dec_inputs)} are neither SAM's "
                                  f"(orig_im_size) nor SAM2's (high_res_feats_0)")
        self.size = _input_size(self.enc, 1024)

    def _encode(self, rgb: np.ndarray) -> tuple[dict[str, np.ndarray], float, float]:
        h, w = rgb.shape[:2]
        if self.sam1:
            s = self.size[1] / max(h, w)
            nh, nw = int(h * s + 0.5), int(w * s + 0.5)
            x = cv2.resize(rgb, (nw, nh), interpolation=cv2.INTER_LINEAR).astype(np.float32)
            x = (x - [123.675, 116.28, 103.53]) / [58.395, 57.12, 57.375]
            x = np.pad(x, ((0, self.size[0] - nh), (0, self.size[1] - nw), (0, 0)))
            sx = sy = s
        else:
            x = cv2.resize(rgb, (self.size[1], self.size[0]), interpolation=cv2.INTER_LINEAR).astype(np.float32) / 255
            x = (x - IMAGENET_MEAN) / IMAGENET_STD
            sx, sy = self.size[1] / w, self.size[0] / h
        x = x.transpose(2, 0, 1)[None].astype(np.float32)
        names = [o.name for o in self.enc.get_outputs()]
        outs = dict(zip(names, self.enc.run(None, {self.enc.get_inputs()[0].name: x})))
        if "image_embeddings" in self.dec_inputs and "image_embeddings" not in outs:
            outs["image_embeddings"] = outs[names[0]]
        if "image_embed" in self.dec_inputs and "image_embed" not in outs:
            outs["image_embed"] = outs[names[0]]
        return outs, sx, sy

    def masks(self, rgb: np.ndarray) -> list[tuple[np.ndarray, float]]:
        """Masks of the (H, W, 3) uint8 image with their scores, after filtering and NMS."""
        c = self.cfg
        h, w = rgb.shape[:2]
        feats, sx, sy = self._encode(rgb)
        mask_shape = self.dec_inputs["mask_input"].shape
        low = tuple(d if isinstance(d, int) else 256 for d in mask_shape[-2:])
        fixed = {k: v for k, v in feats.items() if k in self.dec_inputs}
        fixed["mask_input"] = np.zeros((1, 1, *low), np.float32)
        fixed["has_mask_input"] = np.zeros(1, np.float32)
        if self.sam1:
            fixed["orig_im_size"] = np.array([h, w], np.float32)
        n = c.points_per_side
        grid = (np.arange(n) + 0.5) / n
        found: list[tuple[np.ndarray, float]] = []
        for gy in grid:
            for gx in grid:
                pt = np.array([[[gx * w * sx, gy * h * sy], [0.0, 0.0]]], np.float32)
                lab = np.array([[1.0, -1.0]], np.float32)
                out = self.dec.run(None, {**fixed, "point_coords": pt, "point_labels": lab})
                logits, ious = np.asarray(out[0], np.float32)[0], np.asarray(out[1], np.float32).reshape(-1)
                for logit, iou in zip(logits, ious):
                    if iou < c.pred_iou_thresh:
                        continue
                    if logit.shape != (h, w):
                        logit = cv2.resize(logit, (w, h), interpolation=cv2.INTER_LINEAR)
                    hi, lo = logit > c.stability_offset, logit > -c.stability_offset
                    stability = hi.sum() / max(lo.sum(), 1)
                    m = logit > 0
                    if stability >= c.stability_thresh and m.sum() >= c.min_area * h * w:
                        found.append((m, float(iou) * float(stability)))
        return _mask_nms(found, c.nms_iou)

    def segment(self, rgb: np.ndarray) -> Segments:
        return masks_to_segments([m for m, _ in self.masks(rgb)], rgb.shape[:2])


def _mask_nms(masks: list[tuple[np.ndarray, float]], iou: float) -> list[tuple[np.ndarray, float]]:
    """Greedy non-maximum suppression by mask IoU, best score first."""
    kept: list[tuple[np.ndarray, float]] = []
    for m, s in sorted(masks, key=lambda x: -x[1]):
        area = m.sum()
        if all((m & k).sum() / max(area + k.sum() - (m & k).sum(), 1) <= iou for k, _ in kept):
            kept.append((m, s))
    return kept
