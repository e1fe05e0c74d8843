"""``mapreview demo``: generate the demo site, ingest and process both versions, and export
their maps (``WORKSPACE/exports/demo/VERSION.glb`` and ``.ply``)."""

from __future__ import annotations

import json
import shutil
import sys
from dataclasses import asdict
from pathlib import Path

from backend.export import FORMATS, export_map
from backend.ingest import INGEST, IngestConfig
from backend.pipeline import process
from backend.stage import StageContext, run_stage
from backend.workspace import Workspace
from data.demo_drive import SITE_NAME, DriveConfig, generate_site
from data.scene import VERSIONS


def ensure_demo_drive(workspace: Workspace, cfg: DriveConfig) -> Path:
    """The generated demo drive in ``WORKSPACE/sources/demo``, rendered only when missing or
    made with other settings. Rendering goes to a temporary folder first, so an interrupted
    run never leaves a half-rendered drive behind."""
    target = workspace.sources_dir / SITE_NAME
    site_json = target / "site.json"
    if site_json.exists() and json.loads(site_json.read_text()).get("config") == asdict(cfg):
        return target
    tmp = target.with_name(target.name + ".rendering")
    shutil.rmtree(tmp, ignore_errors=True)
    print(f"rendering the demo drive ({cfg.frames} frames x {len(VERSIONS)} versions, "
          f"{cfg.width}x{cfg.height}) ...", file=sys.stderr)
    site = generate_site(tmp, cfg)
    print("  rendered in " + ", ".join(f"{v}: {s:.1f} s" for v, s in site["render_seconds"].items()), file=sys.stderr)
    shutil.rmtree(target, ignore_errors=True)
    tmp.rename(target)
    return target


def run_demo(workspace: Workspace, cfg: DriveConfig = DriveConfig()) -> dict:
    """Generate, ingest and process every version of the demo site. Returns what was done."""
    drive = ensure_demo_drive(workspace, cfg)
    done = {}
    for version in VERSIONS:
        # The drive is rendered at the rate it should be used at: keep every frame.
        ingest_cfg = IngestConfig(source=str(drive / version), fps=0.0)
        ctx = StageContext(workspace, SITE_NAME, version, "ingest", ingest_cfg, force=True)
        if not INGEST.is_done(ctx):
            run_stage(ctx, INGEST)
        done[version] = process(workspace, SITE_NAME, version)
    exports = {}
    for version in VERSIONS:
        # Exported again when the map was fused again (or a file is missing); else kept.
        fused_now = done[version].get("fuse") is not None
        exports[version] = []
        for fmt in FORMATS:
            out = workspace.root / "exports" / SITE_NAME / f"{version}.{fmt}"
            if fused_now or not out.exists():
                export_map(workspace, SITE_NAME, version, fmt, out, overwrite=True)
            exports[version].append(str(out))
    return {"drive": str(drive), "site": SITE_NAME, "versions": list(VERSIONS), "stages": done, "exports": exports}
