"""The workspace folder: ``maps.duckdb`` plus one folder per site/version for large artifacts.

Layout::

    WORKSPACE/maps.duckdb
    WORKSPACE/sites/SITE/VERSION/frames-XXXXXXXX/NNNNNN.ext   ingested frames (one generation)
    WORKSPACE/sources/demo/...                                the generated demo drive

The workspace is ``--workspace PATH``, else ``$MAPREVIEW_WORKSPACE``, else
``./mapreview-workspace``.
"""

from __future__ import annotations

import os
import posixpath
import re
from dataclasses import dataclass
from pathlib import Path

from backend.errors import MapreviewError
from backend.store import Store

DEFAULT_WORKSPACE = "mapreview-workspace"
ENV_WORKSPACE = "MAPREVIEW_WORKSPACE"
_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._-]{0,63}$")


def check_name(kind: str, name: str) -> str:
    """Site and version names become folder names: letters, digits, ``. _ -``, up to 64."""
    if not _NAME.match(name):
        raise MapreviewError(
            f"invalid {kind} name {name!r}: use letters, digits, '.', '_' or '-' (starting with a letter or "
            f"digit, at most 64 characters)")
    return name


def inside(folder: Path, relative: str) -> Path:
    """``folder / relative`` when it stays inside ``folder`` (judged by the path's own text:
    no ``..`` out of it, not absolute; symbolic links inside are the workspace's own).

    Raises:
        MapreviewError: it leads out of ``folder`` (a stored or sent path such as ``../../x``).
    """
    rel = str(relative).replace("\\", "/")
    norm = posixpath.normpath(rel)
    if rel.startswith("/") or norm == ".." or norm.startswith("../"):
        raise MapreviewError(f"{relative!r} leads out of {folder}; refused")
    return folder / norm


@dataclass(frozen=True)
class Workspace:
    root: Path

    @classmethod
    def resolve(cls, path: str | os.PathLike | None = None) -> Workspace:
        """The workspace given on the command line, in the environment, or the default."""
        chosen = path or os.environ.get(ENV_WORKSPACE) or DEFAULT_WORKSPACE
        root = Path(chosen).expanduser().resolve()
        if root.exists() and not root.is_dir():
            raise MapreviewError(f"workspace {root} exists and is not a folder")
        return cls(root)

    @property
    def db_path(self) -> Path:
        return self.root / "maps.duckdb"

    def store(self) -> Store:
        return Store(self.db_path)

    def version_dir(self, site: str, version: str) -> Path:
        """The folder of one site/version's artifacts (not created)."""
        return self.root / "sites" / check_name("site", site) / check_name("version", version)

    @property
    def sources_dir(self) -> Path:
        return self.root / "sources"
