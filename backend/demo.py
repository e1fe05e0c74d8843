"""``mapreview demo``: generate the demo site (or a random one), ingest and process both
versions (the second is compared with the first), and export their maps
(``WORKSPACE/exports/SITE/VERSION.glb``, ``.ply`` and ``.laz``, each with its ``.json`` sidecar)."""

from __future__ import annotations

import json
import shutil
import sys
from dataclasses import asdict
from pathlib import Path

from backend.export import export_map
from backend.ingest import INGEST, IngestConfig
from backend.pipeline import process_drives
from backend.stage import StageContext, run_stage
from backend.workspace import Workspace
from data.demo_drive import DriveConfig, generate_site
from data.layout import make_site

#: What the demo exports of each version (E57 and LAS are a command away: `mapreview export`).
DEMO_FORMATS = ("glb", "ply", "laz")


def ensure_demo_drive(workspace: Workspace, cfg: DriveConfig) -> Path:
    """The generated drive in ``WORKSPACE/sources/SITE`` (``demo``, or ``random-SEED``), rendered
    only when missing or made with other settings. Rendering goes to a temporary folder first, so
    an interrupted run never leaves a half-rendered drive behind."""
    site = make_site(cfg)
    target = workspace.sources_dir / site.name
    site_json = target / "site.json"
    if site_json.exists() and json.loads(site_json.read_text()).get("config") == asdict(cfg):
        return target
    tmp = target.with_name(target.name + ".rendering")
    shutil.rmtree(tmp, ignore_errors=True)
    print(f"rendering the {site.name} drive ({len(site.layout.versions)} versions, {cfg.width}x{cfg.height}) ...",
          file=sys.stderr)
    rendered = generate_site(tmp, cfg, site.layout.versions)
    print("  rendered in " + ", ".join(f"{v}: {s:.1f} s" for v, s in rendered["render_seconds"].items()),
          file=sys.stderr)
    shutil.rmtree(target, ignore_errors=True)
    tmp.rename(target)
    return target


def run_demo(workspace: Workspace, cfg: DriveConfig = DriveConfig()) -> dict:
    """Generate, ingest and process every version of the drive's site. Returns what was done."""
    drive = ensure_demo_drive(workspace, cfg)
    site = make_site(cfg)
    name, versions = site.name, site.layout.versions
    for version in versions:
        # The drive is rendered at the rate it should be used at: keep every frame.
        ingest_cfg = IngestConfig(source=str(drive / version), fps=0.0)
        ctx = StageContext(workspace, name, version, "ingest", ingest_cfg, force=True)
        if not INGEST.is_done(ctx):
            run_stage(ctx, INGEST)
    done = process_drives(workspace, name, list(versions))
    exports = {}
    for version in versions:
        # Exported again when the map was fused again (or a file is missing); else kept.
        fused_now = done[version].get("fuse") is not None
        exports[version] = []
        for fmt in DEMO_FORMATS:
            out = workspace.root / "exports" / name / f"{version}.{fmt}"
            out.parent.mkdir(parents=True, exist_ok=True)
            if fused_now or not out.exists():
                export_map(workspace, name, version, fmt, out, overwrite=True)
            exports[version].append(str(out))
    return {"drive": str(drive), "site": name, "versions": list(versions), "stages": done, "exports": exports}
