"""The workspace's duckdb store: schema migrations, transactions, and the queries stages share.

DuckDB allows one writing process at a time, and a process that holds the file open excludes
all others. So the store opens a connection only for the length of one transaction and retries
while another mapreview process holds the file; a long job never keeps it open between its
writes. Every stage writes its results and its run record in one transaction: a killed process
leaves the store exactly as it was before that stage.
"""

from __future__ import annotations

import json
import time
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from datetime import UTC, datetime
from pathlib import Path
from typing import TYPE_CHECKING

import duckdb

from backend.errors import MapreviewError
from backend.migrations import LATEST, MIGRATIONS, Migration

if TYPE_CHECKING:
    from reconstruction.align import Alignment


def utcnow() -> datetime:
    """The current time in UTC, naive (as stored in TIMESTAMP columns)."""
    return datetime.now(UTC).replace(tzinfo=None)


class Store:
    """Access to ``maps.duckdb``; cheap to create, holds no connection between transactions."""

    def __init__(self, path: Path, *, lock_timeout_s: float = 30.0, migrations: Sequence[Migration] = MIGRATIONS):
        self.path = Path(path)
        self.lock_timeout_s = lock_timeout_s
        self.migrations = tuple(migrations)
        self._migrated = False

    # -- connections -------------------------------------------------------------------------
    def _connect(self) -> duckdb.DuckDBPyConnection:
        # Always read-write: DuckDB refuses a read-only and a read-write connection to one file
        # in one process at once, and the viewer's threads read and write concurrently.
        deadline = time.monotonic() + self.lock_timeout_s
        delay = 0.05
        while True:
            try:
                return duckdb.connect(str(self.path))
            except duckdb.IOException as exc:
                text = str(exc)
                if "lock" not in text.lower():
                    raise MapreviewError(f"{self.path}: cannot open the store: {text}") from exc
                if time.monotonic() > deadline:
                    holder = text.split("Conflicting lock is held in", 1)[-1].split(". See", 1)[0].strip()
                    raise MapreviewError(
                        f"{self.path}: the store is in use by another process ({holder}) for more than "
                        f"{self.lock_timeout_s:.0f} s; wait for it to finish or stop it") from exc
                time.sleep(delay)
                delay = min(delay * 2, 0.5)
            except duckdb.Error as exc:
                raise MapreviewError(f"{self.path}: not a readable mapreview store: {exc}") from exc

    @contextmanager
    def transaction(self) -> Iterator[duckdb.DuckDBPyConnection]:
        """A read-write connection inside BEGIN ... COMMIT (ROLLBACK on any exception)."""
        self.migrate()
        con = self._connect()
        try:
            con.execute("BEGIN TRANSACTION")
            try:
                yield con
            except BaseException:
                con.execute("ROLLBACK")
                raise
            con.execute("COMMIT")
        finally:
            con.close()

    @contextmanager
    def reader(self) -> Iterator[duckdb.DuckDBPyConnection]:
        """A connection for reading, outside any transaction (a missing store reads as an empty,
        migrated one)."""
        self.migrate()
        con = self._connect()
        try:
            yield con
        finally:
            con.close()

    @contextmanager
    def version_reader(self, site: str, version: str) -> Iterator[tuple[duckdb.DuckDBPyConnection, int]]:
        """A reading connection and the id of site/version (a clear error when it does not exist)."""
        with self.reader() as con:
            yield con, self.require_version(con, site, version)

    # -- schema ------------------------------------------------------------------------------
    def schema_version(self) -> int:
        """The schema version of the file (0 for a new or empty file)."""
        if not self.path.exists():
            return 0
        con = self._connect()
        try:
            return _schema_version(con)
        finally:
            con.close()

    def migrate(self) -> int:
        """Bring the file to the latest schema (each migration in its own transaction).

        Returns:
            The schema version after migrating.
        Raises:
            MapreviewError: the file was written by a newer mapreview.
        """
        if self._migrated:
            return self.migrations[-1].version
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise MapreviewError(f"{self.path.parent.parent}: cannot create the workspace folder "
                                 f"{self.path.parent.name} there ({exc.strerror}); choose another with --workspace") \
                from None
        latest = self.migrations[-1].version
        if self.path.exists() and self.schema_version() == latest:
            self._migrated = True
            return latest
        con = self._connect()
        try:
            con.execute("CREATE TABLE IF NOT EXISTS schema_migrations ("
                        "version INTEGER PRIMARY KEY, description VARCHAR NOT NULL, applied_at TIMESTAMP NOT NULL)")
            current = _schema_version(con)
            if current > latest:
                raise MapreviewError(
                    f"{self.path}: schema version {current} was written by a newer mapreview "
                    f"(this one knows up to {latest}); upgrade mapreview to open it")
            for m in self.migrations:
                if m.version <= current:
                    continue
                con.execute("BEGIN TRANSACTION")
                try:
                    for sql in m.statements:
                        con.execute(sql)
                    con.execute("INSERT INTO schema_migrations VALUES (?, ?, ?)", [m.version, m.description, utcnow()])
                except BaseException as exc:
                    con.execute("ROLLBACK")
                    if isinstance(exc, duckdb.Error):
                        raise MapreviewError(f"{self.path}: migration {m.version} ({m.description}) failed: {exc}; "
                                             f"the store stays at schema version {current}") from exc
                    raise
                con.execute("COMMIT")
                current = m.version
        finally:
            con.close()
        self._migrated = True
        return latest

    # -- sites and versions ------------------------------------------------------------------
    def version_id(self, con: duckdb.DuckDBPyConnection, site: str, version: str) -> int | None:
        """The id of site/version, or None when it does not exist."""
        row = con.execute(
            "SELECT v.version_id FROM versions v JOIN sites s USING (site_id) WHERE s.name = ? AND v.name = ?",
            [site, version]).fetchone()
        return None if row is None else int(row[0])

    def require_version(self, con: duckdb.DuckDBPyConnection, site: str, version: str) -> int:
        """The id of site/version; a clear error naming what exists when it does not."""
        vid = self.version_id(con, site, version)
        if vid is not None:
            return vid
        known = [f"{s}/{v}" for s, v in con.execute(
            "SELECT s.name, v.name FROM versions v JOIN sites s USING (site_id) ORDER BY 1, 2").fetchall()]
        hint = f"known versions: {', '.join(known)}" if known else "the workspace has no versions yet"
        raise MapreviewError(f"no version {site}/{version} in {self.path} ({hint}); "
                             f"create it with `mapreview ingest {site} {version} PATH`")

    def alignment(self, con: duckdb.DuckDBPyConnection, vid: int) -> Alignment | None:
        """Version ``vid``'s alignment (up, scale and their checks); None without a reconstruction."""
        from reconstruction.align import Alignment  # pycolmap and OpenCV: not for every command

        row = con.execute("SELECT alignment FROM reconstructions WHERE version_id = ?", [vid]).fetchone()
        return None if row is None else Alignment.from_dict(json.loads(row[0]))

    def is_metric(self, con: duckdb.DuckDBPyConnection, vid: int) -> bool:
        """Whether version ``vid``'s reconstruction has a metric scale (its alignment names a scale
        source: the camera height, the robot's speed, a factor); False without a reconstruction."""
        a = self.alignment(con, vid)
        return a is not None and a.metric

    def ensure_version(self, con: duckdb.DuckDBPyConnection, site: str, version: str, *, source: str,
                       source_kind: str) -> int:
        """Create site and version when missing (inside the caller's transaction); returns the id."""
        now = utcnow()
        row = con.execute("SELECT site_id FROM sites WHERE name = ?", [site]).fetchone()
        site_id = row[0] if row else con.execute(
            "INSERT INTO sites (name, created_at) VALUES (?, ?) RETURNING site_id", [site, now]).fetchone()[0]
        vid = self.version_id(con, site, version)
        if vid is None:
            vid = con.execute(
                "INSERT INTO versions (site_id, name, created_at, source, source_kind, status) "
                "VALUES (?, ?, ?, ?, ?, 'new') RETURNING version_id",
                [site_id, version, now, source, source_kind]).fetchone()[0]
        else:
            con.execute("UPDATE versions SET source = ?, source_kind = ? WHERE version_id = ?",
                        [source, source_kind, vid])
        return int(vid)

    # -- runs --------------------------------------------------------------------------------
    def record_run(self, con: duckdb.DuckDBPyConnection, *, site: str, version: str, stage: str, status: str,
                   config: dict, packages: dict, started_at: datetime, error: str | None = None,
                   summary: dict | None = None) -> int:
        """Insert a finished run (``done`` or ``failed``) and update the version's status."""
        run_id = con.execute(
            "INSERT INTO runs (site, version, stage, status, config, packages, started_at, ended_at, error, summary) "
            "VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?) RETURNING run_id",
            [site, version, stage, status, json.dumps(config), json.dumps(packages), started_at, utcnow(), error,
             json.dumps(summary) if summary is not None else None]).fetchone()[0]
        vid = self.version_id(con, site, version)
        if vid is not None:
            con.execute("UPDATE versions SET status = ? WHERE version_id = ?",
                        [stage if status == "done" else f"failed: {stage}", vid])
        return int(run_id)

    def last_run(self, con: duckdb.DuckDBPyConnection, site: str, version: str, stage: str,
                 status: str = "done") -> dict | None:
        """The latest run of a stage with the given status, as a dict, or None."""
        cur = con.execute(
            "SELECT * FROM runs WHERE site = ? AND version = ? AND stage = ? AND status = ? "
            "ORDER BY run_id DESC LIMIT 1", [site, version, stage, status])
        row = cur.fetchone()
        if row is None:
            return None
        out = dict(zip([d[0] for d in cur.description], row))
        for key in ("config", "packages", "summary"):
            out[key] = json.loads(out[key]) if out[key] is not None else None
        return out


def _schema_version(con: duckdb.DuckDBPyConnection) -> int:
    exists = con.execute(
        "SELECT count(*) FROM information_schema.tables WHERE table_name = 'schema_migrations'").fetchone()[0]
    if not exists:
        return 0
    return int(con.execute("SELECT coalesce(max(version), 0) FROM schema_migrations").fetchone()[0])


__all__ = ["LATEST", "Store", "utcnow"]
