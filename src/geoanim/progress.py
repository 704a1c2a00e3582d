"""A one-line progress bar on stderr, with the time elapsed and the time left.

Shown only when the stream is a terminal (never in pipes, files or CI) and not
silenced by ``-q``.  The line is redrawn in place with ``\\r`` and erased when
the work ends, so nothing of it remains in a scrollback or a log.  It first
appears after ``delay`` seconds (short work never shows one; the environment
variable ``GEOANIM_PROGRESS_DELAY`` overrides the default of 1 s).  While it is
shown a background thread redraws it twice a second, so the elapsed time keeps
running between two updates of slow steps.

The time left is ``elapsed * (total - done) / done``, shown once some work is
done; before that the bar shows only the elapsed time.

Use it as a callback of library functions (``progress(done, total)``) or
advance it by hand::

    with Progress("encode", total=len(files)) as bar:
        for f in files:
            ...
            bar.advance()
"""

from __future__ import annotations

import os
import sys
import threading
import time

from .errors import is_quiet

__all__ = ["Progress", "format_duration"]


def format_duration(seconds: float) -> str:
    """``m:ss`` (or ``h:mm:ss`` from an hour on) of a non-negative number of seconds."""
    s = max(0, int(round(seconds)))
    h, rem = divmod(s, 3600)
    m, s = divmod(rem, 60)
    return f"{h}:{m:02d}:{s:02d}" if h else f"{m}:{s:02d}"


def _default_delay() -> float:
    try:
        return max(0.0, float(os.environ.get("GEOANIM_PROGRESS_DELAY", "1")))
    except ValueError:
        return 1.0


class Progress:
    """Progress of ``total`` units of work, drawn on ``stream`` (stderr).

    label:    short text in front of the bar.
    total:    number of units, or ``None`` when not known yet (a callback call
              may give it).
    enabled:  ``None`` (default): draw only when ``stream.isatty()`` and not
              quiet; ``True`` / ``False`` force it.
    delay:    seconds of work before the bar first appears (default
              ``GEOANIM_PROGRESS_DELAY`` or 1).
    """

    width = 24
    interval = 0.1
    tick = 0.5

    def __init__(self, label: str, total: int | None = None, *, enabled: bool | None = None,
                 stream=None, delay: float | None = None, clock=time.monotonic):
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
        self.clock = clock
        self.start = clock()
        self.delay = _default_delay() if delay is None else delay
        self._last = 0.0
        self._shown = False
        self._paused = False
        self._lock = threading.RLock()
        self._thread = None
        self._stop = threading.Event()

    # -- the library-callback form ------------------------------------------------
    def __call__(self, done: int, total: int | None = None, label: str | None = None) -> None:
        """Set the progress to ``done`` of ``total`` units (callback form)."""
        with self._lock:
            self.done = int(done)
            if total is not None:
                self.total = int(total)
            if label is not None:
                self.label = label
            self._paused = False
            self._draw()

    def advance(self, n: int = 1) -> None:
        with self._lock:
            self.done += n
            self._paused = False
            self._draw()

    def text(self) -> str:
        """The line as drawn now: label, bar, count, elapsed and (once known) time left."""
        elapsed = self.clock() - self.start
        timing = f"{format_duration(elapsed)} elapsed"
        if self.total:
            frac = min(max(self.done / self.total, 0.0), 1.0)
            fill = int(round(frac * self.width))
            bar = "#" * fill + "-" * (self.width - fill)
            if 0 < self.done < self.total:
                left = elapsed * (self.total - self.done) / self.done
                timing += f", {format_duration(left)} left"
            return f"{self.label} [{bar}] {self.done}/{self.total}  {timing}"
        return f"{self.label} {self.done}  {timing}"

    def _draw(self, force: bool = False) -> None:
        if not self.enabled or self._paused:
            return
        now = self.clock()
        if now - self.start < self.delay:
            self._start_ticker()
            return
        if not force and now - self._last < self.interval:
            return
        self._last = now
        self.stream.write("\r" + self.text() + "\x1b[K")
        self.stream.flush()
        self._shown = True
        self._start_ticker()

    def _start_ticker(self) -> None:
        """Redraw every ``tick`` seconds from a daemon thread (elapsed time keeps moving)."""
        if self._thread is not None or not self.enabled:
            return

        def run():
            while not self._stop.wait(self.tick):
                with self._lock:
                    if self.enabled and not self._paused:
                        self._draw(force=True)

        self._thread = threading.Thread(target=run, name="geoanim-progress", daemon=True)
        self._thread.start()

    def clear(self) -> None:
        """Erase the bar (before printing a normal line); it comes back on the next update."""
        with self._lock:
            self._paused = True
            if self._shown:
                self.stream.write("\r\x1b[K")
                self.stream.flush()
                self._shown = False

    def close(self) -> None:
        self._stop.set()
        with self._lock:
            self.clear()
            self.enabled = False
        t, self._thread = self._thread, None
        if t is not None and t is not threading.current_thread():
            t.join(timeout=1.0)

    def __enter__(self) -> "Progress":
        return self

    def __exit__(self, *exc) -> None:
        self.close()
