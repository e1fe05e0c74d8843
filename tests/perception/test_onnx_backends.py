"""The ONNX backends end to end (pre-processing, onnxruntime session, post-processing) with
tiny models that have the real models' signatures; model files and their errors."""

from __future__ import annotations

import hashlib

import numpy as np
import pytest
from synthetic import corridor  # tests/support/synthetic.py
from tiny_onnx import depth_anything, sam_pair

from perception.backends import BackendConfig, load_depth, load_segmenter
from perception.depth import SceneHint
from perception.image import PerceptionError
from perception.models import ModelSpec, fetch, resolve_model
from perception.onnx_backends import AmgConfig, DepthAnythingV2, SamAutomaticMaskGenerator
from perception.pipeline import Perceiver, PerceptionConfig


def test_depth_anything_converts_inverse_depth_to_depth(tmp_path):
    model = depth_anything(tmp_path / "da.onnx")
    rgb = np.zeros((120, 160, 3), np.uint8)
    rgb[:] = np.linspace(20, 230, 120).astype(np.uint8)[:, None, None]  # brighter (nearer) downwards
    d = DepthAnythingV2(model).estimate(rgb, SceneHint())
    assert d.depth.shape == (120, 160) and d.depth.dtype == np.float32 and not d.metric
    col = d.depth[:, 80]
    assert np.all(np.diff(col[5:-5]) <= 1e-4)  # farther upwards
    assert col[2] == pytest.approx(1 / 0.05, rel=0.05) and col[-3] == pytest.approx(1 / 1.05, rel=0.05)


def test_sam_amg_segments_a_two_colour_image(tmp_path):
    enc, dec = sam_pair(tmp_path)
    rgb = np.zeros((256, 256, 3), np.uint8)
    rgb[:, :128] = (200, 90, 90)
    rgb[:, 128:] = (40, 90, 90)
    amg = SamAutomaticMaskGenerator(enc, dec, AmgConfig(points_per_side=4))
    masks = amg.masks(rgb)
    assert len(masks) == 2  # 16 prompts x 3 outputs, reduced by NMS to the two halves
    left = next(m for m, _ in masks if m[10, 10])
    assert left[:, :120].mean() > 0.98 and left[:, 136:].mean() < 0.02
    seg = amg.segment(rgb)
    assert seg.count == 2 and seg.labels[0, 0] != seg.labels[0, 255]


def test_onnx_backends_run_in_the_pipeline(tmp_path):
    enc, dec = sam_pair(tmp_path)
    da = depth_anything(tmp_path / "da.onnx")
    cfg = PerceptionConfig(backends=BackendConfig(segmentation="sam-onnx", depth="depth-anything-v2",
                                                  sam_encoder=str(enc), sam_decoder=str(dec), depth_model=str(da)))
    p = Perceiver(cfg)
    assert not p.depth.uses_floor
    r = p(corridor()[0], SceneHint(focal_px=500))
    assert r.depth.source == "depth-anything-v2" and r.depth_vp is not None
    assert r.floor.mask.any()


def test_missing_and_broken_models_say_what_to_do(tmp_path, monkeypatch):
    monkeypatch.setenv("MAPREVIEW_MODELS", str(tmp_path / "cache"))
    with pytest.raises(PerceptionError, match="depth_anything_v2_vits.onnx") as err:
        resolve_model("depth-anything-v2-small")
    assert "https://github.com/fabio-sim/Depth-Anything-ONNX/releases" in str(err.value)
    with pytest.raises(PerceptionError, match="unknown model 'nope'"):
        resolve_model("nope")
    with pytest.raises(PerceptionError, match="model file not found"):
        resolve_model(tmp_path / "missing.onnx")
    bad = tmp_path / "bad.onnx"
    bad.write_bytes(b"not a model")
    with pytest.raises(PerceptionError, match="not a usable ONNX model"):
        DepthAnythingV2(bad)
    with pytest.raises(PerceptionError, match="needs an encoder and a decoder"):
        load_segmenter(BackendConfig(segmentation="sam-onnx"))
    with pytest.raises(PerceptionError, match="unknown depth backend"):
        load_depth(BackendConfig(depth="magic"))  # type: ignore[arg-type]


def test_fetch_checks_the_pinned_sha256(tmp_path):
    src = tmp_path / "model.onnx"
    src.write_bytes(b"weights")
    digest = hashlib.sha256(b"weights").hexdigest()
    ok = fetch(ModelSpec("m", "m.onnx", src.as_uri(), digest, ""), tmp_path / "cache" / "m.onnx")
    assert ok.read_bytes() == b"weights"
    with pytest.raises(PerceptionError, match="expected 0000"):
        fetch(ModelSpec("m", "m.onnx", src.as_uri(), "0" * 64, ""), tmp_path / "cache" / "m2.onnx")
    assert not (tmp_path / "cache" / "m2.onnx").exists() and not (tmp_path / "cache" / "m2.onnx.part").exists()
    unpinned = fetch(ModelSpec("m", "m.onnx", src.as_uri(), None, ""), tmp_path / "cache" / "m3.onnx")
    assert (unpinned.parent / "m3.onnx.sha256").read_text().strip() == digest
    with pytest.raises(PerceptionError, match="download of"):
        fetch(ModelSpec("m", "m.onnx", (tmp_path / "nothing").as_uri(), None, ""), tmp_path / "cache" / "m4.onnx")
