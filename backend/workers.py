"""Running per-frame jobs on both cores: spawned worker processes.

Workers are spawned, not forked: a fork of a process that runs pycolmap or onnxruntime threads
can deadlock (it did, in the test suite). Job functions must be module-level (picklable).
"""

from __future__ import annotations

import multiprocessing
import os
from collections.abc import Callable, Iterator
from concurrent.futures import ProcessPoolExecutor
from typing import Any

import cv2

_SPAWN = multiprocessing.get_context("spawn")


def _single_threaded(init: Callable[..., None] | None, args: tuple) -> None:
    cv2.setNumThreads(1)  # one process per core already
    if init is not None:
        init(*args)


def process_map(fn: Callable[[Any], Any], jobs: list, workers: int = 0,
                progress: Callable[[int, int], None] | None = None,
                initializer: Callable[..., None] | None = None, initargs: tuple = ()) -> Iterator:
    """``fn(job)`` for each job, results in order, in ``workers`` processes (0: one per core,
    at most 2; 1: in this process). ``initializer(*initargs)`` runs once per worker;
    ``progress(done, total)`` is called after each job."""
    workers = workers or min(2, os.cpu_count() or 1)
    if workers <= 1:
        if initializer is not None:
            initializer(*initargs)
        results = map(fn, jobs)
        pool = None
    else:
        pool = ProcessPoolExecutor(workers, mp_context=_SPAWN, initializer=_single_threaded,
                                   initargs=(initializer, initargs))
        results = pool.map(fn, jobs)
    try:
        for i, r in enumerate(results):
            if progress:
                progress(i + 1, len(jobs))
            yield r
    finally:
        if pool is not None:
            pool.shutdown(cancel_futures=True)
