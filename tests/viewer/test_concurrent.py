"""`mapreview process` in a second process while the viewer serves the same workspace and
people annotate (issue 25 item 2): no lock errors, no edit lost, the new map shown when done."""

from __future__ import annotations

import subprocess
import sys
import time

import pytest
from conftest import VIEWPORT, Ui, free_port, wait_for

from backend.mapview import map_run
from backend.review import Annotation, list_annotations, save_annotation

pytestmark = pytest.mark.slow


def test_processing_beside_the_viewer_keeps_every_edit_and_shows_the_new_map(viewer_ws, browser, screenshots,
                                                                             caplog):
    from viewer.app import Viewer

    v = Viewer(viewer_ws, port=free_port(), site="demo", version="v2", author="tester", point_budget=60_000,
               mesh_budget=40_000, poll_s=0.5)
    try:
        page = browser.new_page(viewport=VIEWPORT)
        ui = Ui(page, v, screenshots)
        old_run = ui.session.loaded.view.map_run
        notices, notify = [], ui.session.notify
        ui.session.notify = lambda title, body, error=False: (notices.append(title), notify(title, body, error))
        before = len(list_annotations(viewer_ws, "demo", "v2"))
        # Fusing v2 again in its own process, as a user would (compare, which would follow, writes
        # through the same store transactions; left out for the suite's time).
        proc = subprocess.Popen([sys.executable, "-m", "backend.cli", "--workspace", str(viewer_ws.root), "process",
                                 "demo", "v2", "--force", "fuse", "--until", "fuse"], stdout=subprocess.PIPE,
                                stderr=subprocess.PIPE, text=True)
        saved, t0 = [], time.monotonic()
        while proc.poll() is None and time.monotonic() - t0 < 400:
            ann = save_annotation(viewer_ws, "demo", "v2", Annotation(
                kind="measurement", points=[[0.0, 0.0, 0.0], [1.0, 0.1 * len(saved), 0.0]],
                title=f"edit {len(saved)}", author="tester"))
            v.annotations_changed("demo", "v2")  # what the viewer does after a browser's edit
            saved.append(ann.annotation_id)
            time.sleep(0.3)
        out, err = proc.communicate(timeout=60)
        assert proc.returncode == 0, err
        assert "lock" not in err.lower(), err
        assert len(saved) >= 10  # the edits overlapped the whole run
        kept = [a.annotation_id for a in list_annotations(viewer_ws, "demo", "v2")]
        assert len(kept) == before + len(saved) and set(saved) <= set(kept)
        new_run = map_run(viewer_ws, "demo", "v2")
        assert new_run is not None and new_run != old_run
        # The browser showing v2 is given the new map (within a poll), its annotations still drawn.
        wait_for(lambda: ui.session.loaded is not None and ui.session.loaded.view.map_run == new_run, 30,
                 "the viewer to show the new map")
        assert not [r for r in caplog.records if r.name.startswith("viewer")], caplog.text
        assert notices.count("The map was updated") == 1  # said once, when the new map came
        assert ui.session.version.value == "v2"
        ui.settle()
        ui.canvas_pixels("30-map-updated-while-viewing")
    finally:
        v.stop()
