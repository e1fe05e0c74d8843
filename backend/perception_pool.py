"""Perceiving many images on both cores: worker processes with one Perceiver each.

Workers are spawned, not forked: a fork of a process that runs pycolmap or onnxruntime threads
can deadlock (it did, in the test suite). Job functions must be module-level (picklable) and
get the worker's Perceiver from :func:`perceiver`.
"""

from __future__ import annotations

import multiprocessing
import os
from collections.abc import Callable, Iterable, Iterator
from concurrent.futures import ProcessPoolExecutor
from typing import Any

import cv2

from perception.pipeline import PerceptionConfig, Perceiver

_SPAWN = multiprocessing.get_context("spawn")
_perceiver: Perceiver | None = None


def _init(cfg: PerceptionConfig) -> None:
    global _perceiver
    cv2.setNumThreads(1)  # one process per core already
    _perceiver = Perceiver(cfg)


def perceiver() -> Perceiver:
    """This worker's Perceiver (inside a job function)."""
    assert _perceiver is not None, "perceiver() is only available inside a job of perception_map"
    return _perceiver


def perception_map(fn: Callable[[Any], Any], jobs: list, cfg: PerceptionConfig, workers: int = 0,
                   progress: Callable[[int, int], None] | None = None) -> Iterator:
    """``fn(job)`` for each job, in order, in ``workers`` processes (0: one per core, at most 2;
    1: in this process). ``progress(done, total)`` is called after each job."""
    workers = workers or min(2, os.cpu_count() or 1)
    if workers <= 1:
        _init(cfg)
        yield from _report(map(fn, jobs), len(jobs), progress)
        return
    with ProcessPoolExecutor(workers, mp_context=_SPAWN, initializer=_init, initargs=(cfg,)) as pool:
        try:
            yield from _report(pool.map(fn, jobs), len(jobs), progress)
        finally:
            pool.shutdown(cancel_futures=True)


def _report(results: Iterable, total: int, progress: Callable[[int, int], None] | None) -> Iterator:
    for i, r in enumerate(results):
        if progress:
            progress(i + 1, total)
        yield r
