"""The one exception type geoanim raises for bad input, and its warnings."""

from __future__ import annotations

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
    """Print ``geoanim: warning: <path>: <message>`` on stderr (silenced by ``-q``), once: the
    same line again (a file read twice) is not repeated until :func:`forget_warnings`."""
    if _QUIET[0]:
        return
    where = f"{path}: " if path else ""
    line = f"geoanim: warning: {where}{message}"
    if line in _SHOWN:
        return
    _SHOWN.add(line)
    print(line, file=sys.stderr)


_QUIET = [False]
_SHOWN: set[str] = set()


def forget_warnings() -> None:
    """Let every warning be shown again (the CLI calls this at the start of each command)."""
    _SHOWN.clear()


def set_quiet(quiet: bool) -> None:
    _QUIET[0] = bool(quiet)


def is_quiet() -> bool:
    """True after ``set_quiet(True)`` (``-q``): warnings and progress are silenced."""
    return _QUIET[0]
