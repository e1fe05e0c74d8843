"""Perception presets by name (:mod:`perception.presets`) and the CLI options that pick them."""

from __future__ import annotations

import json

import pytest

from backend.cli import _perception_config, build_parser, main
from backend.stage import config_dict
from perception.image import PerceptionError
from perception.pipeline import PerceptionConfig
from perception.presets import PRESETS, preset


def test_each_preset_differs_from_the_classical_default_where_it_says():
    classical, paper, learned = (preset(n) for n in ("classical", "paper", "learned"))
    assert classical == PerceptionConfig()  # the default
    assert paper.outside_keeps == "depth" and classical.outside_keeps is None
    assert learned.backends.segmentation == "ade20k" and classical.backends.segmentation == "felzenszwalb"
    assert [preset(n).preset for n in PRESETS] == list(PRESETS)
    assert config_dict(learned)["preset"] == "learned"  # what a run stores
    with pytest.raises(PerceptionError, match="unknown preset 'fancy'"):
        preset("fancy")


def test_a_backend_named_on_the_command_line_overrides_the_presets():
    def cfg(*extra: str) -> PerceptionConfig:
        return _perception_config(build_parser().parse_args(["eval", "floor", "somewhere", *extra]))

    assert cfg().preset == "classical" and cfg().backends.segmentation == "felzenszwalb"
    assert cfg("--preset", "learned").backends.segmentation == "ade20k"
    mixed = cfg("--preset", "learned", "--segmentation", "felzenszwalb", "--depth", "fastdepth")
    assert (mixed.preset, mixed.backends.segmentation, mixed.backends.depth) == ("learned", "felzenszwalb", "fastdepth")
    assert cfg("--preset", "paper").outside_keeps == "depth"


@pytest.mark.realdata
def test_eval_names_its_preset(shared_data, tmp_path, capsys):
    out = tmp_path / "floor.json"
    assert main(["eval", "floor", str(shared_data / "floorseg"), "--preset", "learned", "--limit", "1",
                 "--json", str(out)]) == 0
    assert capsys.readouterr().out.startswith("preset: learned")
    result = json.loads(out.read_text())
    assert result["preset"] == "learned" and result["images"] == 1 and result["f1"] > 0.9
