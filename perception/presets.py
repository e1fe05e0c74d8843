"""Perception presets by name: ``--preset paper|classical|learned`` on ``process``, ``eval`` and
``train-obstacles``; the name is stored with each run (:attr:`PerceptionConfig.preset`).

- ``classical`` (the default): no weights; the floor grown from the bottom ROI by segments,
  colour, depth and a per-image colour likelihood (:mod:`perception.floor`), edge and geometric
  vanishing points, the three obstacle modules with the paper's boundaries.
- ``paper``: the paper's rules where ours differ and the backends allow them: when the edge VP
  lies outside the pyramid the depth VP is kept (section 3.4; ``classical`` keeps the edge VP
  with the geometric depth, whose far point only follows the floor's reach). The floor, the
  depth (the paper's Depth Anything V2 cannot be had here: the geometric backend stands in) and
  the boundaries are the classical ones, which are the paper's own where it gives them (Eq. 1,
  Eq. 4).
- ``learned``: the shipped networks where they help: the floor from the ADE20K segmenter
  (:mod:`perception.semantic_floor`); depth stays geometric (FastDepth's coarse metres without a
  known camera height gave the obstacle modules nothing better on the demo frames).
"""

from __future__ import annotations

from dataclasses import replace

from perception.backends import BackendConfig
from perception.image import PerceptionError
from perception.pipeline import PerceptionConfig

PRESETS = ("classical", "paper", "learned")


def preset(name: str) -> PerceptionConfig:
    """The perception settings of preset ``name`` (see the module doc)."""
    base = PerceptionConfig()
    if name == "classical":
        return replace(base, preset="classical")
    if name == "paper":
        return replace(base, preset="paper", outside_keeps="depth")
    if name == "learned":
        return replace(base, preset="learned", backends=BackendConfig(segmentation="ade20k"))
    raise PerceptionError(f"unknown preset {name!r}; choose one of {', '.join(PRESETS)}")
