"""Perceiving many images on both cores: worker processes (:mod:`backend.workers`) with one
Perceiver each. Job functions must be module-level (picklable) and get the worker's Perceiver
from :func:`perceiver`.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
from typing import Any

from backend.workers import process_map
from perception.pipeline import Perceiver, PerceptionConfig

_perceiver: Perceiver | None = None


def _init(cfg: PerceptionConfig) -> None:
    global _perceiver
    _perceiver = Perceiver(cfg)


def perceiver() -> Perceiver:
    """This worker's Perceiver (inside a job function)."""
    assert _perceiver is not None, "perceiver() is only available inside a job of perception_map"
    return _perceiver


def perception_map(fn: Callable[[Any], Any], jobs: list, cfg: PerceptionConfig, workers: int = 0,
                   progress: Callable[[int, int], None] | None = None) -> Iterator:
    """``fn(job)`` for each job, in order, in ``workers`` processes (0: one per core, at most 2;
    1: in this process). ``progress(done, total)`` is called after each job."""
    return process_map(fn, jobs, workers, progress, _init, (cfg,))
