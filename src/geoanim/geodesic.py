"""Geodesics of left- and right-invariant Riemannian metrics on SO(3).

Metric
------
Inertia ``I = diag(1, beta, gamma)`` (``beta, gamma > 0``) acting on rotation
vectors ``(x, y, z)``.

* **left** (``side = 0``): ``|ṗ|² = Ωᵀ I Ω`` with the *body* velocity
  ``Ω = p⁻¹ ṗ`` (as a rotation vector: ``ṗ = ½ p ⊗ (0, Ω)``).
* **right** (``side = 1``): ``|ṗ|² = ωᵀ I ω`` with the *spatial* velocity
  ``ω = ṗ p⁻¹`` (``ṗ = ½ (0, ω) ⊗ p``).

Velocity convention
-------------------
Every velocity ``v`` in this module is a rotation vector in R³ (rad per unit
time): body velocity ``p⁻¹ṗ`` at ``p`` for left, spatial velocity ``ṗp⁻¹``
at ``p`` for right.  With ``beta = gamma = 1``::

    exp(p, v, 1, 1, "left")  == p · Exp(v)
    exp(p, v, 1, 1, "right") == Exp(v) · p

and :func:`geodesic` is SLERP.

Left-invariant geodesics from ``p`` are ``p · g(t)`` with ``g`` the geodesic
from the identity, which solves Euler's equations
``I Ω' = (I Ω) × Ω``, ``g' = g Ω^``, ``Ω(0) = v``.
Inversion ``p ↦ p⁻¹`` is an isometry from the right-invariant metric to the
left-invariant one with the same ``I``; it maps a curve with spatial velocity
``ω`` to one with body velocity ``-ω``.  Hence::

    exp_right(p, ω) = exp_left(p⁻¹, -ω)⁻¹  = g_{-ω}(1)⁻¹ · p
    log_right(p, q) = -log_left(p⁻¹, q⁻¹)  = -log_left(1, p q⁻¹)
    geodesic_right(p, q, t) = geodesic_left(p⁻¹, q⁻¹, t)⁻¹

Functions
---------
``exp(p, v, beta, gamma, side)``, ``log(p, q, beta, gamma, side) -> (v, ok)``,
``geodesic(p, q, beta, gamma, side, t)``, ``sample(p, v, beta, gamma, side, t)``,
``energy(v, beta, gamma)``.  All batch over leading axes; ``beta``, ``gamma``
and ``side`` broadcast against them (``side`` is ``"left"``/``"right"`` or an
int/bool array, 0 = left, 1 = right).  Quaternions are ``(w, x, y, z)``.

See ``docs/geodesic.md`` for the mathematics, the method and its accuracy.
"""

from __future__ import annotations

import numpy as np

from .errors import GeoanimError

__all__ = ["exp", "log", "geodesic", "sample", "energy"]


# ---------------------------------------------------------------------------
# input handling
# ---------------------------------------------------------------------------

def _side_array(side):
    if isinstance(side, str):
        s = side.lower()
        if s == "left":
            return np.zeros((), dtype=bool)
        if s == "right":
            return np.ones((), dtype=bool)
        raise GeoanimError(f"side must be 'left' or 'right', got {side!r}")
    try:
        a = np.asarray(side)
    except Exception as e:  # pragma: no cover
        raise GeoanimError(f"invalid side: {e}") from None
    if a.dtype.kind not in "biu":
        if a.dtype.kind == "f" and np.all(np.isin(a, (0.0, 1.0))):
            a = a.astype(np.int64)
        else:
            raise GeoanimError("side must be 'left', 'right' or an int/bool array of 0/1")
    if a.size and not np.all((a == 0) | (a == 1)):
        raise GeoanimError("side array values must be 0 (left) or 1 (right)")
    return a.astype(bool)


def _float_array(x, name, last=None):
    try:
        a = np.asarray(x, dtype=np.float64)
    except (TypeError, ValueError):
        raise GeoanimError(f"{name} must be a numeric array") from None
    if last is not None and (a.ndim == 0 or a.shape[-1] != last):
        raise GeoanimError(f"{name} must have shape (..., {last}), got {a.shape}")
    if not np.all(np.isfinite(a)):
        raise GeoanimError(f"{name} contains non-finite values")
    return a


def _metric(beta, gamma):
    b = _float_array(beta, "beta")
    g = _float_array(gamma, "gamma")
    if np.any(b <= 0) or np.any(g <= 0):
        raise GeoanimError("beta and gamma must be > 0")
    return b, g


def _unit(q, name):
    q = _float_array(q, name, 4)
    n = np.sqrt(np.sum(q * q, axis=-1))
    if np.any(np.abs(n - 1.0) > 1e-6):
        raise GeoanimError(f"{name} must be unit quaternions (|q| = 1 within 1e-6)")
    return q / n[..., None]


def _broadcast(shapes, what):
    try:
        return np.broadcast_shapes(*shapes)
    except ValueError:
        raise GeoanimError(f"shapes do not broadcast: {what}") from None


def _flat(a, shape, tail=None):
    """Broadcast ``a`` to ``shape (+ tail)`` and return a contiguous 1-D/2-D copy."""
    full = shape + ((tail,) if tail else ())
    out = np.broadcast_to(a, full)
    n = int(np.prod(shape, dtype=np.int64))
    return np.ascontiguousarray(out.reshape((n, tail) if tail else (n,)))


# ---------------------------------------------------------------------------
# component-array quaternion helpers (w, x, y, z as separate 1-D arrays)
# ---------------------------------------------------------------------------

def _qmul(a, b):
    aw, ax, ay, az = a
    bw, bx, by, bz = b
    return (aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw)


def _qconj(a):
    return (a[0], -a[1], -a[2], -a[3])


def _qexp(x, y, z):
    """Exp of a rotation vector -> quaternion components."""
    th2 = x * x + y * y + z * z
    th = np.sqrt(th2)
    small = th < 1e-3
    safe = np.where(small, 1.0, th)
    s = np.where(small, 0.5 - th2 / 48.0 + th2 * th2 / 3840.0, np.sin(0.5 * safe) / safe)
    c = np.where(small, 1.0 - th2 / 8.0 + th2 * th2 / 384.0, np.cos(0.5 * safe))
    return (c, s * x, s * y, s * z)


def _qlog(w, x, y, z):
    """Log of a quaternion -> rotation vector with angle in [0, π]."""
    sgn = np.where(w < 0, -1.0, 1.0)
    w = w * sgn
    n = np.sqrt(x * x + y * y + z * z)
    th = 2.0 * np.arctan2(n, w)
    small = n < 1e-8
    f = np.where(small, 2.0 / np.maximum(w, 1e-300), th / np.where(small, 1.0, n)) * sgn
    return (f * x, f * y, f * z)


# ---------------------------------------------------------------------------
# exp from the identity (left-invariant, reduced problem)
# ---------------------------------------------------------------------------

def _exp_sym(ux, uy, uz, I1, I2, I3, c):
    """Exact symmetric-top solution; ``c`` in {0,1,2}: the distinct axis (int array)."""
    # I_perp: inertia of the two equal axes
    Ip = np.where(c == 0, I2, I1)
    Ic = np.where(c == 0, I1, np.where(c == 1, I2, I3))
    mx, my, mz = I1 * ux, I2 * uy, I3 * uz
    Mc = np.where(c == 0, mx, np.where(c == 1, my, mz))
    w = (1.0 / Ic - 1.0 / Ip) * Mc
    a = _qexp(mx / Ip, my / Ip, mz / Ip)
    zero = np.zeros_like(w)
    b = _qexp(np.where(c == 0, w, zero), np.where(c == 1, w, zero), np.where(c == 2, w, zero))
    return _qmul(a, b)


def _euler_rhs(wx, wy, wz, a1, a2, a3):
    return a1 * wy * wz, a2 * wz * wx, a3 * wx * wy


def _exp_rk(ux, uy, uz, I1, I2, I3, nsteps):
    """Classical RK4 on (q, Ω) over [0, 1], ``nsteps`` steps (scalar int)."""
    a1 = (I2 - I3) / I1
    a2 = (I3 - I1) / I2
    a3 = (I1 - I2) / I3
    h = 1.0 / nsteps
    q = (np.ones_like(ux), np.zeros_like(ux), np.zeros_like(ux), np.zeros_like(ux))
    W = (ux.copy(), uy.copy(), uz.copy())

    def f(q, W):
        dW = _euler_rhs(W[0], W[1], W[2], a1, a2, a3)
        dq = _qmul(q, (0.0 * W[0], 0.5 * W[0], 0.5 * W[1], 0.5 * W[2]))
        return dq, dW

    for _ in range(nsteps):
        k1q, k1w = f(q, W)
        q2 = tuple(q[i] + 0.5 * h * k1q[i] for i in range(4))
        W2 = tuple(W[i] + 0.5 * h * k1w[i] for i in range(3))
        k2q, k2w = f(q2, W2)
        q3 = tuple(q[i] + 0.5 * h * k2q[i] for i in range(4))
        W3 = tuple(W[i] + 0.5 * h * k2w[i] for i in range(3))
        k3q, k3w = f(q3, W3)
        q4 = tuple(q[i] + h * k3q[i] for i in range(4))
        W4 = tuple(W[i] + h * k3w[i] for i in range(3))
        k4q, k4w = f(q4, W4)
        q = tuple(q[i] + h / 6.0 * (k1q[i] + 2 * k2q[i] + 2 * k3q[i] + k4q[i]) for i in range(4))
        W = tuple(W[i] + h / 6.0 * (k1w[i] + 2 * k2w[i] + 2 * k3w[i] + k4w[i]) for i in range(3))
        n = np.sqrt(q[0] ** 2 + q[1] ** 2 + q[2] ** 2 + q[3] ** 2)
        q = tuple(c / n for c in q)
    return q


def _exp_id(ux, uy, uz, I1, I2, I3, nsteps=None):
    """End point at time 1 of the left-invariant geodesic from the identity.

    1-D component arrays; returns quaternion components (w, x, y, z).
    """
    n = ux.shape[0]
    out = [np.empty(n) for _ in range(4)]
    e12 = I1 == I2
    e13 = I1 == I3
    e23 = I2 == I3
    sym = e12 | e13 | e23
    c = np.where(e23, 0, np.where(e13, 1, 2))
    if np.any(sym):
        idx = np.nonzero(sym)[0]
        r = _exp_sym(ux[idx], uy[idx], uz[idx], I1[idx], I2[idx], I3[idx], c[idx])
        for k in range(4):
            out[k][idx] = r[k]
    gen = ~sym
    if np.any(gen):
        idx = np.nonzero(gen)[0]
        if nsteps is None:
            nsteps = _steps(ux, uy, uz, I1, I2, I3)
        ns = nsteps[idx]
        for N in np.unique(ns):
            j = idx[ns == N]
            r = _exp_rk(ux[j], uy[j], uz[j], I1[j], I2[j], I3[j], int(N))
            for k in range(4):
                out[k][j] = r[k]
    return tuple(out)


def _steps(ux, uy, uz, I1, I2, I3):
    """Per-element RK4 step count (power of two), from the body-rate bound."""
    imax = np.maximum(np.maximum(I1, I2), I3)
    imin = np.minimum(np.minimum(I1, I2), I3)
    rate = np.sqrt(ux * ux + uy * uy + uz * uz) * np.sqrt(imax / imin)
    n = np.maximum(8.0, np.ceil(rate * 60.0))
    return (2.0 ** np.ceil(np.log2(n))).astype(np.int64)


# ---------------------------------------------------------------------------
# log from the identity by shooting
# ---------------------------------------------------------------------------

def _solve3(J, r):
    """Solve J x = r for batched 3x3 (J as 9-tuple row-major, r 3-tuple); returns x, det."""
    a, b, c, d, e, f, g, h, i = J
    A = e * i - f * h
    B = -(d * i - f * g)
    C = d * h - e * g
    det = a * A + b * B + c * C
    sdet = np.where(det == 0, 1.0, det)
    inv = (A, -(b * i - c * h), b * f - c * e,
           B, a * i - c * g, -(a * f - c * d),
           C, -(a * h - b * g), a * e - b * d)
    x = tuple((inv[3 * k] * r[0] + inv[3 * k + 1] * r[1] + inv[3 * k + 2] * r[2]) / sdet
              for k in range(3))
    return x, det


def _residual(ux, uy, uz, I1, I2, I3, r, nsteps):
    e = _exp_id(ux, uy, uz, I1, I2, I3, nsteps)
    return _qlog(*_qmul(_qconj(e), r))


def _log_id(r, I1, I2, I3, tol=1e-12, max_iter=30):
    """Shooting log from the identity: u with exp_id(u) = r.  Returns (u 3-tuple, ok)."""
    n = r[0].shape[0]
    w0 = _qlog(*r)
    # second-order initial guess: Log exp(u) ≈ u + ½ I⁻¹((I u) × u)
    ux, uy, uz = w0
    mx, my, mz = I1 * ux, I2 * uy, I3 * uz
    ux = ux - 0.5 * (my * uz - mz * uy) / I1
    uy = uy - 0.5 * (mz * ux - mx * uz) / I2
    uz = uz - 0.5 * (mx * uy - my * ux) / I3
    nsteps = _steps(ux, uy, uz, I1, I2, I3) * 2
    u = [ux.copy(), uy.copy(), uz.copy()]
    ok = np.zeros(n, dtype=bool)
    act = np.arange(n)
    res = _residual(u[0], u[1], u[2], I1, I2, I3, r, nsteps)
    rn = np.sqrt(res[0] ** 2 + res[1] ** 2 + res[2] ** 2)
    for it in range(max_iter):
        done = rn[act] <= tol
        ok[act[done]] = True
        act = act[~done]
        if act.size == 0:
            break
        a = act
        ua = [u[k][a] for k in range(3)]
        Ia = (I1[a], I2[a], I3[a])
        ra = tuple(r[k][a] for k in range(4))
        na = nsteps[a]
        f0 = tuple(res[k][a] for k in range(3))
        hstep = 1e-7 * np.maximum(1.0, np.sqrt(ua[0] ** 2 + ua[1] ** 2 + ua[2] ** 2))
        cols = []
        for j in range(3):
            up = list(ua)
            up[j] = up[j] + hstep
            fj = _residual(up[0], up[1], up[2], *Ia, ra, na)
            cols.append(tuple((fj[k] - f0[k]) / hstep for k in range(3)))
        J = (cols[0][0], cols[1][0], cols[2][0],
             cols[0][1], cols[1][1], cols[2][1],
             cols[0][2], cols[1][2], cols[2][2])
        d, det = _solve3(J, f0)
        lam = np.ones(a.size)
        rn0 = rn[a]
        best = None
        for _ls in range(8):
            cand = [ua[k] - lam * d[k] for k in range(3)]
            fc = _residual(cand[0], cand[1], cand[2], *Ia, ra, na)
            rc = np.sqrt(fc[0] ** 2 + fc[1] ** 2 + fc[2] ** 2)
            better = (rc < rn0) | (rc <= tol)
            if best is None:
                best = (cand, fc, rc, better.copy())
            else:
                for k in range(3):
                    best[0][k] = np.where(best[3], best[0][k], cand[k])
                bf = tuple(np.where(best[3], best[1][k], fc[k]) for k in range(3))
                brc = np.where(best[3], best[2], rc)
                best = (best[0], bf, brc, best[3] | better)
            if np.all(best[3]):
                break
            lam = np.where(best[3], lam, 0.5 * lam)
        acc = best[3] & np.isfinite(best[2])
        for k in range(3):
            u[k][a] = np.where(acc, best[0][k], ua[k])
            res[k][a] = np.where(acc, best[1][k], f0[k])
        rn[a] = np.where(acc, best[2], rn0)
        # elements that made no progress stop iterating
        act = a[acc]
    ok |= rn <= tol
    bad = ~ok | ~np.isfinite(u[0]) | ~np.isfinite(u[1]) | ~np.isfinite(u[2])
    for k in range(3):
        u[k] = np.where(bad & ~np.isfinite(u[k]), w0[k], u[k])
    ok &= ~bad
    return tuple(u), ok


# ---------------------------------------------------------------------------
# public API
# ---------------------------------------------------------------------------

def energy(v, beta, gamma):
    """Kinetic energy ``½ vᵀ I v`` with ``I = diag(1, beta, gamma)``.

    ``v`` (..., 3) is the body (left) or spatial (right) velocity; the
    formula is the same for both sides.  Returns (...).
    """
    v = _float_array(v, "v", 3)
    b, g = _metric(beta, gamma)
    return 0.5 * (v[..., 0] ** 2 + b * v[..., 1] ** 2 + g * v[..., 2] ** 2)


def _prep(p, beta, gamma, side, extra_shapes, what):
    b, g = _metric(beta, gamma)
    s = _side_array(side)
    shape = _broadcast([p.shape[:-1], b.shape, g.shape, s.shape] + list(extra_shapes), what)
    return b, g, s, shape


def exp(p, v, beta, gamma, side):
    """Riemannian exponential: the point at time 1 of the geodesic from ``p``
    with initial velocity ``v``.

    Parameters
    ----------
    p : (..., 4) unit quaternions (w, x, y, z).
    v : (..., 3) rotation vectors: body velocity ``p⁻¹ṗ`` (left) or spatial
        velocity ``ṗp⁻¹`` (right).
    beta, gamma : float or array broadcastable to the leading shape, > 0.
    side : ``"left"``, ``"right"`` or int/bool array (0 left, 1 right).

    Returns
    -------
    (..., 4) unit quaternions (hemisphere not canonicalised).
    """
    p = _unit(p, "p")
    v = _float_array(v, "v", 3)
    b, g, s, shape = _prep(p, beta, gamma, side, [v.shape[:-1]], "p, v, beta, gamma, side")
    return _exp_flat(p, v, b, g, s, shape).reshape(shape + (4,))


def _exp_flat(p, v, b, g, s, shape):
    P = _flat(p, shape, 4)
    V = _flat(v, shape, 3)
    B = _flat(b, shape)
    G = _flat(g, shape)
    S = _flat(s, shape)
    sg = np.where(S, -1.0, 1.0)
    one = np.ones_like(B)
    e = _exp_id(sg * V[:, 0], sg * V[:, 1], sg * V[:, 2], one, B, G)
    pw, px, py, pz = P[:, 0], P[:, 1], P[:, 2], P[:, 3]
    left = _qmul((pw, px, py, pz), e)
    right = _qmul(_qconj(e), (pw, px, py, pz))
    out = np.empty((P.shape[0], 4))
    for k in range(4):
        out[:, k] = np.where(S, right[k], left[k])
    return out


def log(p, q, beta, gamma, side, *, tol=1e-12, max_iter=30):
    """Riemannian logarithm by shooting: initial velocity of the geodesic from
    ``p`` to ``q``.

    Parameters
    ----------
    p, q : (..., 4) unit quaternions.
    beta, gamma, side : as in :func:`exp`.
    tol : convergence threshold on the end-point error (radians).
    max_iter : maximum Newton iterations.

    Returns
    -------
    v : (..., 3) initial velocity (body for left, spatial for right) with
        ``exp(p, v) == q``.  Always finite; where not ``ok`` it is a
        best-effort value.
    ok : (...) bool, True where the end point matched ``q`` within ``tol``.
    """
    p = _unit(p, "p")
    q = _unit(q, "q")
    b, g, s, shape = _prep(p, beta, gamma, side, [q.shape[:-1]], "p, q, beta, gamma, side")
    v, ok = _log_flat(p, q, b, g, s, shape, tol, max_iter)
    return v.reshape(shape + (3,)), ok.reshape(shape)


def _log_flat(p, q, b, g, s, shape, tol, max_iter):
    P = _flat(p, shape, 4)
    Q = _flat(q, shape, 4)
    B = _flat(b, shape)
    G = _flat(g, shape)
    S = _flat(s, shape)
    pq = (P[:, 0], P[:, 1], P[:, 2], P[:, 3])
    qq = (Q[:, 0], Q[:, 1], Q[:, 2], Q[:, 3])
    rl = _qmul(_qconj(pq), qq)          # left: p⁻¹ q
    rr = _qmul(pq, _qconj(qq))          # right: p q⁻¹
    r = tuple(np.where(S, rr[k], rl[k]) for k in range(4))
    one = np.ones_like(B)
    u, ok = _log_id(r, one, B, G, tol=tol, max_iter=max_iter)
    sg = np.where(S, -1.0, 1.0)
    v = np.empty((P.shape[0], 3))
    for k in range(3):
        v[:, k] = sg * u[k]
    return v, ok


def sample(p, v, beta, gamma, side, t):
    """Points ``exp(p, t·v)`` on the geodesics from ``p`` with velocity ``v``.

    ``t`` broadcasts elementwise against the leading shape of ``p``/``v``
    (e.g. a different time per pair).  Returns (..., 4).
    """
    p = _unit(p, "p")
    v = _float_array(v, "v", 3)
    t = _float_array(t, "t")
    b, g, s, shape = _prep(p, beta, gamma, side, [v.shape[:-1], t.shape], "p, v, beta, gamma, side, t")
    return _exp_flat(p, v * t[..., None], b, g, s, shape).reshape(shape + (4,))


def geodesic(p, q, beta, gamma, side, t):
    """Points at times ``t`` on the geodesic from ``p`` (t = 0) to ``q`` (t = 1).

    ``t`` scalar -> (..., 4); ``t`` of shape (T,) -> (..., T, 4).  Solves
    :func:`log` once per pair and samples ``exp(p, t·v)``.  Where the log did
    not converge the best-effort velocity is used.
    """
    p = _unit(p, "p")
    q = _unit(q, "q")
    t = _float_array(t, "t")
    if t.ndim > 1:
        raise GeoanimError("t must be a scalar or a 1-D array")
    b, g, s, shape = _prep(p, beta, gamma, side, [q.shape[:-1]], "p, q, beta, gamma, side")
    v, ok = _log_flat(p, q, b, g, s, shape, 1e-12, 30)
    v = v.reshape(shape + (3,))
    pb = np.broadcast_to(p, shape + (4,))
    if t.ndim == 0:
        return sample(pb, v, b, g, s, t)
    T = t.shape[0]
    ex = (slice(None),) * 0
    pb = pb[..., None, :]
    vb = v[..., None, :]
    bb = np.asarray(b)[..., None]
    gb = np.asarray(g)[..., None]
    sb = np.asarray(s)[..., None]
    del ex, T
    return sample(pb, vb, bb, gb, sb, t)
