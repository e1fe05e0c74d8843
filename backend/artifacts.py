"""Checksums of the files a stage run made, kept in the store with the run; cache files that a
killed process cannot leave half-written.

Every stage that writes files (frames, depth maps, label images, the map's mesh) records each
file's size and SHA-256 with its run, in the transaction that commits the run. Before a stage's
results are taken as done (:func:`backend.stage.run_stage`) and before a reader uses a file (the
viewer, exports, comparisons), the files are checked: a missing or damaged one makes ``process``
build the stage again, and a reader report it with what to run, never use it.
"""

from __future__ import annotations

import hashlib
import json
import os
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path

import duckdb

from backend.errors import MapreviewError
from backend.workspace import inside

_CHUNK = 1 << 20


@dataclass(frozen=True)
class Artifact:
    """One file of a run: its path relative to the version's folder, its size (bytes) and SHA-256 (hex)."""

    path: str
    size: int
    sha256: str


def sha256(path: Path) -> str:
    """The file's SHA-256 (hex)."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while chunk := f.read(_CHUNK):
            h.update(chunk)
    return h.hexdigest()


def manifest(version_dir: Path, folder: Path) -> list[Artifact]:
    """Every file under ``folder`` (inside ``version_dir``), sorted by path."""
    return [Artifact(p.relative_to(version_dir).as_posix(), p.stat().st_size, sha256(p))
            for p in sorted(folder.rglob("*")) if p.is_file()]


def record(con: duckdb.DuckDBPyConnection, run_id: int, artifacts: list[Artifact]) -> None:
    """Store the run's files (inside the transaction that commits the run)."""
    if not artifacts:
        return
    con.executemany("INSERT INTO artifacts (run_id, path, size, sha256) VALUES (?, ?, ?, ?)",
                    [(run_id, a.path, a.size, a.sha256) for a in artifacts])


def problems(con: duckdb.DuckDBPyConnection, run_id: int, version_dir: Path,
             paths: Iterable[str] | None = None) -> list[str]:
    """What is wrong with the run's recorded files (all, or those of ``paths``): one line per
    missing or damaged file; empty when all are as written (or the run recorded none)."""
    rows = con.execute("SELECT path, size, sha256 FROM artifacts WHERE run_id = ? ORDER BY path", [run_id]).fetchall()
    wanted = None if paths is None else set(paths)
    out = []
    for rel, size, digest in rows:
        if wanted is not None and rel not in wanted:
            continue
        path = inside(version_dir, rel)
        if not path.is_file():
            out.append(f"{path}: missing")
        elif path.stat().st_size != size:
            out.append(f"{path}: damaged ({path.stat().st_size} bytes, {size} when written)")
        elif sha256(path) != digest:
            out.append(f"{path}: damaged (its checksum differs from the one stored when it was written)")
    return out


def checked(con: duckdb.DuckDBPyConnection, run_id: int, version_dir: Path, site: str, version: str,
            *rels: str) -> list[Path]:
    """The paths of ``rels`` (files of run ``run_id`` of site/version) when they are as written.

    Raises:
        MapreviewError: one is missing or damaged; the message names it and how to rebuild it.
    """
    found = problems(con, run_id, version_dir, rels)
    if found:
        raise MapreviewError(f"{found[0]}; `mapreview process {site} {version}` builds it again")
    return [inside(version_dir, rel) for rel in rels]


def write_atomic(path: Path, data: str | bytes) -> None:
    """Write ``path`` so that it holds all of ``data`` or is as before (a process killed while
    writing leaves a ``.tmp`` file, never a half-written ``path``)."""
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_bytes(data.encode() if isinstance(data, str) else data)
    os.replace(tmp, path)


def read_cached(path: Path) -> dict | None:
    """A per-frame cache entry (a JSON object), or None when it is missing or damaged (it is then
    computed again, as when it was never made)."""
    try:
        value = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError):
        return None
    return value if isinstance(value, dict) else None
