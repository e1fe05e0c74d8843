"""The viewer's timings on a workspace's map, in headless chromium (software WebGL) on this machine.

    .venv/bin/python benchmarks/viewer_speed.py WORKSPACE [--site demo --version v1]
        [--point-budget 1000000] [--mesh-budget 250000] [--clicks 20] [--json PATH] [--screenshots DIR]

Reports: the map's first load on the server (PLY, simplification), the session's build for one
browser (scene and panels), the page ready (from navigation until the 3D canvas shows the map),
a mesh click to the list of frames that saw the point (server side: ray cast + list), and a
frame opened in the inspector with its overlays (server side). ``--screenshots`` keeps the main
screens (the map, a map click with its frames, the inspector on that frame).
"""

from __future__ import annotations

import argparse
import json
import os
import time
from pathlib import Path

import cv2
import numpy as np
from playwright.sync_api import sync_playwright

from backend.workspace import Workspace
from viewer.app import LoadedMap, Viewer
from viewer.session import Session

CHROMIUM = "/usr/bin/chromium"
FLAGS = ["--headless", "--no-sandbox", "--disable-gpu", "--enable-unsafe-swiftshader",
         "--disable-background-networking", "--disable-component-update", "--disable-sync", "--no-first-run"]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("workspace", type=Path)
    parser.add_argument("--site", default="demo")
    parser.add_argument("--version", default="v1")
    parser.add_argument("--point-budget", type=int, default=1_000_000)
    parser.add_argument("--mesh-budget", type=int, default=250_000)
    parser.add_argument("--clicks", type=int, default=20)
    parser.add_argument("--port", type=int, default=8097)
    parser.add_argument("--json", type=Path)
    parser.add_argument("--screenshots", type=Path)
    args = parser.parse_args()
    ws = Workspace(args.workspace.resolve())

    c = time.perf_counter()
    LoadedMap.read(ws, args.site, args.version, args.mesh_budget)
    load_s = time.perf_counter() - c
    build: list[float] = []

    class TimedViewer(Viewer):
        def _connect(self, client) -> None:
            c = time.perf_counter()
            self.sessions[client.client_id] = Session(self, client)
            build.append(time.perf_counter() - c)

    viewer = TimedViewer(ws, port=args.port, site=args.site, version=args.version, point_budget=args.point_budget,
                         mesh_budget=args.mesh_budget)
    shots = args.screenshots
    if shots:
        shots.mkdir(parents=True, exist_ok=True)
    result: dict = {"machine": f"{os.cpu_count()} cores, headless chromium (SwiftShader)",
                    "map_load_s": load_s}
    with sync_playwright() as p:
        browser = p.chromium.launch(executable_path=CHROMIUM, args=FLAGS)
        page = browser.new_page(viewport={"width": 1600, "height": 900})
        c = time.perf_counter()
        page.goto(viewer.url)
        while not viewer.sessions:
            if time.perf_counter() - c > 120:
                raise SystemExit("no browser session after 120 s (see the server's log above)")
            time.sleep(0.05)
        session = next(iter(viewer.sessions.values()))
        page.wait_for_selector("text=Cut above (m)", timeout=120_000)
        box = page.locator("canvas").first.bounding_box()
        while True:  # ready: the canvas (left of the control panel) shows the map's colours
            img = cv2.imdecode(np.frombuffer(page.screenshot(), np.uint8), cv2.IMREAD_COLOR)
            canvas = img[:, int(box["x"]):img.shape[1] - 420]
            green = np.all(np.abs(canvas.astype(int) - (75, 180, 60)) < 40, axis=2).mean()  # floor (BGR)
            if green > 0.005 or time.perf_counter() - c > 120:
                break
            page.wait_for_timeout(200)
        result["page_ready_s"] = time.perf_counter() - c
        result["session_build_s"] = build[0]
        result["points_sent"] = len(session._points_pick)
        result["mesh_faces_sent"] = len(session.loaded.display.faces)
        if shots:
            page.wait_for_timeout(1500)
            page.screenshot(path=str(shots / "viewer-map.png"))

        # Mesh clicks straight down onto the floor beside the cameras: ray cast + frame list.
        frames = [f for f in session.loaded.view.frames if f.registered]
        rng = np.random.default_rng(0)
        click_ms, open_ms, seen = [], [], []
        for f in rng.choice(frames, args.clicks):
            T = f.world_from_cam
            origin = T[:3, 3] + T[:3, 2] * rng.uniform(0.5, 2.0) + np.array([0, 0, 1.5])
            c = time.perf_counter()
            hit = session.picker.cast(origin, np.array([0.0, 0.0, -1.0]))
            if hit is None:
                continue
            listed = session.select(hit.point, int(session.picker_vertex[hit.vertex]))
            session.client.flush()
            click_ms.append(1000 * (time.perf_counter() - c))
            seen.append(len(listed))
            if listed:
                c = time.perf_counter()
                session.inspector.open(listed[0], mark=hit.point)
                session.client.flush()
                open_ms.append(1000 * (time.perf_counter() - c))
        result["mesh_click_ms"] = {"median": float(np.median(click_ms)), "p95": float(np.percentile(click_ms, 95)),
                                   "clicks": len(click_ms), "frames_listed_median": float(np.median(seen))}
        result["frame_open_ms"] = {"median": float(np.median(open_ms)), "p95": float(np.percentile(open_ms, 95)),
                                   "opens": len(open_ms)}
        if shots:
            session.look_at_map()
            page.wait_for_timeout(3000)
            page.screenshot(path=str(shots / "viewer-map-click.png"))
        browser.close()
    viewer.stop()
    for k, v in result.items():
        print(f"{k:20s} {v}")
    if args.json:
        args.json.write_text(json.dumps(result, indent=1))


if __name__ == "__main__":
    main()
