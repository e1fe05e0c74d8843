"""The pipeline: its stages declared once, in order, and ``process`` to run what is not done.

Order: ingest -> pose -> depth -> perceive -> fuse, then compare (with the site's previous
version, when it has one with a map).
"""

from __future__ import annotations

from dataclasses import fields, replace
from typing import Any

from backend.compare import COMPARE, CompareConfig, previous_version
from backend.depth import DEPTH
from backend.errors import MapreviewError
from backend.fuse import FUSE
from backend.ingest import INGEST, IngestConfig
from backend.perceive import PERCEIVE
from backend.pose import POSE
from backend.stage import Stage, StageContext, run_stage
from backend.workspace import Workspace

STAGES: tuple[Stage, ...] = (INGEST, POSE, DEPTH, PERCEIVE, FUSE)


def stage(name: str) -> Stage:
    for s in (*STAGES, COMPARE):
        if s.name == name:
            return s
    raise MapreviewError(f"unknown stage {name!r}; the pipeline has: {', '.join(s.name for s in (*STAGES, COMPARE))}")


def stored_ingest_config(workspace: Workspace, site: str, version: str) -> IngestConfig:
    """The ingest settings the version was made with (``process`` re-checks its source)."""
    store = workspace.store()
    with store.reader() as con:
        store.require_version(con, site, version)
        last = store.last_run(con, site, version, "ingest")
    if last is None:
        raise MapreviewError(f"{site}/{version} has no successful ingest; run `mapreview ingest {site} {version} PATH`")
    known = {f.name for f in fields(IngestConfig)}
    return IngestConfig(**{k: v for k, v in last["config"].items() if k in known})


def process(workspace: Workspace, site: str, version: str, *, configs: dict[str, Any] | None = None,
            force: tuple[str, ...] = (), until: str | None = None) -> dict[str, dict | None]:
    """Run every stage of the pipeline that is not done for site/version, in order.

    Args:
        configs: stage name -> config dataclass; stages not given use their defaults (ingest
            uses the settings the version was ingested with).
        force: names of stages to re-run even when done.
        until: stop after this stage.
    Returns:
        Stage name -> run summary, or None where the stage was already done.
    """
    configs = dict(configs or {})
    if "ingest" not in configs:
        configs["ingest"] = stored_ingest_config(workspace, site, version)
    if until is not None:
        stage(until)
    results: dict[str, dict | None] = {}
    for s in STAGES:
        cfg = configs.get(s.name) or s.config_type()
        ctx = StageContext(workspace, site, version, s.name, cfg, force=s.name in force)
        results[s.name] = run_stage(ctx, s, announce=True)
        if s.name == until:
            return results
    reference = previous_version(workspace, site, version)
    if reference is not None:
        cfg = replace(configs.get("compare") or CompareConfig(), reference=reference)
        ctx = StageContext(workspace, site, version, COMPARE.name, cfg, force=COMPARE.name in force)
        results[COMPARE.name] = run_stage(ctx, COMPARE, announce=True)
    return results
