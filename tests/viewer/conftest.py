"""Browser tests' fixtures: the viewer served on a copy of the demo workspace, Debian's chromium
driven by the PyPI playwright (headless, software WebGL), and a small UI helper.

Screenshots go to ``$MAPREVIEW_SCREENSHOTS`` (default ``test-screenshots/viewer`` in the repository)."""

from __future__ import annotations

import os
import shutil
import socket
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import numpy as np
import pytest

REPO = Path(__file__).resolve().parents[2]

CHROMIUM = "/usr/bin/chromium"
FLAGS = ["--headless", "--no-sandbox", "--disable-gpu", "--enable-unsafe-swiftshader",
         "--disable-background-networking", "--disable-component-update", "--disable-sync", "--no-first-run"]
VIEWPORT = {"width": 1360, "height": 760}


def wait_for(check: Callable[[], object], timeout: float = 20.0, what: str = "condition") -> object:
    """Poll ``check`` until it returns something truthy; fail naming ``what`` after ``timeout`` s."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        got = check()
        if got:
            return got
        time.sleep(0.05)
    raise AssertionError(f"timed out after {timeout:.0f} s waiting for {what}")


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture(scope="session")
def screenshots() -> Path:
    out = Path(os.environ.get("MAPREVIEW_SCREENSHOTS", REPO / "test-screenshots" / "viewer"))
    shutil.rmtree(out, ignore_errors=True)
    out.mkdir(parents=True)
    return out


@pytest.fixture(scope="module")
def viewer_ws(demo_run, tmp_path_factory):
    """A copy of the demo workspace the viewer may write to (reviews, annotations)."""
    from backend.workspace import Workspace

    ws = tmp_path_factory.mktemp("viewer") / "ws"
    shutil.copytree(demo_run.workspace, ws)
    return Workspace(ws)


@pytest.fixture(scope="module")
def viewer(viewer_ws):
    from viewer.app import Viewer

    # Smaller budgets than the defaults: software WebGL draws each screenshot on the CPU.
    v = Viewer(viewer_ws, port=free_port(), site="demo", version="v1", author="tester", point_budget=60_000,
               mesh_budget=40_000)
    yield v
    v.stop()


@pytest.fixture(scope="module")
def browser():
    if not Path(CHROMIUM).exists():
        pytest.skip(f"{CHROMIUM} not found (scripts/system-deps.sh installs Debian's chromium)")
    from playwright.sync_api import sync_playwright

    with sync_playwright() as p:
        b = p.chromium.launch(executable_path=CHROMIUM, args=FLAGS)
        yield b
        b.close()


class Ui:
    """One browser page on the viewer, and the server-side session it got."""

    def __init__(self, page, viewer, shots: Path, url: str | None = None):
        self.page, self.viewer, self.shots = page, viewer, shots
        before = set(viewer.sessions)
        page.goto(url or viewer.url)
        self.session = wait_for(lambda: next((viewer.sessions[k] for k in viewer.sessions if k not in before
                                              and viewer.sessions[k].loaded), None), 60, "the browser's session")
        page.wait_for_selector("text=Cut above (m)", timeout=60_000)

    @classmethod
    def attach(cls, page, viewer, shots: Path, session) -> Ui:
        """A page already open, with the session it got."""
        ui = cls.__new__(cls)
        ui.page, ui.viewer, ui.shots, ui.session = page, viewer, shots, session
        return ui

    def close(self) -> None:
        """Close this browser (each one open is drawn by the one software GPU process: a test that
        leaves browsers open slows every later one)."""
        self.page.context.close()

    # -- the 3D canvas ---------------------------------------------------------------------------
    def canvas_box(self) -> dict:
        return self.page.locator("canvas").first.bounding_box()

    def canvas_pixels(self, name: str) -> np.ndarray:
        """(h, w, 3) RGB of the 3D canvas (not the panels), saved as NAME.png."""
        import cv2

        path = self.shots / f"{name}.png"
        self.page.screenshot(path=str(path))
        img = cv2.imread(str(path))[:, :, ::-1]
        box = self.canvas_box()
        x0 = int(box["x"])
        right = img.shape[1] - 420  # the control panel floats over the canvas's right side
        return img[int(box["y"]):int(box["y"] + box["height"]), x0:right]

    def settle(self, seconds: float = 2.0) -> None:
        """Let the software renderer draw what the server sent."""
        self.session.client.flush()
        self.page.wait_for_timeout(int(seconds * 1000))

    def click_canvas(self, fx: float, fy: float) -> None:
        """Click the canvas at (fx, fy) of its width and height."""
        box = self.canvas_box()
        self.page.mouse.click(box["x"] + fx * box["width"], box["y"] + fy * box["height"])

    def ray(self, fx: float, fy: float) -> tuple[np.ndarray, np.ndarray]:
        """The world ray (origin, unit direction) through (fx, fy) of the canvas, from the
        browser's camera as it reported it (viser: OpenCV axes, vertical fov)."""
        from viser.transforms import SO3

        cam = self.session.client.camera
        t = np.tan(cam.fov / 2)
        d = SO3(np.asarray(cam.wxyz)).as_matrix() @ np.array([(2 * fx - 1) * t * cam.aspect, (2 * fy - 1) * t, 1.0])
        return np.asarray(cam.position, float), d / np.linalg.norm(d)

    def surface_spots(self, n: int) -> list[tuple[float, float, np.ndarray]]:
        """``n`` canvas spots (fx, fy, world point) near the centre where the shown mesh is."""
        spots = []
        centres = np.array([f.world_from_cam[:3, 3] for f in self.session.loaded.view.frames if f.registered])
        near = 2.5 * self.session.loaded.frustum_scale  # frustums catch clicks before the scene does
        for fy in (0.5, 0.45, 0.55, 0.4, 0.6, 0.35, 0.65, 0.3, 0.7):
            for fx in (0.5, 0.45, 0.4, 0.35, 0.3, 0.25, 0.2):  # the control panel covers the right
                origin, d = self.ray(fx, fy)
                hit = self.session.picker.cast(origin, d)
                if hit is None:
                    continue
                to_c = centres - origin
                along = np.clip(to_c @ d, 0, hit.distance_m)
                clear = np.linalg.norm(to_c - along[:, None] * d, axis=1).min() > near
                if clear and all(abs(fx - f) >= 0.05 for f, _, _ in spots):
                    spots.append((fx, fy, hit.point))
                if len(spots) == n:
                    return spots
        raise AssertionError(f"fewer than {n} spots of the map near the canvas centre")

    def look(self, position, look_at) -> None:
        self.session.fly_to(np.asarray(position, float), np.asarray(look_at, float))
        self.settle(1.5)

    # -- the panels ------------------------------------------------------------------------------------
    def checkbox(self, label: str):
        return self.page.get_by_label(label, exact=True)

    def button(self, text: str):
        return self.page.get_by_role("button", name=text, exact=True)

    def choose(self, label: str, option: str) -> None:
        self.page.get_by_label(label, exact=True).click()
        self.page.get_by_role("option", name=option, exact=True).click()

    def field(self, label: str):
        """The text field of the row labelled ``label`` (viser's text labels are not linked to
        their inputs; a slider's is the number box beside it)."""
        return self.page.locator(f"xpath=//*[normalize-space(text())='{label}']/ancestor::div"
                                 "[contains(@class, 'mantine-Flex-root')][1]//*[self::input[not(@type='hidden')] or self::textarea]").first

    def fill(self, label: str, text: str, force: bool = False) -> None:
        """Type into the text field of the row labelled ``label`` (``force``: without waiting
        for the page to be still, as playwright does by default)."""
        field = self.field(label)
        field.fill(text, force=force)
        field.press("Tab")


@pytest.fixture(scope="module")
def ui_factory(browser, viewer, screenshots) -> Iterator[Callable[..., Ui]]:
    contexts = []

    def make(context=None) -> Ui:
        if context is None:
            context = browser.new_context(viewport=VIEWPORT, accept_downloads=True)
            contexts.append(context)
        return Ui(context.new_page(), viewer, screenshots)

    yield make
    for c in contexts:
        c.close()
