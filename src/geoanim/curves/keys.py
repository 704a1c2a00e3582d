"""Key grids and segments: the checks, segment lookup and per-joint metric arrays every
interpolation method shares (quaternion conventions: ``docs/design.md``)."""

from __future__ import annotations

import numpy as np

from ..core import quaternion as qm
from ..errors import GeoanimError

SIDES = ("left", "right")
"""Metric side names by code: ``0`` left-invariant, ``1`` right-invariant."""


def check_keys(key_times, key_q, times):
    kt = np.asarray(key_times, dtype=np.float64)
    kq = np.asarray(key_q, dtype=np.float64)
    t = np.asarray(times, dtype=np.float64)
    if kt.ndim != 1 or kt.shape[0] < 1:
        raise GeoanimError(f"key times must be a non-empty 1-D array, got shape {kt.shape}")
    if kq.ndim != 3 or kq.shape[0] != kt.shape[0] or kq.shape[2] != 4:
        raise GeoanimError(f"key rotations have shape {kq.shape}, expected ({kt.shape[0]}, J, 4)")
    if t.ndim != 1:
        raise GeoanimError(f"query times must be a 1-D array, got shape {t.shape}")
    if not np.all(np.isfinite(kt)) or not np.all(np.isfinite(t)):
        raise GeoanimError("key or query times are not finite")
    if kt.shape[0] > 1 and not np.all(np.diff(kt) > 0):
        raise GeoanimError("key times must be strictly increasing")
    if not np.all(np.isfinite(kq)):
        raise GeoanimError("key rotations are not finite")
    n = np.linalg.norm(kq, axis=-1, keepdims=True)
    if np.any(n < 1e-12):
        raise GeoanimError("key rotations contain a zero quaternion")
    # keys that are unit to 1e-12 are kept bit for bit (so outputs pass exactly through them)
    return kt, np.where(np.abs(n - 1.0) < 1e-12, kq, kq / n), t


def segments(key_times, times):
    """Segment index and parameter of each query time.

    Parameters
    ----------
    key_times : (K,) strictly increasing seconds.
    times : (T,) seconds (clamped to ``[key_times[0], key_times[-1]]``).

    Returns
    -------
    seg : (T,) int64 in ``[0, max(K - 2, 0)]``; ``key_times[seg] <= t <=
        key_times[seg + 1]`` (``t`` equal to an inner key time gets the later
        segment with ``u = 0``; the last key time gets ``u = 1``).
    u : (T,) float64 in ``[0, 1]`` (all zero when ``K == 1``).
    """
    kt = np.asarray(key_times, dtype=np.float64)
    t = np.clip(np.asarray(times, dtype=np.float64), kt[0], kt[-1])
    K = kt.shape[0]
    if K == 1:
        return np.zeros(t.shape, dtype=np.int64), np.zeros(t.shape)
    seg = np.minimum(np.maximum(np.searchsorted(kt, t, side="right") - 1, 0), K - 2).astype(np.int64)
    t0 = kt[seg]
    u = (t - t0) / (kt[seg + 1] - t0)
    return seg, np.clip(u, 0.0, 1.0)


def align_next(kq):
    """Keys with each ``q[i + 1]`` flipped into ``q[i]``'s hemisphere (cumulative)."""
    return qm.make_continuous(kq, axis=0)


def finish_segments(out, kq, seg, u):
    """Exact keys at u == 0 / u == 1, unit norm, hemisphere-continuous in time."""
    K = kq.shape[0]
    n = np.linalg.norm(out, axis=-1, keepdims=True)
    out = np.where(np.abs(n - 1.0) < 1e-15, out, out / n)
    at0 = u == 0.0
    if np.any(at0):
        out[at0] = kq[seg[at0]]
    if K > 1:
        at1 = u == 1.0
        if np.any(at1):
            out[at1] = kq[seg[at1] + 1]
    return qm.make_continuous(out, axis=0)


def parse_side(s) -> int:
    """One metric side as its code: ``"left"``/``"l"``/``"0"``/``0`` -> 0,
    ``"right"``/``"r"``/``"1"``/``1`` -> 1."""
    if isinstance(s, str):
        t = s.strip().lower()
        if t in ("left", "l", "0"):
            return 0
        if t in ("right", "r", "1"):
            return 1
    elif s in (0, 1):
        return int(s)
    raise GeoanimError(f"metric side {s!r} is not 'left' or 'right'")


def side_array(side, shape) -> np.ndarray:
    """Metric sides as an int64 array of ``shape`` (0 = left, 1 = right).

    ``side`` may be ``"left"``/``"right"``, 0/1, or an array of either.
    """
    a = np.asarray(side)
    if a.dtype.kind in "USO":
        flat = a.reshape(-1)
        out = np.empty(flat.shape, dtype=np.int64)
        for i, s in enumerate(flat):
            out[i] = parse_side(str(s))
        a = out.reshape(a.shape)
    else:
        if a.dtype.kind == "b":
            a = a.astype(np.int64)
        if a.size and not np.all((a == 0) | (a == 1)):
            raise GeoanimError("metric side must be 0 (left) or 1 (right)")
        a = a.astype(np.int64)
    try:
        return np.broadcast_to(a, shape).astype(np.int64)
    except ValueError:
        raise GeoanimError(f"metric sides of shape {a.shape} do not match {shape}") from None


def metric_array(x, name, shape):
    try:
        a = np.asarray(x, dtype=np.float64)
    except (TypeError, ValueError):
        raise GeoanimError(f"metric parameter {name} is not numeric") from None
    if not np.all(np.isfinite(a)) or np.any(a <= 0):
        raise GeoanimError(f"metric parameter {name} must be finite and > 0")
    try:
        return np.broadcast_to(a, shape).astype(np.float64)
    except ValueError:
        raise GeoanimError(f"metric parameter {name} of shape {a.shape} does not match {shape}") from None
