"""Ten browsers at once on the demo site (issue 25 item 5): each opens frames, clicks the map and
draws an annotation, all in the same seconds; every annotation is stored, no browser stalls, and
the frame-open times and the server's peak memory are printed (RESULTS names them)."""

from __future__ import annotations

import threading
import time

import numpy as np
import psutil
import pytest
from conftest import VIEWPORT, Ui, free_port, wait_for

from backend.review import list_annotations

pytestmark = pytest.mark.slow

CLIENTS = int(__import__("os").environ.get("LOAD_CLIENTS", 10))
#: Frame opens per browser, each one step of "next ▶".
OPENS = 2


def _watch_text(page, text: str) -> None:
    """Record in the page (window.__seenAt, ms since the epoch) when ``text`` first appears."""
    page.evaluate("""text => {
        window.__seenAt = null;
        const look = () => { if (window.__seenAt === null && document.body.textContent.includes(text))
                               window.__seenAt = Date.now(); };
        new MutationObserver(look).observe(document.body, {subtree: true, childList: true, characterData: true});
        look();
    }""", text)


def _next_idx(session) -> int:
    """The frame "next ▶" opens in the session's inspector."""
    frames, current = session.inspector.frames, session.inspector.current
    return frames[frames.index(current) + 1 if current in frames else 1].idx


def _seen_after(page, at: float) -> float:
    """Seconds from ``at`` (time.time()) until the watched text appeared in the page."""
    wait_for(lambda: page.evaluate("window.__seenAt") is not None, 30, "the frame in the page")
    return page.evaluate("window.__seenAt") / 1000 - at


@pytest.fixture(scope="module")
def viewer(viewer_ws):
    """The viewer with small map budgets: the ten browsers' software WebGL shares the test's two
    cores (one GPU process draws every page), and a map drawn at the other tests' budgets makes
    the browsers, not the server, what is measured."""
    from viewer.app import Viewer

    v = Viewer(viewer_ws, port=free_port(), site="demo", version="v1", author="tester", point_budget=8_000,
               mesh_budget=8_000)
    yield v
    v.stop()


def test_ten_browsers_open_frames_click_the_map_and_annotate_at_once(browser, viewer, viewer_ws, screenshots):
    proc, peak, stop = psutil.Process(), [0], threading.Event()

    def sample() -> None:
        while not stop.wait(0.1):
            peak[0] = max(peak[0], proc.memory_info().rss)

    threading.Thread(target=sample, daemon=True).start()
    t0 = time.monotonic()
    annotations_before = len(list_annotations(viewer_ws, "demo", "v1"))
    contexts = [browser.new_context(viewport=VIEWPORT) for _ in range(CLIENTS)]
    try:
        pages = [c.new_page() for c in contexts]
        known = set(viewer.sessions)
        for page in pages:  # all ten connect at once
            page.goto(f"{viewer.url}/?fixedDpr=0.25", wait_until="commit")
        fresh = wait_for(lambda: (s := [viewer.sessions[k] for k in sorted(viewer.sessions) if k not in known
                                       and viewer.sessions[k].loaded]) and len(s) == CLIENTS and s, 90,
                         "ten sessions with the map")
        connected_s = time.monotonic() - t0
        # Frame opens ("next ▶"). The first, page by page, also tells which session is whose: the one
        # that opened frame 0. Then every browser presses it in the same moment.
        opens, uis = [], []
        for page in pages:
            shown = {id(s): s.inspector.current for s in fresh}
            want = _next_idx(next(s for s in fresh if all(s is not u.session for u in uis)))  # all alike till pressed
            _watch_text(page, f"Frame {want} ·")
            at = time.time()
            page.get_by_role("button", name="next ▶", exact=True).click(force=True)
            session = wait_for(lambda sh=shown: next((s for s in fresh if s.inspector.current is not sh[id(s)]), None),
                               30, "the frame opened")
            assert session.inspector.current.idx == want and all(session is not u.session for u in uis)
            uis.append(Ui.attach(page, viewer, screenshots, session))
            opens.append(_seen_after(page, at))
        for k, ui in enumerate(uis):
            ui.session.author.value = f"load-{k}"
        for _ in range(OPENS - 1):
            clicked = []
            for ui in uis:
                want = _next_idx(ui.session)
                _watch_text(ui.page, f"Frame {want} ·")
                clicked.append((ui, want, time.time()))
                ui.button("next ▶").click(force=True)
            for ui, want, at in clicked:
                opens.append(_seen_after(ui.page, at))
                assert ui.session.inspector.current.idx == want

        phases = {"frames opened": time.monotonic() - t0}
        # Map clicks, then a measurement drawn by each, all sent before any answer is awaited.
        # Everyone looks down at the floor beside frame 16 (the first view's centre may be a frustum).
        T = uis[0].session.loaded.view.frame(16).world_from_cam
        c = (T[:3, 3] - 0.5 * T[:3, 0]) * np.array([1, 1, 0])
        for ui in uis:
            ui.session.fly_to(c + np.array([0.0, -1.0, 3.0]), c)
        time.sleep(1.0)
        spots = uis[0].surface_spots(2)
        for ui in uis:
            ui.session.last_selection = None
            ui.click_canvas(spots[0][0], spots[0][1])
        for ui in uis:
            wait_for(lambda u=ui: u.session.last_selection is not None, 30, "the map click's frames")
            assert np.linalg.norm(ui.session.last_selection[0] - spots[0][2]) < 0.1
        phases["map clicked"] = time.monotonic() - t0
        for ui in uis:  # (force: the pages' animation frames are slow; waiting for two of them per click stalls)
            ui.page.get_by_role("tab", name="Annotate").click(force=True)
            ui.session.annotate.tool.value = "measurement"  # the tool's dropdown is the browser's, not the server's, work
        for ui in uis:
            wait_for(lambda u=ui: u.session.annotate.drawing, 20, "the measurement tool")
        for fx, fy, _ in spots:
            for ui in uis:
                ui.click_canvas(fx, fy)
        for ui in uis:
            wait_for(lambda u=ui: len(u.session.annotate.points) == 2, 30, "both points of the measurement")
            ui.fill("Title", f"gap seen by {ui.session.author.value}", force=True)
        phases["drawn"] = time.monotonic() - t0
        for ui in uis:
            wait_for(lambda u=ui: u.session.annotate.title.value.startswith("gap seen by"), 20, "the title")
            ui.button("Save annotation").click(force=True)
        stored = wait_for(lambda: (a := list_annotations(viewer_ws, "demo", "v1")) and
                          len(a) == annotations_before + CLIENTS and a, 30, "every annotation stored")
        assert sorted(a.author for a in stored[annotations_before:]) == sorted(f"load-{k}" for k in range(CLIENTS))
        phases["stored"] = time.monotonic() - t0
        # Each browser shows all ten (the others' reached it too).
        for ui in uis:
            wait_for(lambda u=ui: len(u.session.annotate.annotations) == annotations_before + CLIENTS, 20,
                     "the others' annotations")
        uis[-1].page.screenshot(path=str(screenshots / "21-ten-browsers.png"))
    finally:
        stop.set()
        for c in contexts:
            c.close()
    total_s = time.monotonic() - t0
    p95 = float(np.percentile(opens, 95))
    print(f"\nload: {CLIENTS} browsers connected and showing the map in {connected_s:.1f} s; {len(opens)} frame "
          f"opens: median {np.median(opens):.2f} s, p95 {p95:.2f} s, worst {max(opens):.2f} s; server peak "
          f"memory {peak[0] / 2**20:.0f} MiB; all in {total_s:.1f} s (" +
          ", ".join(f"{k} at {v:.1f} s" for k, v in phases.items()) + ")")
    # No browser stalls: frames open within seconds even in the burst (alone on the machine the test
    # takes 80-90 s, the ten software-rendered pages, not the server, most of it; later in the
    # suite up to 150 s).
    assert p95 < 10.0 and max(opens) < 30.0 and total_s < 200
