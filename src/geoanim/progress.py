"""A one-line progress bar on stderr, for work longer than about a second.

Shown only when the stream is a terminal (never in pipes, files or CI) and not
silenced by ``-q``.  The line is redrawn in place with ``\\r`` and erased when
the work ends, so nothing of it remains in a scrollback or a log.

Use it as a callback of library functions (``progress(done, total)``) or
advance it by hand::

    with Progress("encode", total=len(files)) as bar:
        for f in files:
            ...
            bar.advance()
"""

from __future__ import annotations

import sys
import time

from .errors import is_quiet

__all__ = ["Progress"]


class Progress:
    """Progress of ``total`` units of work, drawn on ``stream`` (stderr).

    label:    short text in front of the bar.
    total:    number of units, or ``None`` when not known yet (a callback call
              may give it).
    enabled:  ``None`` (default): draw only when ``stream.isatty()`` and not
              quiet; ``True`` / ``False`` force it.
    delay:    seconds of work before the bar first appears (short work never
              shows one).
    """

    width = 24
    interval = 0.1

    def __init__(self, label: str, total: int | None = None, *, enabled: bool | None = None,
                 stream=None, delay: float = 1.0):
        self.stream = stream if stream is not None else sys.stderr
        if enabled is None:
            try:
                enabled = bool(self.stream.isatty()) and not is_quiet()
            except (AttributeError, ValueError):
                enabled = False
        self.enabled = enabled
        self.label = label
        self.total = total
        self.done = 0
        self.start = time.monotonic()
        self.delay = delay
        self._last = 0.0
        self._shown = False

    # -- the library-callback form ------------------------------------------------
    def __call__(self, done: int, total: int | None = None, label: str | None = None) -> None:
        """Set the progress to ``done`` of ``total`` units (callback form)."""
        self.done = int(done)
        if total is not None:
            self.total = int(total)
        if label is not None:
            self.label = label
        self._draw()

    def advance(self, n: int = 1) -> None:
        self.done += n
        self._draw()

    def _draw(self, force: bool = False) -> None:
        if not self.enabled:
            return
        now = time.monotonic()
        if not force and (now - self.start < self.delay or now - self._last < self.interval):
            return
        self._last = now
        if self.total:
            frac = min(max(self.done / self.total, 0.0), 1.0)
            fill = int(round(frac * self.width))
            bar = "#" * fill + "-" * (self.width - fill)
            text = f"{self.label} [{bar}] {self.done}/{self.total}"
        else:
            text = f"{self.label} {self.done}"
        self.stream.write("\r" + text + "\x1b[K")
        self.stream.flush()
        self._shown = True

    def clear(self) -> None:
        """Erase the bar (before printing a normal line); it comes back on the next update."""
        if self._shown:
            self.stream.write("\r\x1b[K")
            self.stream.flush()
            self._shown = False

    def close(self) -> None:
        self.clear()
        self.enabled = False

    def __enter__(self) -> "Progress":
        return self

    def __exit__(self, *exc) -> None:
        self.close()
