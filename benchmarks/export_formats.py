"""Size and time of every map export format for one version of a processed workspace.

    .venv/bin/python benchmarks/export_formats.py WORKSPACE SITE VERSION [--out DIR]

Exports the version as GLB, PLY, LAS, LAZ, E57 and IFC (all labels, the full mesh and cloud;
IFC: its default triangle budget) into a scratch folder and prints one JSON object: per format
the seconds, the files and their bytes (IFC: also its elements per class).
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from backend.export import FORMATS, export_map  # noqa: E402
from backend.workspace import Workspace  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("workspace", type=Path)
    ap.add_argument("site")
    ap.add_argument("version")
    ap.add_argument("--out", type=Path, help="keep the files here (default: a temporary folder)")
    args = ap.parse_args()
    ws = Workspace(args.workspace)
    with tempfile.TemporaryDirectory() as tmp:
        out = args.out or Path(tmp)
        out.mkdir(parents=True, exist_ok=True)
        result = {}
        for fmt in FORMATS:
            t0 = time.perf_counter()
            files = export_map(ws, args.site, args.version, fmt, out / f"{args.version}.{fmt}", overwrite=True)
            result[fmt] = {"seconds": round(time.perf_counter() - t0, 2),
                           "files": {f.name: f.stat().st_size for f in files}}
            if fmt == "ifc":
                ifc = json.loads(files[-1].read_text())["ifc"]
                result[fmt] |= {k: ifc[k] for k in ("elements", "triangles", "triangles_fused")}
    print(json.dumps({"site": args.site, "version": args.version, "exports": result}, indent=1))


if __name__ == "__main__":
    main()
