"""Running per-frame jobs on both cores: spawned worker processes.

Workers are spawned, not forked: a fork of a process that runs pycolmap or onnxruntime threads
can deadlock (it did, in the test suite). Job functions must be module-level (picklable).

Each worker runs one thread of OpenCV and of the BLAS / OpenMP pools (threadpoolctl): two
processes on two cores, each with two BLAS threads spinning for work, made the perceive stage
20 % slower.

Workers die with the process that spawned them (Linux's parent-death signal), killed or not.

A worker's initializer that raises (a model file missing or unreadable) would break the pool
with no message but a worker's traceback; its exception is kept instead and raised by every
job, so the caller gets the error itself, as it would from one process.
"""

from __future__ import annotations

import ctypes
import multiprocessing
import os
import signal
import sys
from collections.abc import Callable, Iterator
from concurrent.futures import ProcessPoolExecutor
from functools import partial
from typing import Any

import cv2
from threadpoolctl import threadpool_limits

_SPAWN = multiprocessing.get_context("spawn")
_PR_SET_PDEATHSIG = 1  #: prctl(2)
_init_error: Exception | None = None  #: what this worker's initializer raised


def _die_with_parent(parent: int) -> None:
    """Linux: the kernel kills this worker when the process that spawned it dies, even by
    SIGKILL (which runs no clean-up): a killed ``process`` leaves no workers computing on."""
    if not sys.platform.startswith("linux"):
        return
    try:
        ctypes.CDLL(None, use_errno=True).prctl(_PR_SET_PDEATHSIG, signal.SIGKILL)
    except (OSError, AttributeError):
        return
    if os.getppid() != parent:  # it died before the request took effect
        os._exit(1)


def _single_threaded(parent: int, init: Callable[..., None] | None, args: tuple) -> None:
    global _init_error
    _die_with_parent(parent)
    cv2.setNumThreads(1)  # one process per core already
    threadpool_limits(1)
    if init is not None:
        try:
            init(*args)
        except Exception as exc:  # noqa: BLE001 -- raised by each job instead (module doc)
            _init_error = exc
        threadpool_limits(1)  # and the pools of what it loaded (scikit-learn's OpenMP, SciPy's BLAS)


def _job(fn: Callable[[Any], Any], job: Any) -> Any:
    if _init_error is not None:
        raise _init_error
    return fn(job)


def default_workers() -> int:
    """Worker processes when none are asked for: one per core, at most 2."""
    return min(2, os.cpu_count() or 1)


def process_map(fn: Callable[[Any], Any], jobs: list, workers: int = 0,
                progress: Callable[[int, int], None] | None = None,
                initializer: Callable[..., None] | None = None, initargs: tuple = ()) -> Iterator:
    """``fn(job)`` for each job, results in order, in ``workers`` processes (0: one per core,
    at most 2; 1: in this process). ``initializer(*initargs)`` runs once per worker;
    ``progress(done, total)`` is called after each job."""
    workers = workers or default_workers()
    if workers <= 1:
        if initializer is not None:
            initializer(*initargs)
        results = map(fn, jobs)
        pool = None
    else:
        pool = ProcessPoolExecutor(workers, mp_context=_SPAWN, initializer=_single_threaded,
                                   initargs=(os.getpid(), initializer, initargs))
        results = pool.map(partial(_job, fn), jobs)
    try:
        for i, r in enumerate(results):
            if progress:
                progress(i + 1, len(jobs))
            yield r
    finally:
        if pool is not None:
            pool.shutdown(cancel_futures=True)
