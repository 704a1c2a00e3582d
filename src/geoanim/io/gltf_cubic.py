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

__all__ = ["hermite", "play_cubic", "fit_segment", "fit_segments", "cubic_keys", "cubic_keys_many",
           "cubic_keys_reference", "pack_cubic", "store_values", "store_tangents", "linear_keys",
           "linear_keys_many", "linear_keys_reference"]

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


# -- batched CUBICSPLINE segment fits ---------------------------------------------------------

def _store_many(v, fl, div, tangent: bool, rotation: bool = False):
    """(stored, decoded) of :func:`store_values` (``tangent`` False) or :func:`store_tangents`
    on rows ``v`` (N, ..., n) of candidates whose output is float32 where ``fl`` (N,), else
    normalized integers ``c / div`` (N,): both forms computed elementwise and picked per row
    (float32 ones held as float64, exact)."""
    if rotation:
        v = _normalize(v)
    ex = (slice(None),) + (None,) * (v.ndim - 1)
    fl, div = fl[ex], div[ex]
    st = dec = None
    if fl.any():
        st = v.astype("<f4").astype(np.float64)
        dec = st
    if not fl.all():
        c = np.clip(v, -1.0, 1.0) if tangent else np.minimum(np.maximum(v, -1.0), 1.0)
        si = np.round(c * div)
        di = np.maximum(si / div, -1.0)
        st = si if st is None else np.where(fl, st, si)
        dec = di if dec is None else np.where(fl, dec, di)
    return st, dec


def fit_segments(seg, v0, xs, rotation: bool, fl, div):
    """:func:`fit_segment` (end value fitted) of N segments of one length T at once: ``seg``
    (N, T, n), ``v0`` (N, n), ``xs`` (N, T); ``fl`` (N,) float32 outputs, else normalized integers
    ``c / div`` (N,).  Returns ``(err (N,), v1 stored, v1 decoded, m0, m1)`` (N, n), stored float32
    values as float64.  The same operations on the same operands: the products of the basis are
    stacked ``np.matmul`` calls (NumPy calls the same BLAS routine on every matrix with the same
    shapes and strides: syrk for ``B.T @ B``, gemm, gemv and dot), the solves stacked
    ``np.linalg.solve`` (LAPACK's gesv per matrix), the rest elementwise or reductions over the
    same axes; so every result has the bits :func:`fit_segment` gives."""
    N = seg.shape[0]
    td = xs[:, -1] - xs[:, 0]
    u = (xs - xs[:, :1]) / td[:, None]
    u2 = u * u
    u3 = u2 * u
    h01 = -2.0 * u3 + 3.0 * u2
    h11 = u3 - u2
    h00 = 1.0 - h01
    h10 = h11 - u2 + u
    B = np.stack([h01, h10, h11], axis=2)                                  # (N, T, 3)
    Bt = B.transpose(0, 2, 1)
    r = seg - h00[:, :, None] * v0[:, None, :]
    A = np.matmul(Bt, B) + RIDGE * np.eye(3)
    last = seg[:, -1]
    chord = last - v0
    rhs = np.matmul(Bt, r) + RIDGE * np.stack([last, chord, chord], axis=1)
    v1 = np.linalg.solve(A, rhs)[:, 0]
    v1s, v1d = _store_many(v1, fl, div, False, rotation)
    r = seg - h00[:, :, None] * v0[:, None, :] - h01[:, :, None] * v1d[:, None, :]
    chord = v1d - v0
    a10, a11 = h10[:, None, :], h11[:, None, :]
    d00 = np.matmul(a10, h10[:, :, None])[:, 0, 0]
    d01 = np.matmul(a10, h11[:, :, None])[:, 0, 0]
    d11 = np.matmul(a11, h11[:, :, None])[:, 0, 0]
    A2 = np.empty((N, 2, 2))
    A2[:, 0, 0] = d00 + RIDGE
    A2[:, 0, 1] = d01
    A2[:, 1, 0] = d01
    A2[:, 1, 1] = d11 + RIDGE
    rhs2 = np.stack([np.matmul(a10, r)[:, 0] + RIDGE * chord, np.matmul(a11, r)[:, 0] + RIDGE * chord], axis=1)
    M = np.linalg.solve(A2, rhs2)                                           # (N, 2, n), scaled by td
    _, m = _store_many(M / td[:, None, None], fl, div, True)
    m0, m1 = m[:, 0], m[:, 1]
    val = (r - h10[:, :, None] * (m0 * td[:, None])[:, None, :]
           - h11[:, :, None] * (m1 * td[:, None])[:, None, :])
    if rotation:
        curve = _normalize(seg - val)
        d = np.abs(np.sum(curve * seg, axis=-1))
        err = (2.0 * np.arccos(np.clip(d, -1.0, 1.0))).max(axis=1)
    else:
        err = np.abs(val).max(axis=(1, 2))
    return err, v1s, v1d, m0, m1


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
    bisection).  The search runs in :func:`cubic_keys_many` (candidate segments fitted in
    batches); its result is that of :func:`cubic_keys_reference`."""
    return cubic_keys_many([(target, xs, rotation, ctype, tol)])[0]


def cubic_keys_many(problems) -> list:
    """:func:`cubic_keys` of every ``(target, xs, rotation, ctype, tol)`` in ``problems``: the
    searches advance together (:func:`_lockstep`), every round's candidate segments fitted at
    once, those of one length and kind (rotations or not) in one :func:`fit_segments` call."""
    out = [None] * len(problems)
    group = []
    for k, (tg, xs, rot, ctype, tol) in enumerate(problems):
        tg = np.asarray(tg, dtype=np.float64)
        if tg.shape[0] < 2:
            out[k] = cubic_keys_reference(tg, xs, rot, ctype, tol)
        else:
            group.append((k, tg, np.asarray(xs, dtype=np.float64), bool(rot), ctype, float(tol)))
    if not group:
        return out
    L = len(group)
    n = 4
    Fs = np.array([t[1].shape[0] for t in group], dtype=np.intp)
    isrot = np.array([t[3] for t in group], dtype=bool)
    off = np.zeros(L, dtype=np.intp)
    allv, allx = {}, {}
    for rot in (True, False):
        sel = np.flatnonzero(isrot == rot)
        if len(sel):
            off[sel] = np.concatenate([[0], np.cumsum(Fs[sel])[:-1]])
            allv[rot] = np.concatenate([group[i][1] for i in sel])                # (frames, n)
            allx[rot] = np.concatenate([group[i][2] for i in sel])
    tol = np.array([t[5] for t in group])
    fl = np.array([t[4] == FLOAT for t in group], dtype=bool)
    div = np.array([QUANT.get(t[4], 1.0) for t in group])
    first = [store_values(t[1][0], t[3], t[4]) for t in group]
    V0 = np.zeros((L, n))
    for i, (_, d0) in enumerate(first):
        V0[i, :len(d0)] = d0

    def judge(g, A, B, V0g):
        N = len(g)
        err = np.zeros(N)
        dec = np.zeros((N, n))
        pay = np.zeros((N, 3 * n))
        T = B - A + 1
        r = isrot[g]
        for rot in (True, False):
            m = 4 if rot else 3
            for t in np.unique(T[r == rot]).tolist():
                sel = np.flatnonzero((r == rot) & (T == t))
                gs = g[sel]
                idx = (off[gs] + A[sel])[:, None] + np.arange(t)
                e, v1s, v1d, m0, m1 = fit_segments(allv[rot][idx], V0g[sel, :m], allx[rot][idx], rot,
                                                   fl[gs], div[gs])
                err[sel] = e
                dec[sel, :m] = v1d
                pay[sel, :m] = v1s
                pay[sel, n:n + m] = m0
                pay[sel, 2 * n:2 * n + m] = m1
        return err, dec, pay

    for (k, tg, _, rot, ctype, _), (st0, _), r in zip(group, first, _lockstep(Fs, V0, tol, judge, 3 * n)):
        if r is None:
            continue
        keys, dec, pay = r
        m = tg.shape[1]
        vst = pay[:, :m].copy()
        vst[0] = st0
        z = np.zeros((1, m))
        out[k] = (keys, vst.astype("<f4") if ctype == FLOAT else vst, dec[:, :m].copy(),
                  np.concatenate([z, pay[1:, 2 * n:2 * n + m]]), np.concatenate([pay[1:, n:n + m], z]))
    return out


def cubic_keys_reference(target, xs, rotation: bool, ctype: int, tol: float):
    """:func:`cubic_keys` fitting one candidate segment per call (:func:`fit_segment`; the
    reference the batched search is tested against bit for bit).

    Greedy CUBICSPLINE keys of one channel: ``(keys, stored values, decoded values, tin,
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

    One key when the first stored value is within ``tol`` of every frame.  Else the first key
    stores the first source value; a segment from key ``a`` (its stored value) to frame ``b`` ends
    at the least-squares value over the frames it covers (normalized for rotations, then stored:
    :func:`store_values`, decoded rotations normalized as the LINEAR playback model does); from
    each key the next is the farthest ``b`` whose segment is within ``tol`` at every frame
    (doubling, then bisection).  ``fit=False``: every key stores the source's value at its frame.

    The search runs in :func:`linear_keys_many` (candidate segments judged in batches); its
    result is that of :func:`linear_keys_reference`, which judges one segment at a time."""
    return linear_keys_many([(target, rotation, ctype, tol, fit)])[0]


def linear_keys_reference(target, rotation: bool, ctype: int, tol: float, fit: bool = True):
    """:func:`linear_keys` judging one candidate segment per call (the reference the batched
    search is tested against bit for bit)."""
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


# -- the batched LINEAR key search ------------------------------------------------------------

_UTAB = 64
"""Segments of up to this many frames take their fractions from one table."""


@functools.lru_cache(maxsize=4096)
def _uu(T: int) -> float:
    """``float((u * u).sum())`` of ``u = _fractions(T)`` (the fitted end value's denominator)."""
    u = _fractions(T)
    return float((u * u).sum())


@functools.lru_cache(maxsize=1)
def _utable():
    """(fractions (``_UTAB + 1``, ``_UTAB``): row ``T`` is ``_fractions(T)`` padded with zeros,
    denominators ``_uu(T)`` per row)."""
    tab = np.zeros((_UTAB + 1, _UTAB))
    uu = np.ones(_UTAB + 1)
    for T in range(1, _UTAB + 1):
        tab[T, :T] = _fractions(T)[:, 0]
        uu[T] = _uu(T)
    tab.flags.writeable = False
    uu.flags.writeable = False
    return tab, uu


def _search(a: int, F: int, known: dict):
    """:func:`farthest_end` from ``a`` replayed on the judged ends ``known`` (``{b: (ok, ...)}``):
    ``(b, lo, hi)`` with ``b`` the next end to judge (``lo`` / ``hi`` the farthest end known
    within and the nearest known not, or None), or ``(None, key, None)`` when the search is over
    (``key`` None: ``a + 1`` is not within)."""
    r = known.get(a + 1)
    if r is None:
        return a + 1, None, None
    if not r[0]:
        return None, None, None
    lo, step, hi = a + 1, 1, None
    while True:                                   # doubling
        step *= 2
        b = min(a + step, F - 1)
        if b == lo:
            break
        r = known.get(b)
        if r is None:
            return b, lo, None
        if r[0]:
            lo = b
            if b == F - 1:
                break
        else:
            hi = b
            break
    while hi is not None and hi - lo > 1:         # bisection
        mid = (lo + hi) // 2
        r = known.get(mid)
        if r is None:
            return mid, lo, hi
        if r[0]:
            lo = mid
        else:
            hi = mid
    return None, lo, None


def _unit(x):
    """:func:`_normalize` of component-major values ``x`` (4, ...): the same sum
    (``((x0² + x1²) + x2²) + x3²``, NumPy's order over a last axis of four) and division."""
    sq = x * x
    n = np.sqrt(((sq[0] + sq[1]) + sq[2]) + sq[3])
    return x / np.maximum(n, 1e-300)


def _judge(allv, A, B, V0, fit, fl, div, rot: bool):
    """``(error, stored, decoded)`` of candidate LINEAR segments ``A[i] .. B[i]`` (frame indices into
    ``allv`` (n, frames), the targets of every search one after the other, component-major) from
    decoded values ``V0`` (N, n): the arithmetic of :func:`linear_keys_reference` on every
    candidate at once.  Arrays are (component, frame of the segment, candidate), rows padded to
    the longest segment; every value is computed by the same operations on the same operands
    (sums over frames in order, the padding adding -0.0; sums over components as NumPy's), so
    the results have the same bits.  ``fit``: fitted end values (else the source's); ``fl``:
    float32 values (else normalized integers ``c / div``).  Stored and decoded values are (N, n), float32 ones as float64 (exact)."""
    T = B - A + 1
    N, Tm = len(B), int(T.max())
    tab, uu = _utable()
    if Tm <= _UTAB:
        U = np.ascontiguousarray(tab[T, :Tm].T)                            # (Tm, N)
        UU = uu[T]
    else:
        U = np.zeros((Tm, N))
        UU = np.empty(N)
        for i, t in enumerate(T.tolist()):
            U[:t, i] = tab[t, :t] if t <= _UTAB else _fractions(t)[:, 0]
            UU[i] = _uu(t)
    steps = np.arange(Tm)[:, None]
    mask = steps < T[None, :]                                               # (Tm, N)
    seg = allv[:, np.minimum(A[None, :] + steps, B[None, :])]               # (n, Tm, N)
    W = 1 - U
    v0 = np.ascontiguousarray(V0.T)[:, None, :]                             # (n, 1, N)
    V1 = allv[:, B]                                                         # the source's value
    if fit.any():
        x = U * (seg - W * v0)
        x[:, ~mask] = -0.0                                   # x + (-0.0) is x: padding adds nothing
        V1 = np.where(fit, x.sum(axis=1) / UU, V1)
    if rot:
        V1 = _unit(V1)
    st = dec = None
    if fl.any():
        st = V1.astype("<f4").astype(np.float64)
        dec = st
    if not fl.all():
        si = np.round(np.minimum(np.maximum(V1, -1.0), 1.0) * div)
        di = np.maximum(si / div, -1.0)
        st = si if st is None else np.where(fl, st, si)
        dec = di if dec is None else np.where(fl, dec, di)
    if rot:
        dec = _unit(dec)
    D = dec[:, None, :]
    if not rot:
        e = np.abs(v0 * W + D * U - seg)
        err = np.where(mask, e, 0.0).max(axis=(0, 1))
    else:
        rows = np.ascontiguousarray(dec.T)
        d = np.matmul(V0[:, None, :], rows[:, :, None])[:, 0, 0]           # v0 @ v1 per row
        d = np.where(d > -1.0, d, -1.0)                    # max(-1.0, d), min(1.0, d) as Python's
        d = np.where(d < 1.0, d, 1.0)
        nl = _unit(v0 * W + D * U)
        th = np.arccos(d)
        with np.errstate(divide="ignore", invalid="ignore"):     # rows with small angles: nlerp
            sl = (v0 * np.sin(W * th) + D * np.sin(U * th)) / np.sin(th)
        sl = np.where(th < 1e-6, nl, sl)
        errs = []
        for c in (nl, sl):
            p = c * seg
            dd = np.abs(((p[0] + p[1]) + p[2]) + p[3])
            ec = 2.0 * np.arccos(np.minimum(dd, 1.0))
            errs.append(np.where(mask, ec, 0.0).max(axis=0))
        e1 = np.where(errs[0] > 0.0, errs[0], 0.0)          # max(max(0.0, e_nl), e_sl) as Python's
        err = np.where(errs[1] > e1, errs[1], e1)
        err = np.where(d < 0, np.inf, err)
    return err, st.T, dec.T


def _wanted(a: int, F: int, width: int, known: dict, b: int, lo, hi) -> list:
    """The ends judged next when the search from ``a`` asks for ``b`` (:func:`_search`): every
    end up to ``width`` frames on, within a short bisection interval every end in it, else ``b``
    alone."""
    if b - a <= width:
        return [e for e in range(a + 1, min(a + width, F - 1) + 1) if e not in known]
    if hi is not None and hi - lo <= 17:
        return [e for e in range(lo + 1, hi) if e not in known]
    return [b]


def _resolve(okm, K, kmax):
    """:func:`farthest_end` of many searches at once on windows of judged ends: ``okm[i, k]``
    whether the segment ``a_i .. a_i + k`` is within (``k = 1 .. K[i]``), ``kmax[i]`` the last
    end's offset.  Returns ``(status, lo)``: status 0 the key at offset ``lo``, 1 no key (``k = 1``
    fails), 2 the search leaves the window (judged further one end at a time)."""
    L = okm.shape[0]
    ar = np.arange(L)
    lo = np.ones(L, dtype=np.intp)
    hi = np.zeros(L, dtype=np.intp)
    status = np.where(okm[:, 1], 0, 1)
    run = okm[:, 1].copy()
    bis = np.zeros(L, dtype=bool)
    step = 1
    top = okm.shape[1] - 1
    while run.any():                              # doubling
        step *= 2
        b = np.minimum(step, kmax)
        run &= b != lo
        out = run & (b > K)
        status[out] = 2
        run &= ~out
        q = okm[ar, np.minimum(b, top)]
        up = run & q
        lo = np.where(up, b, lo)
        run &= ~(up & (b == kmax))
        down = run & ~q
        hi = np.where(down, b, hi)
        bis |= down
        run &= q
    while True:                                   # bisection
        m = bis & (hi - lo > 1)
        if not m.any():
            break
        mid = (lo + hi) // 2
        q = okm[ar, np.minimum(mid, top)]
        lo = np.where(m & q, mid, lo)
        hi = np.where(m & ~q, mid, hi)
    return status, lo


def linear_keys_many(problems) -> list:
    """:func:`linear_keys` of every ``(target, rotation, ctype, tol, fit)`` in ``problems``.

    The searches advance together (:func:`_lockstep`): every round each search judges the
    segments from its key to each of the next ``width`` frames in one batch (:func:`_judge`, one
    call for the rotations and one for the others; ``width`` about twice its last segment, 4 to
    32 frames), then takes the end :func:`farthest_end` would (:func:`_resolve`); a search that
    leaves its window goes on judging the ends the doubling and bisection ask for
    (:func:`_search`, :func:`_wanted`) until its key is found."""
    out = [None] * len(problems)
    todo = []
    for k, (tg, rot, ctype, tol, fit) in enumerate(problems):
        tg = np.asarray(tg, dtype=np.float64)
        st0, d0 = store_values(tg[0], rot, ctype)
        if rot:
            d0 = _normalize(d0)
        if tg.shape[0] < 2 or _lin_err(tg, d0, d0, rot) <= tol:    # constant channel: one key
            out[k] = (np.zeros(1, dtype=np.int64), np.stack([st0]), np.stack([d0]))
        else:
            todo.append((k, tg, bool(rot), ctype, float(tol), bool(fit), st0, d0))
    if todo:
        for (k, *_), res in zip(todo, _search_all(todo)):
            out[k] = res
    return out


def _lockstep(Fs, V0, tol, judge, P: int) -> list:
    """:func:`farthest_end` searches of many lanes advancing together, one key per round.

    Lane ``i`` has ``Fs[i]`` frames (two or more), its first key at frame 0 with state ``V0[i]``
    (the decoded value the next segment starts from) and tolerance ``tol[i]``.
    ``judge(g, A, B, V0g)`` gives ``(error (N,), state (N, n), payload (N, P))`` of the candidate
    segments ``A[k] .. B[k]`` (the lane's own frames) of lanes ``g`` from states ``V0g``; a
    segment is within when its error is at most the lane's tolerance.  Every round each lane
    judges the segments from its key to each of the next ``width`` frames in one batch (``width``
    about twice its last segment, 4 to 32 frames) and takes the end :func:`farthest_end` would
    (:func:`_resolve`); a lane whose search leaves its window goes on judging the ends the
    doubling and bisection ask for (:func:`_search`, :func:`_wanted`) until its key is found.
    Returns per lane None (no segment from some key is within) or ``(keys, states (K, n),
    payloads (K, P))`` (row 0 of the payloads unused)."""
    L = len(Fs)
    n = V0.shape[1]
    Fm = int(Fs.max())
    keys = np.zeros((L, Fm), dtype=np.int64)
    vdec = np.zeros((L, Fm, n))
    vdec[:, 0] = V0
    vpay = np.zeros((L, Fm, P))
    cnt = np.ones(L, dtype=np.intp)
    a = np.zeros(L, dtype=np.intp)
    width = np.full(L, 4, dtype=np.intp)
    V0 = np.array(V0, dtype=np.float64)
    live = np.ones(L, dtype=bool)
    failed = np.zeros(L, dtype=bool)
    slow = {}                                  # lane: ends judged from its key (left its window)

    def run(g, A, B):
        err, dec, pay = judge(g, A, B, V0[g])
        return err <= tol[g], dec, pay

    def commit(i, lo, dec, pay):               # lanes i (array) take keys at a + lo
        c = cnt[i]
        keys[i, c] = a[i] + lo
        vdec[i, c] = dec
        vpay[i, c] = pay
        V0[i] = dec
        cnt[i] = c + 1
        width[i] = np.minimum(np.maximum(2 * lo, 4), 32)
        a[i] += lo
        live[i] &= a[i] < Fs[i] - 1

    while live.any():
        act = np.flatnonzero(live)
        if slow:
            act = act[~np.isin(act, list(slow))]
        if len(act):
            kmax = Fs[act] - 1 - a[act]
            K = np.minimum(width[act], kmax)
            N = int(K.sum())
            li = np.repeat(np.arange(len(act)), K)
            first = np.cumsum(K) - K
            kk = np.arange(N) - first[li] + 1
            g = act[li]
            ok, dec, pay = run(g, a[g], a[g] + kk)
            okm = np.zeros((len(act), int(K.max()) + 1), dtype=bool)
            okm[li, kk] = ok
            status, lo = _resolve(okm, K, kmax)
            sel = status == 0
            if sel.any():
                rows = (first + lo - 1)[sel]
                commit(act[sel], lo[sel], dec[rows], pay[rows])
            bad = status == 1
            failed[act[bad]] = True
            live[act[bad]] = False
            for p in np.flatnonzero(status == 2).tolist():
                i = int(act[p])
                base, r0 = int(a[i]), int(first[p])
                slow[i] = {base + k: (bool(ok[r0 + k - 1]), dec[r0 + k - 1], pay[r0 + k - 1])
                           for k in range(1, int(K[p]) + 1)}
        if slow:
            cl, cb = [], []
            for i in list(slow):
                known = slow[i]
                b, lo, hi = _search(int(a[i]), int(Fs[i]), known)
                if b is None:                            # the window's first end was within
                    r = known[lo]
                    del slow[i]
                    commit(np.array([i]), np.array([lo - int(a[i])]), r[1][None], r[2][None])
                    continue
                for e in _wanted(int(a[i]), int(Fs[i]), int(width[i]), known, b, lo, hi):
                    cl.append(i)
                    cb.append(e)
            if cl:
                g = np.asarray(cl, dtype=np.intp)
                ok, dec, pay = run(g, a[g], np.asarray(cb, dtype=np.intp))
                okl = ok.tolist()
                for r, (i, e) in enumerate(zip(cl, cb)):
                    slow[i][e] = (okl[r], dec[r], pay[r])
    res = []
    for i in range(L):
        c = int(cnt[i])
        res.append(None if failed[i] else (keys[i, :c].copy(), vdec[i, :c], vpay[i, :c]))
    return res


def _search_all(group) -> list:
    """:func:`linear_keys_many`'s searches (each not constant, two frames or more), run by
    :func:`_lockstep` with :func:`_judge` (one call for the rotations and one for the others)."""
    L = len(group)
    Fs = np.array([t[1].shape[0] for t in group], dtype=np.intp)
    isrot = np.array([t[2] for t in group], dtype=bool)
    off = np.zeros(L, dtype=np.intp)
    allv = {}
    for rot in (True, False):
        sel = np.flatnonzero(isrot == rot)
        if len(sel):
            off[sel] = np.concatenate([[0], np.cumsum(Fs[sel])[:-1]])
            allv[rot] = np.ascontiguousarray(np.concatenate([group[i][1] for i in sel]).T)  # (n, frames)
    tol = np.array([t[4] for t in group])
    fit = np.array([t[5] for t in group], dtype=bool)
    fl = np.array([t[3] == FLOAT for t in group], dtype=bool)
    div = np.array([QUANT.get(t[3], 1.0) for t in group])
    n = 4                                            # values of other channels: the first three
    V0 = np.zeros((L, n))
    for i, t in enumerate(group):
        V0[i, :len(t[7])] = t[7]

    def judge(g, A, B, V0g):
        N = len(g)
        err = np.zeros(N)
        st = np.zeros((N, n))
        dec = np.zeros((N, n))
        r = isrot[g]
        for rot, sel in ((True, np.flatnonzero(r)), (False, np.flatnonzero(~r))):
            if len(sel):
                gs = g[sel]
                m = 4 if rot else 3
                e, s1, d1 = _judge(allv[rot], off[gs] + A[sel], off[gs] + B[sel], V0g[sel, :m],
                                   fit[gs], fl[gs], div[gs], rot)
                err[sel] = e
                st[sel, :m] = s1
                dec[sel, :m] = d1
        return err, dec, st

    res = []
    for t, r in zip(group, _lockstep(Fs, V0, tol, judge, n)):
        if r is None:
            res.append(None)
            continue
        k, dec, st = r
        m = t[1].shape[1]
        st = st[:, :m].copy()
        st[0] = t[6]                                 # the first key: the source's first value
        res.append((k, st.astype("<f4") if t[3] == FLOAT else st, dec[:, :m].copy()))
    return res
