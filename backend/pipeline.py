"""The pipeline: its stages declared once, in order, and ``process`` to run what is not done.

Order: ingest -> pose -> depth -> perceive -> fuse, then compare (with the site's previous
version, when it has one with a map).
"""

from __future__ import annotations

from concurrent.futures import ThreadPoolExecutor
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
from backend.workers import current_executor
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
    results = _stages(workspace, site, version, configs, force, until)
    if until in (None, COMPARE.name):
        results.update(_compare(workspace, site, version, configs, force))
    return results


def process_drives(workspace: Workspace, site: str, versions: list[str], *, configs: dict[str, Any] | None = None,
                   force: tuple[str, ...] = (), until: str | None = None) -> dict[str, dict[str, dict | None]]:
    """:func:`process` for each of ``versions`` of the site. On the local executor one after
    another; on Ray the drives at once (their SfM and per-frame work spread over the cluster,
    the store written by this process alone), then each one's comparison, in the order given.

    Returns:
        Version -> stage name -> run summary, or None where the stage was already done.
    """
    if current_executor().kind == "local" or len(versions) < 2:
        return {v: process(workspace, site, v, configs=configs, force=force, until=until) for v in versions}
    with ThreadPoolExecutor(len(versions), thread_name_prefix="drive") as pool:
        running = {v: pool.submit(_stages, workspace, site, v, configs, force, until) for v in versions}
        results = {v: r.result() for v, r in running.items()}
    if until in (None, COMPARE.name):
        for v in versions:
            results[v].update(_compare(workspace, site, v, configs, force))
    return results


def _stages(workspace: Workspace, site: str, version: str, configs: dict[str, Any] | None, force: tuple[str, ...],
            until: str | None) -> dict[str, dict | None]:
    """The stages of :data:`STAGES` not done for site/version, up to ``until``."""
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
            break
    return results


def _compare(workspace: Workspace, site: str, version: str, configs: dict[str, Any] | None,
             force: tuple[str, ...]) -> dict[str, dict | None]:
    """The compare stage with the site's previous version, when it has one."""
    reference = previous_version(workspace, site, version)
    if reference is None:
        return {}
    cfg = replace((configs or {}).get("compare") or CompareConfig(), reference=reference)
    ctx = StageContext(workspace, site, version, COMPARE.name, cfg, force=COMPARE.name in force)
    return {COMPARE.name: run_stage(ctx, COMPARE, announce=True)}
