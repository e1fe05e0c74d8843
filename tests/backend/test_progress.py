"""Progress off a terminal: plain lines every few seconds, none for a short job."""

from __future__ import annotations

import io

from backend import progress


class _Clock:
    def __init__(self):
        self.t = 0.0

    def __call__(self) -> float:
        return self.t


def test_off_a_terminal_progress_is_a_plain_line_every_few_seconds(monkeypatch):
    clock = _Clock()
    out = io.StringIO()
    bar = progress.PlainProgress(total=100, desc="site/v1 pose", unit="frame", file=out, leave=False, ncols=100,
                                 mininterval=0, delay=0)
    bar._time = clock  # tqdm reads its clock through this
    bar.start_t = 0.0
    for i in range(100):  # a job that refreshes at every frame, one frame every 0.5 s
        clock.t = 0.5 * (i + 1)
        bar.n = i + 1
        bar.refresh()
        if i == 59:
            bar.set_description("site/v1 pose: mapping")  # a new step: a line at once
    bar.close()
    lines = out.getvalue().splitlines()
    assert "\r" not in out.getvalue() and all(line.startswith("site/v1 pose") for line in lines)
    # From 5 s on, every 5 s, and the step change: 50 s of work, about 10 lines (not 100).
    assert 9 <= len(lines) <= 12 and sum("mapping" in line for line in lines) >= 1
    assert "60/100" in next(line for line in lines if "mapping" in line)


def test_a_short_job_off_a_terminal_prints_nothing(monkeypatch, capsys):
    monkeypatch.setattr("sys.stderr.isatty", lambda: False, raising=False)
    with progress.progress_bar(10, "quick", "frame") as bar:
        for _ in range(10):
            bar.update()
    assert capsys.readouterr().err == ""
