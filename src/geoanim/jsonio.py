"""JSON from Python and NumPy values: the one place that decides how numbers, arrays and
values JSON cannot hold are written (the container's ``XTRA`` section, the command line's
one-line JSON output)."""

from __future__ import annotations

import json
import math

import numpy as np

__all__ = ["json_ready", "DROP", "dumps_line"]


class _Drop:
    """Marker of a value :func:`json_ready` leaves out."""

    def __repr__(self) -> str:
        return "DROP"


DROP = _Drop()
"""What :func:`json_ready` returns for a value it leaves out."""


def json_ready(x):
    """A JSON-ready copy of ``x``: NumPy arrays and scalars become lists and Python
    numbers, dict keys strings; non-finite floats and values JSON cannot hold are left
    out (dict entries and list items; :data:`DROP` for ``x`` itself)."""
    if isinstance(x, dict):
        out = {}
        for k, v in x.items():
            v2 = json_ready(v)
            if v2 is not DROP:
                out[str(k)] = v2
        return out
    if isinstance(x, (list, tuple)):
        return [v for v in (json_ready(e) for e in x) if v is not DROP]
    if isinstance(x, np.ndarray):
        return json_ready(x.tolist())
    if isinstance(x, (bool, np.bool_)):
        return bool(x)
    if isinstance(x, (int, np.integer)):
        return int(x)
    if isinstance(x, (float, np.floating)):
        return float(x) if math.isfinite(float(x)) else DROP
    if isinstance(x, str) or x is None:
        return x
    return DROP


def _default(o):
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, (set, frozenset, tuple)):
        return list(o)
    if isinstance(o, bytes):
        return o.hex()
    return str(o)


def _finite(o):
    """NaN and infinities become null (strict JSON)."""
    if isinstance(o, float):
        return o if o == o and o not in (float("inf"), float("-inf")) else None
    if isinstance(o, dict):
        return {k: _finite(v) for k, v in o.items()}
    if isinstance(o, (list, tuple)):
        return [_finite(v) for v in o]
    return o


def dumps_line(obj) -> str:
    """One line of strict JSON: NumPy values converted, sets and tuples as lists, bytes as
    hex, other unknown values as their ``str``; NaN and infinities as null."""
    return json.dumps(_finite(json.loads(json.dumps(obj, default=_default))), allow_nan=False,
                      separators=(",", ":"))
