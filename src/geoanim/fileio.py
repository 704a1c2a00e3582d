"""Atomic output: write to a temporary file beside the target, then rename.

An interrupted or failed run never leaves a partial output file.  ``-`` means
standard output.  Once :func:`request_stop` has recorded a stop signal, no
output is committed any more: :func:`write_bytes_atomic` raises
:class:`Interrupted` instead, even where the signal handler's own exception
was lost (Python drops an exception raised while a finalizer runs).
"""

from __future__ import annotations

import os
import sys
import tempfile

from .errors import GeoanimError


class Interrupted(BaseException):
    """A stop signal was recorded: raised instead of committing an output.

    A ``BaseException``, like ``KeyboardInterrupt``, so that handlers of
    ordinary errors do not catch it."""

    def __init__(self, signum: int):
        super().__init__(signum)
        self.signum = signum


_STOP: list[int | None] = [None]


def request_stop(signum: int) -> None:
    """Record that signal ``signum`` asked the process to stop."""
    _STOP[0] = int(signum)


def clear_stop() -> None:
    _STOP[0] = None


def stop_requested() -> int | None:
    """The signal recorded by :func:`request_stop`, or ``None``."""
    return _STOP[0]


def _check_stop() -> None:
    if _STOP[0] is not None:
        raise Interrupted(_STOP[0])


def same_file(a: str, b: str) -> bool:
    try:
        return os.path.samefile(a, b)
    except OSError:
        return False


def write_bytes_atomic(path: str, data: bytes, *, inputs: tuple[str, ...] = ()) -> None:
    """Write ``data`` to ``path`` atomically (``-``: stdout). Refuses to overwrite an input."""
    _check_stop()
    if path == "-":
        sys.stdout.buffer.write(data)
        sys.stdout.buffer.flush()
        return
    for src in inputs:
        if src != "-" and same_file(src, path):
            raise GeoanimError("refusing to write the output over its own input", path)
    folder = os.path.dirname(os.path.abspath(path))
    if not os.path.isdir(folder):
        raise GeoanimError("output folder does not exist", path)
    fd, tmp = tempfile.mkstemp(prefix=".geoanim-", suffix=".tmp", dir=folder)
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
        os.chmod(tmp, 0o644)
        _check_stop()
        os.replace(tmp, path)
    except BaseException:
        try:
            os.unlink(tmp)
        except OSError:
            pass
        raise


def read_bytes(path: str, limit: int = 1 << 31) -> bytes:
    """Read a whole input file (``-``: stdin) with a size limit."""
    try:
        if path == "-":
            data = sys.stdin.buffer.read(limit + 1)
        else:
            if os.path.isdir(path):
                raise GeoanimError("is a folder, not a file", path)
            with open(path, "rb") as f:
                data = f.read(limit + 1)
    except FileNotFoundError:
        raise GeoanimError("no such file", path) from None
    except PermissionError:
        raise GeoanimError("permission denied", path) from None
    except IsADirectoryError:
        raise GeoanimError("is a folder, not a file", path) from None
    if len(data) > limit:
        raise GeoanimError(f"file larger than {limit} bytes", path)
    return data
