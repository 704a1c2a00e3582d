"""Atomic output: write to a temporary file beside the target, then rename.

An interrupted or failed run never leaves a partial output file.  ``-`` means
standard output.
"""

from __future__ import annotations

import os
import sys
import tempfile

from .errors import GeoanimError


def same_file(a: str, b: str) -> bool:
    try:
        return os.path.samefile(a, b)
    except OSError:
        return False


def write_bytes_atomic(path: str, data: bytes, *, inputs: tuple[str, ...] = ()) -> None:
    """Write ``data`` to ``path`` atomically (``-``: stdout). Refuses to overwrite an input."""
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
