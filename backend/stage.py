"""What a pipeline stage is, and how one runs: resumable, recorded as a run, one transaction.

A stage is a :class:`Stage`: a config dataclass (its fields are the stage's settings, resolved
and stored with every run), a ``run`` function that computes and then commits its results
together with its run record in one transaction (:meth:`StageContext.commit`), and an
``is_done`` test that lets ``process`` skip what is stored. A failing stage is recorded as a
failed run with its error; a killed one leaves no trace.
"""

from __future__ import annotations

import json
import platform
import shutil
import sys
import uuid
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import asdict, dataclass, field
from datetime import datetime
from importlib import metadata
from pathlib import Path
from typing import Any

import duckdb
from tqdm import tqdm

from backend.artifacts import manifest, problems, record
from backend.errors import MapreviewError
from backend.progress import progress_bar
from backend.store import Store, utcnow
from backend.workspace import Workspace

_PACKAGES = ("mapreview", "numpy", "opencv-python-headless", "open3d-cpu", "pycolmap", "onnxruntime", "duckdb",
             "trimesh", "viser")


def config_dict(config: Any) -> dict:
    """A stage config as stored (JSON types: tuples become lists), for storing and comparing."""
    return json.loads(json.dumps(asdict(config)))


def package_versions() -> dict[str, str | None]:
    """Python, platform and the versions of the packages results depend on (None if absent)."""
    out: dict[str, str | None] = {"python": sys.version.split()[0], "platform": platform.platform()}
    for name in _PACKAGES:
        try:
            out[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            out[name] = None
    return out


@dataclass
class StageContext:
    """What a running stage may use: where it works, how to report, how to commit."""

    workspace: Workspace
    site: str
    version: str
    stage: str
    config: Any
    force: bool = False
    started_at: datetime = field(default_factory=utcnow)
    #: Messages for the user (skipped files, notes); printed above the progress bar.
    notes: list[str] = field(default_factory=list)

    @property
    def store(self) -> Store:
        return self.workspace.store()

    @property
    def version_dir(self) -> Path:
        return self.workspace.version_dir(self.site, self.version)

    def progress(self, total: int | None, desc: str, unit: str = "frame") -> tqdm:
        """The stage's progress (a bar on a terminal, plain lines in a log: :mod:`backend.progress`)."""
        return progress_bar(total, f"{self.site}/{self.version} {desc}", unit)

    def note(self, message: str) -> None:
        self.notes.append(message)
        tqdm.write(f"note: {message}", file=sys.stderr)

    def commit(self, write: Callable[[duckdb.DuckDBPyConnection, int], None], summary: dict,
               files: Path | None = None) -> int:
        """Record this run as done and call ``write(con, run_id)``, in one transaction, with the
        checksums of the files under ``files`` (the run's folder inside the version's folder).

        Returns:
            The run id.
        """
        made = manifest(self.version_dir, files) if files is not None else []
        with self.store.transaction() as con:
            run_id = self.record(con, "done", summary=summary)
            write(con, run_id)
            record(con, run_id, made)
            return run_id

    def damaged(self) -> list[str]:
        """What is missing or damaged of the files the stage's last successful run made (empty:
        nothing, or no run yet)."""
        with self.store.reader() as con:
            last = self.store.last_run(con, self.site, self.version, self.stage)
            return [] if last is None else problems(con, last["run_id"], self.version_dir)

    def record(self, con: duckdb.DuckDBPyConnection, status: str, *, summary: dict | None = None,
               error: str | None = None) -> int:
        """Insert this run's record (resolved config, package versions, notes); returns its id."""
        return self.store.record_run(
            con, site=self.site, version=self.version, stage=self.stage, status=status,
            config=config_dict(self.config), packages=package_versions(), started_at=self.started_at,
            error=error, summary=(summary or {}) | {"notes": self.notes})


@dataclass(frozen=True)
class Stage:
    name: str
    config_type: type
    #: Computes the stage and commits through ``ctx.commit``; returns the run summary.
    run: Callable[[StageContext], dict]
    #: True when the stored results are current for this config (``process`` skips the stage).
    is_done: Callable[[StageContext], bool]


@contextmanager
def run_folder(parent: Path, prefix: str, *, stale: Callable[[Path], bool] = lambda _: True) -> Iterator[Path]:
    """A new folder ``parent/<prefix><8 hex digits>`` for one run's files, for the ``with`` block
    that fills it and commits the rows pointing into it. When the block fails the folder goes (the
    store still points at the previous run's); when it succeeds, the parent's other entries that
    ``stale`` accepts go (older runs' files, this run's cache)."""
    folder = parent / f"{prefix}{uuid.uuid4().hex[:8]}"
    folder.mkdir(parents=True)
    try:
        yield folder
    except BaseException:
        shutil.rmtree(folder, ignore_errors=True)
        raise
    for old in parent.iterdir():
        if old != folder and stale(old):
            shutil.rmtree(old, ignore_errors=True)


def is_current(ctx: StageContext, upstream: tuple[str, ...]) -> bool:
    """The usual ``is_done``: this stage's last run used this config and is newer than the last
    run of every ``upstream`` stage (whose results it used)."""
    with ctx.store.reader() as con:
        last = ctx.store.last_run(con, ctx.site, ctx.version, ctx.stage)
        before = [ctx.store.last_run(con, ctx.site, ctx.version, s) for s in upstream]
    if last is None or any(b is not None and b["run_id"] > last["run_id"] for b in before):
        return False
    return last["config"] == config_dict(ctx.config)


def run_stage(ctx: StageContext, stage: Stage, announce: bool = False) -> dict | None:
    """Run one stage unless it is done (or forced), saying so on stderr first when ``announce``.
    Returns its summary, None when skipped.

    Raises:
        MapreviewError: the stage failed; the failure (with its error) is recorded first.
    """
    if not ctx.force and stage.is_done(ctx):
        damaged = ctx.damaged()
        if not damaged:
            return None
        more = f" (and {len(damaged) - 1} more)" if len(damaged) > 1 else ""
        ctx.note(f"{damaged[0]}{more}: stage {stage.name} runs again to build its files again")
        ctx.force = True  # the same settings again, replacing what it stored
    if announce:  # a log of a long `process` says where it was
        tqdm.write(f"{ctx.site}/{ctx.version} {stage.name}: running", file=sys.stderr)
    try:
        return stage.run(ctx)
    except (Exception, KeyboardInterrupt) as exc:
        message = "interrupted by the user" if isinstance(exc, KeyboardInterrupt) else str(exc)
        if not isinstance(exc, (MapreviewError, KeyboardInterrupt)):
            message = f"{type(exc).__name__}: {exc}"
        with ctx.store.transaction() as con:
            ctx.record(con, "failed", error=message)
        if isinstance(exc, MapreviewError):
            raise
        raise MapreviewError(f"{ctx.site}/{ctx.version}: stage {stage.name} failed: {message}") from exc
