"""Tiny ONNX models with the real models' input and output names and shapes, built with
``onnx.helper``: Depth Anything V2 (image -> depth) and a SAM encoder / prompt decoder pair
whose masks are "pixels whose colour is like the prompt point's"."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import onnx
from onnx import TensorProto, helper, numpy_helper


def _save(graph, path: Path) -> Path:
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 18)])
    model.ir_version = 8
    onnx.checker.check_model(model)
    onnx.save(model, path)
    return path


def depth_anything(path: Path, size: int = 518) -> Path:
    """input ``image`` (1, 3, S, S) -> output ``depth`` (1, S, S): the mean of the normalised
    channels (brighter = "nearer", as inverse depth)."""
    graph = helper.make_graph(
        [helper.make_node("ReduceMean", ["image", "axes"], ["depth"], keepdims=0)], "tiny_depth_anything",
        [helper.make_tensor_value_info("image", TensorProto.FLOAT, [1, 3, size, size])],
        [helper.make_tensor_value_info("depth", TensorProto.FLOAT, [1, size, size])],
        [numpy_helper.from_array(np.array([1], np.int64), "axes")])
    return _save(graph, path)


def sam_pair(folder: Path) -> tuple[Path, Path]:
    """SAM's encoder (``image`` (1, 3, 1024, 1024) -> ``image_embeddings`` (1, 256, 64, 64)) and
    prompt decoder (image_embeddings, point_coords, point_labels, mask_input, has_mask_input,
    orig_im_size -> masks (1, 3, H, W), iou_predictions (1, 3), low_res_masks (1, 3, 256, 256)).
    Embedding channel c is the 16x16 mean of input channel c % 3; the masks' logits are
    10 · (0.5 − |R(x) − R(prompt)|) in normalised red."""
    w = np.zeros((256, 3, 1, 1), np.float32)
    w[np.arange(256), np.arange(256) % 3] = 1.0
    enc = helper.make_graph(
        [helper.make_node("AveragePool", ["image"], ["pooled"], kernel_shape=[16, 16], strides=[16, 16]),
         helper.make_node("Conv", ["pooled", "w"], ["image_embeddings"])], "tiny_sam_encoder",
        [helper.make_tensor_value_info("image", TensorProto.FLOAT, [1, 3, 1024, 1024])],
        [helper.make_tensor_value_info("image_embeddings", TensorProto.FLOAT, [1, 256, 64, 64])],
        [numpy_helper.from_array(w, "w")])
    c = {name: numpy_helper.from_array(np.asarray(v), name) for name, v in {
        "zero": np.array([0], np.int64), "one": np.array([1], np.int64), "sixteen": np.array(16.0, np.float32),
        "yx": np.array([1, 0], np.int64), "half": np.array(0.5, np.float32), "ten": np.array(10.0, np.float32),
        "batch3": np.array([1, 3], np.int64), "low": np.array([1, 3, 256, 256], np.int64),
        "iou": np.full((1, 3), 0.95, np.float32)}.items()}
    nodes = [
        helper.make_node("Slice", ["image_embeddings", "zero", "one", "one"], ["red4"]),  # (1, 1, 64, 64)
        helper.make_node("Squeeze", ["red4", "one"], ["red"]),  # (1, 64, 64)
        helper.make_node("Slice", ["point_coords", "zero", "one", "one"], ["first"]),  # (1, 1, 2) x, y
        helper.make_node("Div", ["first", "sixteen"], ["cell_f"]),
        helper.make_node("Floor", ["cell_f"], ["cell_floor"]),
        helper.make_node("Cast", ["cell_floor"], ["cell_xy"], to=TensorProto.INT64),
        helper.make_node("Gather", ["cell_xy", "yx"], ["cell_yx"], axis=2),
        helper.make_node("GatherND", ["red", "cell_yx"], ["at_point"], batch_dims=1),  # (1, 1)
        helper.make_node("Unsqueeze", ["at_point", "one"], ["at_point3"]),  # (1, 1, 1)
        helper.make_node("Sub", ["red", "at_point3"], ["diff"]),
        helper.make_node("Abs", ["diff"], ["dist"]),
        helper.make_node("Sub", ["half", "dist"], ["margin"]),
        helper.make_node("Mul", ["margin", "ten"], ["logit"]),
        helper.make_node("Unsqueeze", ["logit", "one"], ["logit4"]),
        helper.make_node("Concat", ["logit4", "logit4", "logit4"], ["logits"], axis=1),  # (1, 3, 64, 64)
        helper.make_node("Cast", ["orig_im_size"], ["hw"], to=TensorProto.INT64),
        helper.make_node("Concat", ["batch3", "hw"], ["sizes"], axis=0),
        helper.make_node("Resize", ["logits", "", "", "sizes"], ["masks"], mode="linear"),
        helper.make_node("Resize", ["logits", "", "", "low"], ["low_res_masks"], mode="linear"),
        helper.make_node("Identity", ["iou"], ["iou_predictions"]),
    ]
    dec = helper.make_graph(
        nodes, "tiny_sam_decoder",
        [helper.make_tensor_value_info("image_embeddings", TensorProto.FLOAT, [1, 256, 64, 64]),
         helper.make_tensor_value_info("point_coords", TensorProto.FLOAT, [1, "num_points", 2]),
         helper.make_tensor_value_info("point_labels", TensorProto.FLOAT, [1, "num_points"]),
         helper.make_tensor_value_info("mask_input", TensorProto.FLOAT, [1, 1, 256, 256]),
         helper.make_tensor_value_info("has_mask_input", TensorProto.FLOAT, [1]),
         helper.make_tensor_value_info("orig_im_size", TensorProto.FLOAT, [2])],
        [helper.make_tensor_value_info("masks", TensorProto.FLOAT, [1, 3, "h", "w"]),
         helper.make_tensor_value_info("iou_predictions", TensorProto.FLOAT, [1, 3]),
         helper.make_tensor_value_info("low_res_masks", TensorProto.FLOAT, [1, 3, 256, 256])],
        list(c.values()))
    return _save(enc, folder / "sam.encoder.onnx"), _save(dec, folder / "sam.decoder.onnx")
