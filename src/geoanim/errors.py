"""The one exception type geoanim raises for bad input, and its warnings."""

from __future__ import annotations

import contextlib
import sys


class GeoanimError(Exception):
    """Bad input or usage: the CLI prints ``geoanim: error: <path>: <message>`` and exits 2.

    ``path`` is the file the problem is in (``None`` when it is not about a file).
    """

    exit_status = 2

    def __init__(self, message: str, path: str | None = None):
        super().__init__(message)
        self.message = message
        self.path = path

    def with_path(self, path: str) -> "GeoanimError":
        if self.path is None:
            self.path = str(path)
        return self

    def __str__(self) -> str:
        return f"{self.path}: {self.message}" if self.path else self.message


class FormatError(GeoanimError):
    """A file is malformed (BVH, glTF or .geoanim)."""


def warn(message: str, path: str | None = None) -> None:
    """Print ``geoanim: warning: <path>: <message>`` on stderr (silenced by ``-q``); inside
    :func:`warnings_once`, a line already printed there is not printed again."""
    if _QUIET[0]:
        return
    where = f"{path}: " if path else ""
    line = f"geoanim: warning: {where}{message}"
    if _SHOWN[0] is not None:
        if line in _SHOWN[0]:
            return
        _SHOWN[0].add(line)
    print(line, file=sys.stderr)


_QUIET = [False]
_SHOWN: list[set | None] = [None]


@contextlib.contextmanager
def warnings_once():
    """Each warning line at most once in this block (the CLI runs each input in one: a file the
    readers go through twice warns once)."""
    outer = _SHOWN[0]
    _SHOWN[0] = set()
    try:
        yield
    finally:
        _SHOWN[0] = outer


def set_quiet(quiet: bool) -> None:
    _QUIET[0] = bool(quiet)


def is_quiet() -> bool:
    """True after ``set_quiet(True)`` (``-q``): warnings and progress are silenced."""
    return _QUIET[0]
