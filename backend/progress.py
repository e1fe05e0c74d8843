"""Progress of long jobs, wherever their output goes: a live bar on a terminal; in a log, a pipe,
``tee`` or CI (stderr not a terminal) a plain line every few seconds, where a bar redrawn with
carriage returns shows as nothing for minutes, or as one endless line.
"""

from __future__ import annotations

import sys

from tqdm import tqdm

#: Off a terminal: the first line after this long (short jobs print none), then one this often.
PLAIN_INTERVAL_S = 5.0


class _Lines:
    """A text stream without tqdm's carriage returns (a log keeps lines, not redraws)."""

    def __init__(self, fp):
        self.fp = fp

    def write(self, text: str) -> None:
        text = text.replace("\r", "")
        if text:
            self.fp.write(text)

    def flush(self) -> None:
        self.fp.flush()


class PlainProgress(tqdm):
    """tqdm that writes its state as a line of its own (for logs and pipes): not before
    ``PLAIN_INTERVAL_S`` from the start, then when the step (the description) changes or
    ``PLAIN_INTERVAL_S`` after the last line, however often the job refreshes it."""

    _printed_at: float | None = None
    _printed_desc: str | None = None

    def __init__(self, *args, file=None, **kwargs):
        super().__init__(*args, file=_Lines(file or sys.stderr), **kwargs)

    def display(self, msg: str | None = None, pos: int | None = None) -> bool:
        if msg == "":  # tqdm clears a bar that is not left on screen: nothing to clear in a log
            return True
        now = self._time()
        if now - getattr(self, "start_t", now) < PLAIN_INTERVAL_S:  # (tqdm draws once before it sets start_t)
            return True
        if self._printed_at is not None and self.desc == self._printed_desc and now - self._printed_at < PLAIN_INTERVAL_S:
            return True
        self._printed_at, self._printed_desc = now, self.desc
        self.fp.write((msg if msg is not None else self.__str__()).rstrip() + "\n")
        self.fp.flush()
        return True


def progress_bar(total: int | None, desc: str, unit: str = "it", **kwargs) -> tqdm:
    """A progress bar on stderr: tqdm's own on a terminal, :class:`PlainProgress` lines every
    ``PLAIN_INTERVAL_S`` otherwise. ``kwargs`` go to tqdm (e.g. ``bar_format``)."""
    if sys.stderr.isatty():
        return tqdm(total=total, desc=desc, unit=unit, dynamic_ncols=True, leave=False, file=sys.stderr, **kwargs)
    return PlainProgress(total=total, desc=desc, unit=unit, leave=False, file=sys.stderr, ncols=100,
                         mininterval=PLAIN_INTERVAL_S, delay=PLAIN_INTERVAL_S, **kwargs)
