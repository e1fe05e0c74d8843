"""Running per-frame jobs on both cores (spawned worker processes), or on a Ray cluster.

The executor (:class:`Executor`, chosen once per command by ``--executor``) decides where
:func:`process_map`'s jobs and :func:`run_task`'s whole-drive work run: ``local``, here and in
worker processes; ``ray``, as Ray actors and tasks on a cluster (a local one of this machine's
cores, or one joined by address). Either way the calling process alone opens the store: jobs
read and write files of the workspace (which every Ray node must see at the same path) and
hand their results back. The same jobs give the same results on either executor.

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
import threading
from collections.abc import Callable, Iterator
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass
from functools import partial
from typing import Any, Literal

import cv2
from threadpoolctl import threadpool_limits

from backend.errors import MapreviewError

_SPAWN = multiprocessing.get_context("spawn")
_PR_SET_PDEATHSIG = 1  #: prctl(2)
_init_error: Exception | None = None  #: what this worker's initializer raised


@dataclass(frozen=True)
class Executor:
    """Where per-frame jobs and whole-drive work run (module doc)."""

    kind: Literal["local", "ray"] = "local"
    #: Ray: the cluster to join (``auto``: the one this machine is a node of; ``HOST:6379``: its
    #: head's address); None: start a cluster of this machine alone, for this command.
    address: str | None = None
    #: Ray, a cluster of this machine alone: its CPUs (None: every core).
    cpus: int | None = None


_executor = Executor()
_ray_lock = threading.Lock()


def use_executor(executor: Executor) -> None:
    """Run this process's later jobs on ``executor`` (each command sets it, before any job);
    Ray's cluster is started or joined here, so that a wrong address is told before any work.

    Raises:
        backend.errors.MapreviewError: Ray is not installed, or no cluster answers (the
            executor is then left as it was).
    """
    global _executor
    if executor.kind == "ray":
        _join(executor)
    _executor = executor


def current_executor() -> Executor:
    """The executor jobs run on now."""
    return _executor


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


def _single_threaded(parent: int | None, init: Callable[..., None] | None, args: tuple) -> None:
    global _init_error
    if parent is not None:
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


class _RayWorker:
    """A Ray actor: one worker process, set up as a local worker is, that runs jobs."""

    def __init__(self, init: Callable[..., None] | None, args: tuple) -> None:
        _single_threaded(None, init, args)  # Ray ends its workers with the job that started them

    def ready(self) -> bool:
        """True, once the actor has started (and run its initializer)."""
        return True

    def run(self, fn: Callable[[Any], Any], job: Any) -> Any:
        return _job(fn, job)


def default_workers() -> int:
    """Worker processes when none are asked for: one per core, at most 2."""
    return min(2, os.cpu_count() or 1)


def process_map(fn: Callable[[Any], Any], jobs: list, workers: int = 0,
                progress: Callable[[int, int], None] | None = None,
                initializer: Callable[..., None] | None = None, initargs: tuple = ()) -> Iterator:
    """``fn(job)`` for each job, results in order, in ``workers`` processes (0: one per core,
    at most 2; 1: in this process); on Ray, ``workers`` actors (0: one per CPU of the cluster).
    ``initializer(*initargs)`` runs once per worker; ``progress(done, total)`` is called after
    each job."""
    if _executor.kind == "ray":
        yield from _ray_map(fn, jobs, workers, progress, initializer, initargs)
        return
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


def run_task(fn: Callable[..., Any], *args: Any, cpus: int = 2) -> Any:
    """``fn(*args)`` (a module-level function): here on the local executor, as one Ray task of
    ``cpus`` CPUs (at most a node's) on Ray; whatever it raises is raised here."""
    if _executor.kind != "ray":
        return fn(*args)
    ray = _ray()
    node_cpus = max((int(n["Resources"].get("CPU", 0)) for n in ray.nodes() if n["Alive"]), default=1)
    task = ray.remote(num_cpus=max(1, min(cpus, node_cpus)), max_retries=0)(fn)
    return _ray_get(ray, task.remote(*args))


def _ray_map(fn: Callable[[Any], Any], jobs: list, workers: int, progress: Callable[[int, int], None] | None,
             initializer: Callable[..., None] | None, initargs: tuple) -> Iterator:
    """:func:`process_map` on Ray: ``workers`` actors (0: one per CPU of the cluster) of one CPU.

    A job goes only to an actor that has started: actors the cluster has no CPU for yet (the
    other drive's actors hold them) get none, so two maps at once each finish on the actors
    they got. (Ray's ActorPool hands jobs to every actor at once, and two drives' maps, each
    waiting on a job queued at an actor that could not start, waited on each other for ever.)
    """
    if not jobs:
        return
    ray = _ray()
    n = min(len(jobs), workers or max(1, int(ray.cluster_resources().get("CPU", 1))))
    actor = ray.remote(num_cpus=1, max_restarts=0)(_RayWorker)
    actors = [actor.remote(initializer, initargs) for _ in range(n)]
    starting = {a.ready.remote(): a for a in actors}
    free: list[Any] = []
    running: dict[Any, tuple[Any, int]] = {}  # a job's result ref -> (its actor, its index)
    done: dict[int, Any] = {}
    queued = 0
    try:
        for i in range(len(jobs)):
            while i not in done:
                while free and queued < len(jobs):
                    a = free.pop()
                    running[a.run.remote(fn, jobs[queued])] = (a, queued)
                    queued += 1
                (ref,), _ = ray.wait([*running, *starting], num_returns=1)
                if ref in starting:
                    ray.get(ref)  # an actor that failed to start raises here
                    free.append(starting.pop(ref))
                else:
                    a, j = running.pop(ref)
                    done[j] = ray.get(ref)
                    free.append(a)
            if progress:
                progress(i + 1, len(jobs))
            yield done.pop(i)
    except ray.exceptions.RayError as exc:
        raise _unwrapped(exc) from None
    finally:
        for a in actors:
            ray.kill(a)


def _ray_get(ray: Any, ref: Any) -> Any:
    try:
        return ray.get(ref)
    except ray.exceptions.RayError as exc:
        raise _unwrapped(exc) from None


def _unwrapped(exc: Exception) -> Exception:
    """What a Ray job raised, as it raised it (a MapreviewError stays one), else Ray's own
    reason (a worker that died, a node lost) as a MapreviewError."""
    cause = getattr(exc, "cause", None)
    if isinstance(cause, Exception):
        return cause
    first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
    return MapreviewError(f"Ray: {first}")


def _ray() -> Any:
    """The ray module, joined to the executor's cluster (once per process)."""
    return _join(_executor)


def _join(executor: Executor) -> Any:
    """The ray module, joined to ``executor``'s cluster unless this process already is."""
    try:
        import ray
    except ImportError:
        raise MapreviewError("--executor ray needs Ray: pip install 'ray>=2.40,<3'") from None
    with _ray_lock:  # the drives' threads (backend.pipeline.process_drives) join once
        if not ray.is_initialized():
            env = {k: v for k, v in os.environ.items() if k.startswith("MAPREVIEW_")}
            _reachable(executor.address)
            try:
                ray.init(address=executor.address, num_cpus=executor.cpus if executor.address is None else None,
                         include_dashboard=False, log_to_driver=False, logging_level="ERROR",
                         runtime_env={"env_vars": env} if env else None)
            except (ConnectionError, RuntimeError, ValueError) as exc:
                where = executor.address or "a cluster of this machine"
                raise MapreviewError(f"Ray: cannot start or join {where}: {exc}") from None
    return ray


def _reachable(address: str | None) -> None:
    """A cluster's ``HOST:PORT`` must take a connection within a few seconds (Ray itself keeps
    retrying an address that does not answer for minutes)."""
    import socket

    if address is None or address == "auto" or "://" in address:
        return
    host, _, port = address.rpartition(":")
    try:
        socket.create_connection((host or "127.0.0.1", int(port)), timeout=5).close()
    except (OSError, ValueError) as exc:
        raise MapreviewError(f"Ray: cannot start or join {address}: no cluster answers there "
                             f"({exc.strerror or exc}); a head node's address is HOST:6379") from None
