"""Sets of integer indices (key frames, segment numbers) as sorted arrays.

The values are NumPy's (``np.unique``, ``np.union1d``, ``np.setdiff1d`` on integer arrays);
NumPy 2's plain ``np.unique`` imports ``numpy.ma`` on its first call, which is 8 ms of a small
clip's whole encode, so the encoder's index sets are formed here instead.
"""

from __future__ import annotations

import numpy as np

__all__ = ["unique", "union", "others"]


def unique(a) -> np.ndarray:
    """The sorted distinct values of the integer array ``a`` (flattened), as ``np.unique(a)``."""
    s = np.array(a, copy=True).ravel()
    s.sort()
    if s.size < 2:
        return s
    keep = np.empty(s.shape, dtype=bool)
    keep[0] = True
    np.not_equal(s[1:], s[:-1], out=keep[1:])
    return s[keep]


def union(a, b) -> np.ndarray:
    """``np.union1d(a, b)``: the sorted distinct values of both."""
    return unique(np.concatenate((np.ravel(a), np.ravel(b))))


def others(n: int, a) -> np.ndarray:
    """``np.setdiff1d(np.arange(n), a)`` for indices ``a`` in ``[0, n)``: the indices below
    ``n`` that are not in ``a``, sorted."""
    m = np.ones(int(n), dtype=bool)
    m[np.asarray(a, dtype=np.int64)] = False
    return np.flatnonzero(m)
