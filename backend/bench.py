"""``mapreview bench``: every stage of the pipeline timed on the demo drive (and on real
sequences), with peak memory, threads, the machine and the package versions.

Each drive is ingested into a bench workspace and processed from scratch (every stage forced),
as ``mapreview process`` runs it; a stage's time is its run's span in the store (``runs``:
started_at to ended_at), and its peak memory the largest resident size of this process and its
worker processes, sampled every ``SAMPLE_S`` while the stage ran. The demo site's second
version is compared with its first, so ``compare`` is timed too.
"""

from __future__ import annotations

import os
import platform
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import asdict, dataclass, field
from datetime import UTC, datetime
from pathlib import Path

import psutil

from backend.ingest import INGEST, IngestConfig
from backend.pipeline import process
from backend.stage import StageContext, package_versions, run_stage
from backend.workers import default_workers
from backend.workspace import Workspace
from reconstruction.sfm import SfmConfig

#: Seconds between memory samples.
SAMPLE_S = 0.2


@dataclass
class StageBench:
    """One stage over a drive's versions: wall-clock seconds, frames, peak memory (MiB)."""

    seconds: float
    frames: int
    peak_rss_mib: float
    seconds_per_frame: float = 0.0

    def __post_init__(self) -> None:
        self.seconds_per_frame = self.seconds / max(self.frames, 1)


@dataclass
class DriveBench:
    """A drive (one or more versions of a site) processed from scratch."""

    site: str
    sources: list[str]  #: each version's frames (a folder or video)
    frames: int  #: over all versions
    stages: dict[str, StageBench]  #: in pipeline order; ``compare`` per frame of the later version
    end_to_end_seconds_per_frame: float = 0.0
    peak_rss_mib: float = 0.0


@dataclass
class BenchResult:
    """What ``mapreview bench --json`` writes: the machine, its threads, and each drive; the
    top-level ``stages`` and ``end_to_end_seconds_per_frame`` are the first drive's (the demo)."""

    machine: dict
    threads: dict
    packages: dict
    drives: list[DriveBench]
    stages: dict[str, StageBench] = field(default_factory=dict)
    end_to_end_seconds_per_frame: float = 0.0

    def to_dict(self) -> dict:
        return asdict(self)


def machine() -> dict:
    """CPU model, cores, memory (GiB), OS."""
    model = platform.processor() or platform.machine()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                model = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    return {"cpu": model, "cores": os.cpu_count(), "cores_usable": len(os.sched_getaffinity(0)),
            "memory_gib": round(psutil.virtual_memory().total / 2**30, 1), "os": platform.platform(),
            "gpu": None}


def threads() -> dict:
    """The parallelism the stages use on this machine."""
    workers = default_workers()
    sfm = "1 (deterministic, seeded)" if SfmConfig().deterministic else "all cores (pycolmap)"
    return {"cores": len(os.sched_getaffinity(0)), "sfm": sfm, "depth_workers": workers,
            "perceive_workers": workers, "worker_threads": 1, "fuse": "open3d's own"}


class _MemorySampler:
    """Samples the resident size of this process and its descendants (MiB) in a thread."""

    def __init__(self) -> None:
        self.samples: list[tuple[float, float]] = []  #: (unix time, MiB)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def _run(self) -> None:
        me = psutil.Process()
        while not self._stop.is_set():
            rss = 0
            for p in [me, *me.children(recursive=True)]:
                try:
                    rss += p.memory_info().rss
                except psutil.Error:  # a worker that just ended
                    pass
            self.samples.append((time.time(), rss / 2**20))
            self._stop.wait(SAMPLE_S)

    def peak(self, start: float, end: float) -> float:
        inside = [m for t, m in self.samples if start - SAMPLE_S <= t <= end + SAMPLE_S]
        return max(inside, default=0.0)

    @contextmanager
    def running(self) -> Iterator[_MemorySampler]:
        self._thread.start()
        try:
            yield self
        finally:
            self._stop.set()
            self._thread.join()


def _unix(ts: datetime) -> float:
    return ts.replace(tzinfo=UTC).timestamp() if ts.tzinfo is None else ts.timestamp()


def bench_drive(ws: Workspace, site: str, versions: list[tuple[str, Path]]) -> DriveBench:
    """Ingest and process each (version, frames source) of ``site`` in ``ws`` from scratch, in
    order (a later version is compared with the one before), and time every stage."""
    stages: dict[str, list[tuple[float, int, float]]] = {}
    store = ws.store()
    total_frames = 0
    with _MemorySampler().running() as mem:
        for version, source in versions:
            t0 = datetime.now(UTC)
            run_stage(StageContext(ws, site, version, "ingest", IngestConfig(source=str(source), fps=0.0), force=True),
                      INGEST)
            process(ws, site, version, force=("pose", "depth", "perceive", "fuse", "compare"))
            with store.reader() as con:
                vid = store.require_version(con, site, version)
                frames = con.execute("SELECT count(*) FROM frames WHERE version_id = ?", [vid]).fetchone()[0]
                runs = con.execute("SELECT stage, started_at, ended_at FROM runs WHERE site = ? AND version = ? "
                                   "AND status = 'done' AND started_at >= ? ORDER BY run_id",
                                   [site, version, t0.replace(tzinfo=None)]).fetchall()
            total_frames += frames
            for name, start, end in runs:
                s, e = _unix(start), _unix(end)
                stages.setdefault(name, []).append((e - s, frames, mem.peak(s, e)))
    out = {name: StageBench(sum(r[0] for r in rows), sum(r[1] for r in rows), max(r[2] for r in rows))
           for name, rows in stages.items()}
    pipeline = [b for name, b in out.items() if name != "compare"]
    return DriveBench(site, [str(s) for _, s in versions], total_frames, out,
                      sum(b.seconds for b in pipeline) / max(total_frames, 1),
                      max((b.peak_rss_mib for b in out.values()), default=0.0))


def format_bench(result: BenchResult) -> str:
    """The figures as tables, a drive each."""
    m = result.machine
    lines = [f"machine: {m['cpu']}, {m['cores_usable']} cores, {m['memory_gib']} GiB; {m['os']}"]
    for d in result.drives:
        lines += ["", f"{d.site}: {d.frames} frames ({', '.join(d.sources)})",
                  f"  {'stage':<10} {'seconds':>9} {'s/frame':>9} {'peak MiB':>9}"]
        for name, b in d.stages.items():
            lines.append(f"  {name:<10} {b.seconds:9.1f} {b.seconds_per_frame:9.3f} {b.peak_rss_mib:9.0f}")
        lines.append(f"  end to end (ingest to fuse): {d.end_to_end_seconds_per_frame:.2f} s/frame, "
                     f"peak {d.peak_rss_mib:.0f} MiB")
    return "\n".join(lines)


def run_bench(ws: Workspace, drives: list[tuple[str, list[tuple[str, Path]]]]) -> BenchResult:
    """Bench each (site, [(version, source), ...]) in ``ws``."""
    benched = [bench_drive(ws, site, versions) for site, versions in drives]
    first = benched[0] if benched else None
    return BenchResult(machine(), threads(), package_versions(), benched,
                       first.stages if first else {}, first.end_to_end_seconds_per_frame if first else 0.0)

