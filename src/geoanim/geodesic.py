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
from scipy import special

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


_AX = np.arange(3)


def _ell_H(x, m, m1, kap, aa, bb):
    """∫_0^x κ / (1 + κ sqrt(1 - m sin²θ)) dθ for x in [0, π/2] (Carlson form).

    aa = 1 - κ², bb = κ² m (both > 0).
    """
    sx = np.sin(x)
    cx = np.cos(x)
    c2 = cx * cx
    s2 = sx * sx
    d2 = c2 + m1 * s2
    rf = special.elliprf(c2, d2, 1.0)
    rj = special.elliprj(c2, d2, 1.0, 1.0 + (bb / aa) * s2)
    t1 = np.arctan2(np.sqrt(aa + bb) * sx, np.sqrt(aa) * cx) / np.sqrt(aa * (aa + bb))
    return kap * t1 - (kap * kap / aa) * sx * rf + (bb / (3.0 * aa * aa)) * (s2 * sx) * rj


_GL_X, _GL_W = np.polynomial.legendre.leggauss(32)


def _gl_H(x, m, kap):
    """Same integral as :func:`_ell_H` by 32-point Gauss-Legendre (for 1 - κ² small,
    where the Carlson form cancels; then m is small and the integrand smooth)."""
    th = (0.5 * x)[:, None] * (1.0 + _GL_X)[None, :]
    s = np.sin(th)
    h = kap[:, None] / (1.0 + kap[:, None] * np.sqrt(1.0 - m[:, None] * s * s))
    return 0.5 * x * (h @ _GL_W)


_AA_SMALL = 1e-4


def _H_any(x, m, m1, kap, aa, bb):
    small = aa < _AA_SMALL
    out = _ell_H(x, m, m1, kap, np.where(small, 1.0, aa), bb)
    if np.any(small):
        j = np.nonzero(small)[0]
        out[j] = _gl_H(x[j], m[j], kap[j])
    return out


def _ell_Hfull(phi, m, m1, kap, aa, bb, Hhalf):
    k = np.round(phi / np.pi)
    r = phi - k * np.pi
    return 2.0 * k * Hhalf + np.sign(r) * _H_any(np.abs(r), m, m1, kap, aa, bb)


def _exp_ell(ux, uy, uz, I1, I2, I3):
    """Exact solution (Jacobi elliptic functions) for three distinct inertias.

    Returns quaternion components and a mask of elements where the elliptic
    form is ill-conditioned (caller falls back to a numerical integrator).
    """
    n = ux.shape[0]
    I = np.stack([I1, I2, I3], axis=1)
    W = np.stack([ux, uy, uz], axis=1)
    order = np.argsort(I, axis=1, kind="stable")
    r = np.arange(n)
    i_lo, i_mid, i_hi = order[:, 0], order[:, 1], order[:, 2]
    J = I[r[:, None], order]
    Ws = W[r[:, None], order]
    Jl, Jm, Jh = J[:, 0], J[:, 1], J[:, 2]
    T = J * Ws * Ws                      # I_i Ω_i²
    twoE = T[:, 0] + T[:, 1] + T[:, 2]
    M2 = (J[:, 0] * T[:, 0] + J[:, 1] * T[:, 1] + J[:, 2] * T[:, 2])
    G = np.sqrt(M2)
    Db = T[:, 0] * (Jl - Jm) + T[:, 2] * (Jh - Jm)      # M² - 2E I_mid
    high = Db >= 0
    # regime axis c, other extreme a
    ia = np.where(high, i_lo, i_hi)
    ic = np.where(high, i_hi, i_lo)
    ib = i_mid
    Ia = np.where(high, Jl, Jh)
    Ic = np.where(high, Jh, Jl)
    Ib = Jm
    Wa = W[r, ia]
    Wb = W[r, ib]
    Wc = W[r, ic]
    Ta = Ia * Wa * Wa
    Tb = Ib * Wb * Wb
    Tc = Ic * Wc * Wc
    # |2E I_c - M²| and |M² - 2E I_a| as sums of non-negative terms
    Dc = np.abs(Ta * (Ic - Ia) + Tb * (Ic - Ib))
    Da = np.abs(Tb * (Ib - Ia) + Tc * (Ic - Ia))
    dca = np.abs(Ic - Ia)
    dcb = np.abs(Ic - Ib)
    dba = np.abs(Ib - Ia)
    absDb = np.abs(Db)
    Gs = np.where(G > 0, G, 1.0)
    Das = np.where(Da > 0, Da, 1.0)
    m = dba * Dc / (dcb * Das)
    m1 = dca * absDb / (dcb * Das)
    m = np.minimum(m, 1.0)
    Ac = np.sqrt(Da / (Ic * dca))
    s = np.where(Wc < 0, -1.0, 1.0)
    chi = np.where((ib - ia) % 3 == 1, 1.0, -1.0)
    sgn_cb = np.where(Ic > Ib, 1.0, -1.0)
    nu = chi * s * sgn_cb * np.sqrt(dcb * Da / (Ia * Ib * Ic))
    Aa = np.sqrt(Dc / (Ia * dca))
    Ab = np.sqrt(Dc / (Ib * dcb))
    phi0 = np.arctan2(Wb * np.sqrt(Ib * dcb), Wa * np.sqrt(Ia * dca))
    bad = (m1 < 1e-12) | (G == 0)
    ms = np.where(bad, 0.5, m)
    m1s = np.where(bad, 0.5, m1)
    u0 = special.ellipkinc(phi0, ms)
    u1 = u0 + nu
    sn, cn, dn, phi1 = special.ellipj(u1, ms)
    # body momentum at time 1
    Ma = Ia * Aa * cn
    Mb = Ib * Ab * sn
    Mc = s * Ic * Ac * dn
    # rotation angle about s e_c
    kap = np.minimum(Ic * Ac / Gs, 1.0)
    aa = Ia * Dc / (Gs * Gs * dca)
    bb = kap * kap * ms
    Hhalf = _H_any(np.full(n, 0.5 * np.pi), ms, m1s, kap, aa, bb)
    Jint = (_ell_Hfull(phi1, ms, m1s, kap, aa, bb, Hhalf)
            - _ell_Hfull(phi0, ms, m1s, kap, aa, bb, Hhalf))
    nus = np.where(nu == 0, 1.0, nu)
    psi = twoE / Gs - (twoE / Gs - Gs / Ic) * Jint / nus
    # scatter M(1) back to x, y, z
    M1 = np.empty((n, 3))
    M1[r, ia] = Ma
    M1[r, ib] = Mb
    M1[r, ic] = Mc
    M0 = I * W
    e = np.zeros((n, 3))
    e[r, ic] = s
    # B(u) = minimal rotation from e to u (unit): (1 + e·u, e × u) normalised
    def B(Mv):
        ux_, uy_, uz_ = Mv[:, 0] / Gs, Mv[:, 1] / Gs, Mv[:, 2] / Gs
        w = 1.0 + e[:, 0] * ux_ + e[:, 1] * uy_ + e[:, 2] * uz_
        x = e[:, 1] * uz_ - e[:, 2] * uy_
        y = e[:, 2] * ux_ - e[:, 0] * uz_
        z = e[:, 0] * uy_ - e[:, 1] * ux_
        nn = np.sqrt(w * w + x * x + y * y + z * z)
        return (w / nn, x / nn, y / nn, z / nn)
    B0 = B(M0)
    B1 = B(M1)
    ch = np.cos(0.5 * psi)
    shh = np.sin(0.5 * psi)
    Z = (ch, shh * e[:, 0], shh * e[:, 1], shh * e[:, 2])
    q = _qmul(_qmul(B0, Z), _qconj(B1))
    ident = G == 0
    q = (np.where(ident, 1.0, q[0]),) + tuple(np.where(ident, 0.0, c) for c in q[1:])
    bad &= ~ident
    return q, bad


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


def _exp_id(ux, uy, uz, I1, I2, I3):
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
        r, bad = _exp_ell(ux[idx], uy[idx], uz[idx], I1[idx], I2[idx], I3[idx])
        for k in range(4):
            out[k][idx] = r[k]
        if np.any(bad):
            idx = idx[bad]
            ns = _steps(ux[idx], uy[idx], uz[idx], I1[idx], I2[idx], I3[idx])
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
    n = np.maximum(64.0, np.ceil(rate * 400.0))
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


def _residual(ux, uy, uz, I1, I2, I3, r):
    e = _exp_id(ux, uy, uz, I1, I2, I3)
    return _qlog(*_qmul(_qconj(e), r))


def _norm3(f):
    return np.sqrt(f[0] * f[0] + f[1] * f[1] + f[2] * f[2])


def _newton(r, I1, I2, I3, u, tol, max_iter, res=None):
    """Damped Newton on F(u) = Log(exp_id(u)⁻¹ r) = 0 with a forward-difference
    Jacobian of the exact exp.  Works on 1-D component arrays; returns
    (u, residual norm)."""
    u = [c.copy() for c in u]
    if res is None:
        res = _residual(u[0], u[1], u[2], I1, I2, I3, r)
    res = [c.copy() for c in res]
    rn = _norm3(res)
    act = np.nonzero(rn > tol)[0]
    for _it in range(max_iter):
        if act.size == 0:
            break
        a = act
        ua = [u[k][a] for k in range(3)]
        Ia = (I1[a], I2[a], I3[a])
        ra = tuple(r[k][a] for k in range(4))
        f0 = tuple(res[k][a] for k in range(3))
        rn0 = rn[a]
        hstep = 1e-7 * np.maximum(1.0, _norm3(ua))
        cols = []
        for j in range(3):
            up = list(ua)
            up[j] = up[j] + hstep
            fj = _residual(up[0], up[1], up[2], *Ia, ra)
            cols.append(tuple((fj[k] - f0[k]) / hstep for k in range(3)))
        Jm = (cols[0][0], cols[1][0], cols[2][0],
              cols[0][1], cols[1][1], cols[2][1],
              cols[0][2], cols[1][2], cols[2][2])
        d, det = _solve3(Jm, f0)
        # limit the step to 1 rad of velocity change per iteration
        dn = _norm3(d)
        sc = np.where(dn > 1.0, 1.0 / np.maximum(dn, 1e-300), 1.0)
        d = tuple(c * sc for c in d)
        lam = np.ones(a.size)
        pend = np.arange(a.size)          # positions in a still line-searching
        newu = [c.copy() for c in ua]
        newf = [c.copy() for c in f0]
        newrn = rn0.copy()
        moved = np.zeros(a.size, dtype=bool)
        for _ls in range(6):
            cand = [ua[k][pend] - lam[pend] * d[k][pend] for k in range(3)]
            fc = _residual(cand[0], cand[1], cand[2], *(x[pend] for x in Ia),
                           tuple(x[pend] for x in ra))
            rc = _norm3(fc)
            good = (rc < rn0[pend]) & np.isfinite(rc)
            gp = pend[good]
            for k in range(3):
                newu[k][gp] = cand[k][good]
                newf[k][gp] = fc[k][good]
            newrn[gp] = rc[good]
            moved[gp] = True
            pend = pend[~good]
            if pend.size == 0:
                break
            lam[pend] *= 0.25
        for k in range(3):
            u[k][a] = newu[k]
            res[k][a] = newf[k]
        rn[a] = newrn
        act = a[moved & (newrn > tol)]
    return u, res, rn


def _sub(t, j):
    return tuple(c[j] for c in t)


def _energy3(u, I1, I2, I3):
    return 0.5 * (I1 * u[0] * u[0] + I2 * u[1] * u[1] + I3 * u[2] * u[2])


def _cont_target(r, w, I, u_start, K, tol, max_iter):
    """Continuation in the target: solve exp_id(u) = Exp(s w), s = 1/K, ..., 1."""
    u = u_start
    for k in range(1, K + 1):
        s = k / K
        rs = r if k == K else _qexp(s * w[0], s * w[1], s * w[2])
        u, res, rn = _newton(rs, *I, u, tol if k == K else 1e-8, max_iter)
    return u, rn


def _cont_metric(r, w, I, K, tol, max_iter):
    """Continuation in the metric from the bi-invariant one: I(s) = I^s."""
    L = tuple(np.log(c) for c in I)
    u = w
    for k in range(1, K + 1):
        s = k / K
        Is = tuple(np.exp(s * c) for c in L)
        u, res, rn = _newton(r, *Is, u, tol if k == K else 1e-8, max_iter)
    return u, rn


def _log_id(r, I1, I2, I3, tol=1e-11, max_iter=30):
    """Shooting log from the identity: u with exp_id(u) = r.  Returns (u 3-tuple, ok).

    Candidates (each a damped Newton solve), in this fixed order: Newton from
    the bi-invariant Log r; for elements that failed or whose energy exceeds
    that of the one-parameter-subgroup path (an upper bound of the minimum),
    continuation in the target (8 then 32 stages) and in the metric (4 then 16
    stages), and for angles > 90° Newton from the long-way Log.  The converged
    candidate of least energy wins (ties: first in that order).
    """
    I = (I1, I2, I3)
    w0 = _qlog(*r)
    Ebound = _energy3(w0, *I) * (1.0 + 1e-9)
    u, res, rn = _newton(r, I1, I2, I3, w0, tol, max_iter)
    u = list(u)
    ok = rn <= tol
    E = np.where(ok, _energy3(u, *I), np.inf)

    def consider(j, uc, rnc):
        okc = rnc <= tol
        Ec = np.where(okc, _energy3(uc, *(c[j] for c in I)), np.inf)
        take = okc & (Ec < E[j] * (1.0 - 1e-9))
        jj = j[take]
        for c in range(3):
            u[c][jj] = uc[c][take]
        E[jj] = Ec[take]
        # keep the best residual for elements with nothing converged
        nob = ~ok[j] & ~okc & (rnc < rn[j])
        jn = j[nob]
        for c in range(3):
            u[c][jn] = uc[c][nob]
        rn[jn] = rnc[nob]
        ok[j[okc]] = True

    # 1. continuation in the target for failures and suspicious energies
    j = np.nonzero(~ok | (E > Ebound))[0]
    for K in (8, 32):
        if j.size == 0:
            break
        zero = np.zeros(j.size)
        uc, rnc = _cont_target(_sub(r, j), _sub(w0, j), _sub(I, j), [zero, zero, zero], K, tol, max_iter)
        consider(j, uc, rnc)
        j = np.nonzero(~ok | (E > Ebound))[0]
    # 2. continuation in the metric
    for K in (4, 16):
        j = np.nonzero(~ok)[0]
        if j.size == 0:
            break
        uc, rnc = _cont_metric(_sub(r, j), _sub(w0, j), _sub(I, j), K, tol, max_iter)
        consider(j, uc, rnc)
    # 3. the long way round for large angles
    th = _norm3(w0)
    j = np.nonzero(th > 0.5 * np.pi)[0]
    if j.size:
        f = (th[j] - 2.0 * np.pi) / th[j]
        wl = tuple(c[j] * f for c in w0)
        uc, resc, rnc = _newton(_sub(r, j), *_sub(I, j), wl, tol, max_iter)
        consider(j, uc, rnc)
        jf = j[~ok[j]]
        if jf.size:
            f = (th[jf] - 2.0 * np.pi) / th[jf]
            zero = np.zeros(jf.size)
            uc, rnc = _cont_target(_sub(r, jf), tuple(c[jf] * f for c in w0), _sub(I, jf),
                                   [zero, zero, zero], 16, tol, max_iter)
            consider(jf, uc, rnc)
    bad = ~ok & ~(np.isfinite(u[0]) & np.isfinite(u[1]) & np.isfinite(u[2]))
    for k in range(3):
        u[k] = np.where(bad, w0[k], u[k])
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


def log(p, q, beta, gamma, side, *, tol=1e-11, max_iter=30):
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
    v, ok = _log_flat(p, q, b, g, s, shape, 1e-11, 30)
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
