"""The exponential of a symmetric-top metric in closed form (``docs/format.md`` §5).

An invariant metric with inertia ``diag(1, beta, gamma)`` is a *symmetric top* when two of the
three inertias are equal (``beta == gamma``, ``gamma == 1`` or ``beta == 1``).  Its geodesic
from the identity with body velocity ``u`` is ``G(u) = expq(M / I_perp) ⊗ expq(w e_d)``, with
``M = diag(1, beta, gamma) u`` the body angular momentum, ``d`` the distinct axis and
``w = (1/I_d - 1/I_perp) M_d``.  Version-3 containers store only such metrics, so decoding
needs no iteration.  Every function here is batched over leading axes and follows the
formulas of the specification operation by operation.
"""

from __future__ import annotations

import os

import numpy as np

SMALL_ANGLE = 1e-3
"""Below this rotation angle :func:`expq` uses its Taylor series (``docs/format.md`` §5)."""


def is_symmetric(beta, gamma) -> np.ndarray:
    """True where ``(1, beta, gamma)`` has two equal entries (exact comparison)."""
    b = np.asarray(beta, dtype=np.float64)
    g = np.asarray(gamma, dtype=np.float64)
    return (b == g) | (g == 1.0) | (b == 1.0)


def expq(x: np.ndarray) -> np.ndarray:
    """Rotation vectors ``(..., 3)`` -> unit quaternions ``(..., 4)`` (w, x, y, z)."""
    x = np.asarray(x, dtype=np.float64)
    th2 = x[..., 0] * x[..., 0] + x[..., 1] * x[..., 1] + x[..., 2] * x[..., 2]
    th = np.sqrt(th2)
    small = th < SMALL_ANGLE
    safe = np.where(small, 1.0, th)
    s = np.where(small, 0.5 - th2 / 48.0 + th2 * th2 / 3840.0, np.sin(0.5 * safe) / safe)
    c = np.where(small, 1.0 - th2 / 8.0 + th2 * th2 / 384.0, np.cos(0.5 * safe))
    out = np.empty(x.shape[:-1] + (4,))
    out[..., 0] = c
    out[..., 1:] = s[..., None] * x
    return out


def qmul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton product ``a ⊗ b`` of ``(..., 4)`` arrays (broadcast)."""
    aw, ax, ay, az = a[..., 0], a[..., 1], a[..., 2], a[..., 3]
    bw, bx, by, bz = b[..., 0], b[..., 1], b[..., 2], b[..., 3]
    return np.stack([aw * bw - ax * bx - ay * by - az * bz,
                     aw * bx + ax * bw + ay * bz - az * by,
                     aw * by - ax * bz + ay * bw + az * bx,
                     aw * bz + ax * by - ay * bx + az * bw], axis=-1)


def top_axis(beta, gamma):
    """``(d, I_perp, I_d)`` of each metric: the distinct axis (0 x, 1 y, 2 z) and its inertias."""
    b = np.asarray(beta, dtype=np.float64)
    g = np.asarray(gamma, dtype=np.float64)
    d = np.where(b == g, 0, np.where(g == 1.0, 1, 2))
    ip = np.where(d == 0, b, 1.0)
    idd = np.where(d == 0, 1.0, np.where(d == 1, b, g))
    return d, ip, idd


def top_geodesic(u: np.ndarray, beta, gamma) -> np.ndarray:
    """``G(u)``: the left-invariant geodesic from the identity at time 1, body velocity ``u``."""
    u = np.asarray(u, dtype=np.float64)
    b = np.asarray(beta, dtype=np.float64)
    g = np.asarray(gamma, dtype=np.float64)
    d, ip, idd = top_axis(b, g)
    m = np.stack([u[..., 0], b * u[..., 1], g * u[..., 2]], axis=-1)
    a = expq(m / ip[..., None])
    md = np.take_along_axis(m, np.broadcast_to(d, m.shape[:-1])[..., None], axis=-1)[..., 0]
    w = (1.0 / idd - 1.0 / ip) * md
    e = np.zeros(m.shape)
    np.put_along_axis(e, np.broadcast_to(d, m.shape[:-1])[..., None], w[..., None], axis=-1)
    return qmul(a, expq(e))


def top_exp(p: np.ndarray, v: np.ndarray, beta, gamma, side) -> np.ndarray:
    """``EXP(p, v)`` (the C kernel when built, else :func:`top_exp_np`); see :func:`top_exp_np`."""
    if _CK is None:
        return top_exp_np(p, v, beta, gamma, side)
    p = np.asarray(p, dtype=np.float64)
    v = np.asarray(v, dtype=np.float64)
    b = np.asarray(beta, dtype=np.float64)
    g = np.asarray(gamma, dtype=np.float64)
    sd = np.asarray(side).astype(np.int64)
    shape = np.broadcast_shapes(p.shape[:-1], v.shape[:-1], b.shape, g.shape, sd.shape)
    flat = [np.ascontiguousarray(np.broadcast_to(x, shape + tail)).reshape((-1,) + tail)
            for x, tail in ((p, (4,)), (v, (3,)), (b, ()), (g, ()), (sd, ()))]
    out = np.empty((flat[2].shape[0], 4))
    _CK.top_exp(*flat, out)
    return out.reshape(shape + (4,))


def top_exp_np(p: np.ndarray, v: np.ndarray, beta, gamma, side) -> np.ndarray:
    """``EXP(p, v)`` of ``docs/format.md`` §5: ``p ⊗ G(v)`` (side 0, left; ``v`` the body
    velocity) or ``G(−v)* ⊗ p`` (side 1, right; ``v`` the spatial velocity).

    ``p (..., 4)``, ``v (..., 3)``, ``beta``, ``gamma``, ``side`` broadcast over the leading
    axes; the metrics must be symmetric tops (:func:`is_symmetric`)."""
    p = np.asarray(p, dtype=np.float64)
    v = np.asarray(v, dtype=np.float64)
    right = np.asarray(side).astype(bool)
    sg = np.where(right, -1.0, 1.0)
    e = top_geodesic(sg[..., None] * v, beta, gamma)
    ec = e * np.array([1.0, -1.0, -1.0, -1.0])
    left_q = qmul(p, e)
    right_q = qmul(ec, p)
    return np.where(right[..., None], right_q, left_q)


def _load_kernel():
    if os.environ.get("GEOANIM_NO_CKERNEL") == "1":
        return None
    try:
        from . import _ckernel
    except ImportError:
        return None
    return _ckernel if hasattr(_ckernel, "top_sample") else None


_CK = _load_kernel()


def sample_tracks(keys, vel, frames, start, vstart, n, beta, gamma, side, x) -> np.ndarray:
    """Rotations ``(M, T, 4)`` of ``T`` keyed tracks at frame positions ``x (M,)`` (already in
    ``[0, F - 1]``; ``docs/format.md`` §6): track ``t`` has keys ``keys[start[t] : start[t] + n[t] + 1]``
    at ``frames[...]`` and segment velocities ``vel[vstart[t] : vstart[t] + n[t]]``.  The C kernel
    when built, else the NumPy path (the same formulas)."""
    x = np.ascontiguousarray(x, dtype=np.float64).reshape(-1)
    T = len(start)
    if _CK is not None:
        out = np.empty((len(x), T, 4))
        _CK.top_sample(keys, vel, frames, start, vstart, n, beta, gamma, side, x, out)
        return out
    return sample_tracks_np(keys, vel, frames, start, vstart, n, beta, gamma, side, x)


def sample_tracks_np(keys, vel, frames, start, vstart, n, beta, gamma, side, x) -> np.ndarray:
    """The NumPy path of :func:`sample_tracks` (the reference)."""
    x = np.asarray(x, dtype=np.float64).reshape(-1)
    T = len(start)
    out = np.empty((len(x), T, 4))
    for t in range(T):
        f = frames[start[t]:start[t] + n[t] + 1]
        k = np.clip(np.searchsorted(f, x, side="right") - 1, 0, n[t] - 1)
        last = x >= f[-1]
        u = (x - f[k]) / (f[k + 1] - f[k])
        q = top_exp_np(keys[start[t] + k], u[:, None] * vel[vstart[t] + k], beta[t], gamma[t], side[t])
        out[:, t] = np.where(last[:, None], keys[start[t] + n[t]], q)
    return out


def chain(q0: np.ndarray, vel: np.ndarray, n: np.ndarray, beta, gamma, side) -> np.ndarray:
    """Keys ``(T, K, 4)`` of ``T`` tracks from their first keys ``q0 (T, 4)`` and segment
    velocities ``vel (T, K - 1, 3)``: ``q_{k+1} = e / |e|``, ``e = EXP(q_k, v_k)``, for the first
    ``n[t]`` segments of track ``t`` (``docs/format.md`` §3.5; rows past ``n[t]`` are left 0)."""
    T, K = vel.shape[0], vel.shape[1] + 1
    q = np.zeros((T, K, 4))
    q[:, 0] = q0
    n = np.asarray(n, dtype=np.int64)
    b = np.ascontiguousarray(beta, dtype=np.float64)
    g = np.ascontiguousarray(gamma, dtype=np.float64)
    sd = np.ascontiguousarray(side).astype(np.int64)
    if _CK is not None:
        _CK.top_chain(q, np.ascontiguousarray(vel, dtype=np.float64), n, b, g, sd, K)
        return q
    for k in range(K - 1):
        act = n > k                    # tracks with a segment k (the others are done)
        if not np.any(act):
            break
        e = top_exp_np(q[act, k], vel[act, k], b[act], g[act], sd[act])
        q[act, k + 1] = e / np.sqrt(np.sum(e * e, axis=-1, keepdims=True))
    return q


def closed_loop_codes(q0, tgt, n, beta, gamma, side, vstep, *, tol=1e-11, max_iter=30):
    """The C kernel's closed-loop velocity codes of ``T`` version-3 rotation tracks, or None
    without the kernel (:func:`geoanim.encoder.v3write.closed_loop_np` is the reference).

    ``q0 (T, 4)`` decoded first keys, ``tgt (T, K, 4)`` source keys (``tgt[:, 0]`` unused),
    ``n (T,)`` segments per track, ``beta``, ``gamma``, ``side``, ``vstep`` (T,).  Returns
    ``(codes (T, K - 1, 3) int64, fail (T,) bool)``: ``fail`` marks tracks where the metric log
    did not converge (their codes are incomplete)."""
    if _CK is None or not hasattr(_CK, "top_close"):
        return None
    tgt = np.ascontiguousarray(tgt, dtype=np.float64)
    T, K = tgt.shape[:2]
    codes = np.empty((T, max(K - 1, 0), 3), dtype=np.int64)
    fail = np.zeros(T, dtype=np.uint8)
    _CK.top_close(np.ascontiguousarray(q0, dtype=np.float64), tgt, np.ascontiguousarray(n, dtype=np.int64),
                  np.ascontiguousarray(beta, dtype=np.float64), np.ascontiguousarray(gamma, dtype=np.float64),
                  np.ascontiguousarray(side).astype(np.int64), np.ascontiguousarray(vstep, dtype=np.float64),
                  float(tol), int(max_iter), K, codes, fail)
    return codes, fail.astype(bool)

