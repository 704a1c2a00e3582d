"""CUBICSPLINE samplers for compact glTF output: keys chosen per channel, tangents fitted.

The glTF 2.0 CUBICSPLINE form (specification, Appendix C): the output holds
``(in-tangent, value, out-tangent)`` per key; between keys ``k`` and ``k+1`` at times ``t_k``,
``t_{k+1}`` (``td = t_{k+1} - t_k``, ``u`` the fraction of the interval) the value is the cubic
Hermite ``h00 v_k + h10 td b_k + h01 v_{k+1} + h11 td a_{k+1}`` with ``b_k`` the out-tangent of
key ``k`` and ``a_{k+1}`` the in-tangent of key ``k+1`` (units per second).  Rotations are
evaluated component-wise on the stored ``(x, y, z, w)`` and then normalized (three.js'
``GLTFCubicSplineQuaternionInterpolant``, the specification's note); key values are not
normalized before that.

Every segment has its own pair of tangents (the format stores in- and out-tangents apart), so a
segment is fitted alone, left to right: its first value is the previous segment's end (the
source's first value for the first key), its end value and its two tangents the least-squares fit
of the Hermite to the source frames it covers (the end value stored, then the tangents fitted
again to it).  Normalized integer outputs (rotations, ``c / 127`` or ``c / 32767``) hold tangents in
[-1, 1] per second only: a larger fitted tangent is clipped to that range before it is judged,
so what is checked is what is stored.  Keys are chosen greedily as for LINEAR
(:func:`linear_keys`: doubling and bisection), each segment judged against every source frame
it covers.
"""

from __future__ import annotations

import functools

import numpy as np

__all__ = ["hermite", "play_cubic", "fit_segment", "cubic_keys", "pack_cubic", "store_values",
           "store_tangents", "linear_keys"]

FLOAT, BYTE, SHORT = 5126, 5120, 5122
QUANT = {BYTE: 127.0, SHORT: 32767.0}
RIDGE = 1e-9
"""Weight pulling a segment's two fitted tangents towards the chord (so that a segment with one
frame or none between its keys has a unique fit: the straight line)."""


def hermite(v0, v1, m0, m1, u):
    """Cubic Hermite at fractions ``u`` (..., T) of segments with end values ``v0``, ``v1`` and end
    tangents ``m0``, ``m1`` already scaled by the interval (..., n): (..., T, n)."""
    u = np.asarray(u, dtype=np.float64)[..., None]
    u2 = u * u
    u3 = u2 * u
    h01 = -2.0 * u3 + 3.0 * u2
    h11 = u3 - u2
    h10 = h11 - u2 + u
    h00 = 1.0 - h01
    e = lambda x: np.asarray(x)[..., None, :]        # noqa: E731
    return h00 * e(v0) + h10 * e(m0) + h01 * e(v1) + h11 * e(m1)


def _normalize(x):
    n = np.sqrt(np.sum(x * x, axis=-1, keepdims=True))        # np.linalg.norm's arithmetic
    return x / np.maximum(n, 1e-300)


@functools.lru_cache(maxsize=4096)
def _fractions(T: int) -> np.ndarray:
    """``np.linspace(0, 1, T)[:, None]``, made once per ``T`` (read-only)."""
    u = np.linspace(0.0, 1.0, T)[:, None]
    u.flags.writeable = False
    return u


def play_cubic(kt, vals, tin, tout, xs, rotation: bool):
    """Values a runtime plays at times ``xs`` (T,) from CUBICSPLINE keys at times ``kt`` (K,)
    with values ``vals``, in-tangents ``tin`` and out-tangents ``tout`` (K, n), tangents per
    second; rotations normalized after the component-wise Hermite.  Times outside the keys take
    the first / last value (the specification's clamping)."""
    kt = np.asarray(kt, dtype=np.float64)
    xs = np.asarray(xs, dtype=np.float64)
    K = len(kt)
    if K == 1:
        out = np.repeat(vals[:1], len(xs), axis=0)
        return _normalize(out) if rotation else out
    i = np.clip(np.searchsorted(kt, xs, side="right") - 1, 0, K - 2)
    td = kt[i + 1] - kt[i]
    u = np.clip((xs - kt[i]) / np.where(td > 0, td, 1.0), 0.0, 1.0)
    u2 = u * u
    u3 = u2 * u
    h01 = (-2.0 * u3 + 3.0 * u2)[:, None]
    h11 = (u3 - u2)[:, None]
    h10 = h11 - u2[:, None] + u[:, None]
    out = ((1.0 - h01) * vals[i] + h10 * (td[:, None] * tout[i]) + h01 * vals[i + 1]
           + h11 * (td[:, None] * tin[i + 1]))
    return _normalize(out) if rotation else out


def store_tangents(m, ctype: int):
    """(stored, decoded) tangents per second ``m`` (..., n) in ``ctype``: float32, or normalized
    integers after clipping to [-1, 1]."""
    if ctype == FLOAT:
        st = np.asarray(m, dtype="<f4")
        return st, st.astype(np.float64)
    div = QUANT[ctype]
    st = np.round(np.clip(m, -1.0, 1.0) * div)
    return st, np.maximum(st / div, -1.0)


def store_values(v, rotation: bool, ctype: int):
    """(stored, decoded) key values ``v`` (..., n): rotations normalized first; float32, or
    normalized integers (``c / 127``, ``c / 32767``, decoded without normalisation: the runtime
    normalizes after the Hermite)."""
    v = np.asarray(v, dtype=np.float64)
    if rotation:
        v = _normalize(v)
    if ctype == FLOAT:
        st = np.asarray(v, dtype="<f4")
        return st, st.astype(np.float64)
    div = QUANT[ctype]
    st = np.round(np.minimum(np.maximum(v, -1.0), 1.0) * div)      # np.clip's values
    return st, np.maximum(st / div, -1.0)


def _basis(xs):
    td = float(xs[-1] - xs[0])
    u = (xs - xs[0]) / td
    u2 = u * u
    u3 = u2 * u
    h01 = -2.0 * u3 + 3.0 * u2
    h11 = u3 - u2
    return td, 1.0 - h01, h11 - u2 + u, h01, h11


def fit_segment(seg, v0, xs, rotation: bool, ctype: int, v1=None):
    """One segment's end value (``v1``, fitted when None), its two tangents (per second) and its
    worst error: ``(v1 stored, v1 decoded, m0, m1, err)``, everything as stored and decoded.

    ``seg`` (T, n): source values at times ``xs`` (T,), from the first key's frame to the last's
    inclusive; ``v0`` (n,): the decoded first value.  A free end value is the least-squares fit
    together with the tangents, then stored (:func:`store_values`) and the tangents fitted again
    to it.  Error: radians between unit quaternions for rotations, else the largest absolute
    component difference."""
    td, h00, h10, h01, h11 = _basis(xs)
    if v1 is None:
        B = np.stack([h01, h10, h11], axis=1)                        # (T, 3)
        r = seg - h00[:, None] * v0
        A = B.T @ B + RIDGE * np.eye(3)
        chord = seg[-1] - v0
        rhs = B.T @ r + RIDGE * np.stack([seg[-1], chord, chord])
        v1 = np.linalg.solve(A, rhs)[0]
    v1s, v1d = store_values(v1, rotation, ctype)
    r = seg - h00[:, None] * v0 - h01[:, None] * v1d                  # (T, n)
    chord = v1d - v0
    A = np.array([[h10 @ h10 + RIDGE, h10 @ h11], [h10 @ h11, h11 @ h11 + RIDGE]])
    rhs = np.stack([h10 @ r + RIDGE * chord, h11 @ r + RIDGE * chord])  # (2, n)
    M = np.linalg.solve(A, rhs)                                       # scaled by td
    _, m = store_tangents(M / td, ctype)
    val = r - h10[:, None] * (m[0] * td) - h11[:, None] * (m[1] * td)   # target - curve
    if rotation:
        curve = _normalize(seg - val)
        d = np.abs(np.sum(curve * seg, axis=-1))
        err = float(2.0 * np.arccos(np.clip(d, -1.0, 1.0)).max())
    else:
        err = float(np.abs(val).max())
    return v1s, v1d, m[0], m[1], err


def farthest_end(ok, a: int, F: int):
    """The key after ``a``: the end ``b`` in ``a+1 .. F-1`` found by doubling the step from ``a``
    while ``ok(b)``, then bisecting between the last end within and the first not (None when
    ``ok(a + 1)`` fails)."""
    if not ok(a + 1):
        return None
    lo, step, hi = a + 1, 1, None
    while True:                                   # doubling
        step *= 2
        b = min(a + step, F - 1)
        if b == lo:
            break
        if ok(b):
            lo = b
            if b == F - 1:
                break
        else:
            hi = b
            break
    while hi is not None and hi - lo > 1:         # bisection
        mid = (lo + hi) // 2
        if ok(mid):
            lo = mid
        else:
            hi = mid
    return lo


def cubic_keys(target, xs, rotation: bool, ctype: int, tol: float):
    """Greedy CUBICSPLINE keys of one channel: ``(keys, stored values, decoded values, tin,
    tout)`` (decoded tangents per second, (K, n)), or None when a segment between adjacent
    frames is not within ``tol``.

    ``target`` (F, n): source values at times ``xs`` (F,).  The first key stores the first
    source value; from each key ``a`` the next is the farthest frame ``b`` whose segment
    ``a..b`` (its end value fitted, :func:`fit_segment`) is within ``tol`` (doubling, then
    bisection)."""
    F = target.shape[0]
    n = target.shape[1]
    st0, d0 = store_values(target[0], rotation, ctype)
    keys, vst, vdec, tin, tout = [0], [st0], [d0], [np.zeros(n)], []
    a = 0
    while a < F - 1:
        fits = {}
        v0 = vdec[-1]

        def ok(b):
            if b not in fits:
                fits[b] = fit_segment(target[a:b + 1], v0, xs[a:b + 1], rotation, ctype)
            return fits[b][4] <= tol
        lo = farthest_end(ok, a, F)
        if lo is None:
            return None
        v1s, v1d, m0, m1, _ = fits[lo]
        keys.append(lo)
        vst.append(v1s)
        vdec.append(v1d)
        tout.append(m0)
        tin.append(m1)
        a = lo
    tout.append(np.zeros(n))
    return (np.asarray(keys, dtype=np.int64), np.stack(vst), np.stack(vdec), np.stack(tin),
            np.stack(tout))


def pack_cubic(stored_vals, tin, tout, ctype: int):
    """The output accessor's array (3K, n): ``(in-tangent, value, out-tangent)`` per key, in the
    stored type of ``stored_vals`` (K, n); tangents decoded per second (K, n) are stored as
    :func:`store_tangents`."""
    a, _ = store_tangents(tin, ctype)
    b, _ = store_tangents(tout, ctype)
    K, n = stored_vals.shape
    dt = "<f4" if ctype == FLOAT else ("<i1" if ctype == BYTE else "<i2")
    out = np.empty((K, 3, n), dtype=dt)
    out[:, 0], out[:, 1], out[:, 2] = a, stored_vals, b
    return np.ascontiguousarray(out.reshape(3 * K, n))


def _lin_err(seg, v0, v1, rotation: bool) -> float:
    """Worst error of the LINEAR segment ``v0 .. v1`` (unit rows for rotations: the larger of
    slerp and nlerp, shortest path) against ``seg`` (T, n) at evenly spaced fractions."""
    T = seg.shape[0]
    u = _fractions(T)
    if not rotation:
        return float(np.abs(v0 * (1 - u) + v1 * u - seg).max())
    d = min(1.0, max(-1.0, float(v0 @ v1)))
    if d < 0:
        return float("inf")
    nl = _normalize(v0 * (1 - u) + v1 * u)
    th = np.arccos(d)
    if th < 1e-6:
        sl = nl
    else:
        sl = (v0 * np.sin((1 - u) * th) + v1 * np.sin(u * th)) / np.sin(th)
    e = 0.0
    for c in (nl, sl):
        dd = np.abs(np.sum(c * seg, axis=-1))             # >= 0 (or NaN): only the cap at 1 acts
        e = max(e, float(2.0 * np.arccos(np.minimum(dd, 1.0)).max()))
    return e


def linear_keys(target, rotation: bool, ctype: int, tol: float, fit: bool = True):
    """Greedy LINEAR keys with fitted values: ``(keys, stored values, decoded values)`` or None.

    One key when the first stored value is within ``tol`` of every frame.  Else the first key stores the first source value; a segment from key ``a`` (its stored value) to
    frame ``b`` ends at the least-squares value over the frames it covers (normalized for
    rotations, then stored: :func:`store_values`, decoded rotations normalized as the LINEAR
    playback model does); from each key the next is the farthest ``b`` whose segment is within
    ``tol`` at every frame (doubling, then bisection).  ``fit=False``: every key stores the
    source's value at its frame."""
    F = target.shape[0]
    st0, d0 = store_values(target[0], rotation, ctype)
    if rotation:
        d0 = _normalize(d0)
    keys, vst, vdec = [0], [st0], [d0]
    if _lin_err(target, d0, d0, rotation) <= tol:          # constant channel: one key
        return np.asarray(keys, dtype=np.int64), np.stack(vst), np.stack(vdec)
    a = 0
    while a < F - 1:
        fits = {}
        v0 = vdec[-1]

        def ok(b):
            if b not in fits:
                seg = target[a:b + 1]
                u = _fractions(b - a + 1)
                v1 = (u * (seg - (1 - u) * v0)).sum(axis=0) / float((u * u).sum()) if fit else seg[-1]
                s1, d1 = store_values(v1, rotation, ctype)
                if rotation:
                    d1 = _normalize(d1)
                fits[b] = (s1, d1, _lin_err(seg, v0, d1, rotation))
            return fits[b][2] <= tol
        lo = farthest_end(ok, a, F)
        if lo is None:
            return None
        keys.append(lo)
        vst.append(fits[lo][0])
        vdec.append(fits[lo][1])
        a = lo
    return np.asarray(keys, dtype=np.int64), np.stack(vst), np.stack(vdec)
