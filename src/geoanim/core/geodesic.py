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
``energy(v, beta, gamma)``, and the prepared form
``Geodesics(p, v, beta, gamma, side).sample(t, index=None)`` for repeated
sampling of the same geodesics.  All batch over leading axes; ``beta``, ``gamma``
and ``side`` broadcast against them (``side`` is ``"left"``/``"right"`` or an
int/bool array, 0 = left, 1 = right).  Quaternions are ``(w, x, y, z)``.

Method
------
``exp`` is exact: closed form for two equal inertias, Jacobi elliptic
functions (plus a Gauss-Legendre / Carlson evaluation of the precession
angle) otherwise; accurate to ~1e-13 rad at any ``|v|`` and anisotropy.
``log`` shoots: damped Newton on the end point from a series start, with two
Jacobian columns exact from the symmetries of the problem and one by a
forward difference; continuation in the target and in the metric, the long
way round and fixed restarts for the pairs where plain Newton fails; the
converged candidate of least energy wins.  ``ok`` is False where no
candidate reached ``tol``; ``v`` is then a finite best effort, never NaN.

Implementation
--------------
Two paths give the same results to rounding (~1e-14 rad; log velocities
identical or within the last Newton residual, the same ``ok`` flags): the
NumPy code of this module, and the optional C extension
``geoanim._ckernel`` (built by ``pip install``; plain CPython C API, no
NumPy headers), which ports the exact exp, the prepared sampling and every
log candidate, element by element.  A log the C kernel does not solve, and an
exp whose exact solution is not finite, are recomputed here by the NumPy
path.  The C kernel is used when importable, unless the environment variable
``GEOANIM_NO_CKERNEL=1`` is set at import.

See ``docs/geodesic.md`` for the mathematics, the method and its accuracy.
"""

from __future__ import annotations

import os

import numpy as np
from scipy import special

from ..errors import GeoanimError


def _load_ckernel():
    """The compiled kernels (``geoanim._ckernel``), or None: not built, or
    ``GEOANIM_NO_CKERNEL=1`` (read at import)."""
    if os.environ.get("GEOANIM_NO_CKERNEL") == "1":
        return None
    try:
        from . import _ckernel
    except ImportError:
        return None
    return _ckernel


_CK = _load_ckernel()

__all__ = ["exp", "log", "log_or_zero", "geodesic", "sample", "energy", "Geodesics"]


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
    # ((w² + x²) + y²) + z², the order of sum(axis=-1), ~3x faster than it
    n = np.sqrt(q[..., 0] * q[..., 0] + q[..., 1] * q[..., 1] + q[..., 2] * q[..., 2]
                + q[..., 3] * q[..., 3])
    if np.any(np.abs(n - 1.0) > 1e-6):
        raise GeoanimError(f"{name} must be unit quaternions (|q| = 1 within 1e-6)")
    if (n == 1.0).all():         # already unit to the last bit: q / 1.0 is q
        return q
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


def _wsum(h, w):
    """Σ_k h[:, k] w[k] in a fixed order (no BLAS: bitwise reproducible per row)."""
    out = h[:, 0] * w[0]
    for k in range(1, w.shape[0]):
        out += h[:, k] * w[k]
    return out


def _gl_H(x, m, kap):
    """Same integral as :func:`_ell_H` by 32-point Gauss-Legendre (for 1 - κ² small,
    where the Carlson form cancels; then m is small and the integrand smooth)."""
    th = (0.5 * x)[:, None] * (1.0 + _GL_X)[None, :]
    s = np.sin(th)
    h = kap[:, None] / (1.0 + kap[:, None] * np.sqrt(1.0 - m[:, None] * s * s))
    return 0.5 * x * _wsum(h, _GL_W)


_AA_SMALL = 1e-4
_TIERS = [(N, tuple(tuple(float(v) for v in a) for a in np.polynomial.legendre.leggauss(N)))
          for N in (6, 10, 20, 40)]
_TRAP = [(N, np.sin(np.arange(N) * (np.pi / N)) ** 2) for N in (16, 32, 64)]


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
    full = np.where(k == 0, 0.0, 2.0 * k * Hhalf)
    return full + np.sign(r) * _H_any(np.abs(r), m, m1, kap, aa, bb)


def _sel(k0, k1, x, y, z):
    """Per element pick x, y or z by index masks (k0: index 0, k1: index 1)."""
    return np.where(k0, x, np.where(k1, y, z))


def _sncndn(x, m):
    """sn, cn, dn(x | m) for |x| <= 2.5: Maclaurin series (to x^9) at x / 2^k,
    |x / 2^k| <= 0.05, then k duplications (1 - m sn⁴ = cn² + sn² dn²).  Agrees
    with scipy.special.ellipj to ~2e-14 and is ~1.6x faster on short arguments."""
    # The callers pass |x| <= 2.5: then a fixed 6 duplications for every element
    # (|x / 64| <= 0.04, where the series is exact to rounding; each duplication
    # keeps the relative error at rounding level) - no per-element masks, and
    # each element's result independent of the rest of the block.  Larger
    # arguments (not produced by the callers) take per-element counts.
    if x.size == 0 or float(np.abs(x).max()) <= 3.2:
        kmax = 6
        k = None
        y = x * (1.0 / 64.0)
    else:
        ax = np.abs(x)
        k = np.maximum(np.ceil(np.log2(np.maximum(ax, 1e-300) / 0.05)), 0.0)
        kmax = int(k.max())
        y = x * np.exp2(-k)
    y2 = y * y
    m2 = m * m
    m3 = m2 * m
    s = y * (1.0 - y2 * ((1.0 + m) / 6.0 - y2 * ((1.0 + 14.0 * m + m2) / 120.0
             - y2 * ((1.0 + 135.0 * m + 135.0 * m2 + m3) / 5040.0
             - y2 * (1.0 + 1228.0 * m + 5478.0 * m2 + 1228.0 * m3 + m2 * m2) / 362880.0))))
    c = 1.0 - y2 * (0.5 - y2 * ((1.0 + 4.0 * m) / 24.0 - y2 * ((1.0 + 44.0 * m + 16.0 * m2) / 720.0
             - y2 * (1.0 + 408.0 * m + 912.0 * m2 + 64.0 * m3) / 40320.0)))
    d = 1.0 - m * y2 * (0.5 - y2 * ((4.0 + m) / 24.0 - y2 * ((16.0 + 44.0 * m + m2) / 720.0
             - y2 * (64.0 + 912.0 * m + 408.0 * m2 + m3) / 40320.0)))
    for it in range(kmax):
        s2 = s * s
        cc = c * c
        dd = d * d
        s2dd = s2 * dd
        den = 1.0 / (cc + s2dd)                # 1 - m s^4 = c² + s² d²
        s_n = 2.0 * s * c * d * den
        c_n = (cc - s2dd) * den
        d_n = (dd - m * s2 * cc) * den
        if k is not None and it >= k.min():
            more = it < k
            s = np.where(more, s_n, s)
            c = np.where(more, c_n, c)
            d = np.where(more, d_n, d)
        else:
            s, c, d = s_n, c_n, d_n
    return s, c, d


def _add_step(s, c, d, sv, cv, dv, m, m1):
    """Jacobi addition theorem: (sn, cn, dn)(u + v) from those of u and v, and
    the phase increment am(u + v) - am(u) (in (-π, π))."""
    den = 1.0 / (c * c + (s * s) * (cv * cv + m1 * (sv * sv)))   # 1 - m sn²u sn²v
    s1 = (s * cv * dv + sv * c * d) * den
    c1 = (c * cv - s * d * sv * dv) * den
    d1 = (d * dv - m * s * c * sv * cv) * den
    return s1, c1, d1, np.arctan2(s1 * c - c1 * s, c1 * c + s1 * s)


def _exp_ell(ux, uy, uz, I1, I2, I3):
    """Exact end point at time 1 (Jacobi elliptic functions), three distinct inertias.

    1-D component arrays.  Returns quaternion components and a mask of
    elements whose result is not finite (degenerate corners; the caller
    integrates those numerically).
    """
    return _ell_eval(_ell_setup(ux, uy, uz, I1, I2, I3), None)


def _ell_setup(ux, uy, uz, I1, I2, I3):
    """Per-geodesic constants of the elliptic solution from the identity with
    velocity u (time scale 1); :func:`_ell_eval` gives the point at time t."""
    n = ux.shape[0]
    # per-element axis order: lo < mid < hi
    h0 = (I1 >= I2) & (I1 >= I3)
    h1 = ~h0 & (I2 >= I3)
    l0 = (I1 < I2) & (I1 < I3)
    l1 = ~l0 & (I2 < I3)
    # index masks (booleans, not int index arrays: cheaper): hi, lo, mid axis
    Ilo = _sel(l0, l1, I1, I2, I3)
    Ihi = _sel(h0, h1, I1, I2, I3)
    Ib = I1 + I2 + I3 - Ilo - Ihi
    b0 = ~(h0 | l0)                  # hi and lo are always different axes
    b1 = ~(h1 | l1)
    Wlo = _sel(l0, l1, ux, uy, uz)
    Whi = _sel(h0, h1, ux, uy, uz)
    Wb = _sel(b0, b1, ux, uy, uz)
    Tlo = Ilo * Wlo * Wlo
    Thi = Ihi * Whi * Whi
    Tb = Ib * Wb * Wb
    twoE = Tlo + Tb + Thi
    G = np.sqrt(Ilo * Tlo + Ib * Tb + Ihi * Thi)
    Db = Tlo * (Ilo - Ib) + Thi * (Ihi - Ib)      # M² - 2E I_mid
    high = Db >= 0
    # regime axis c (M precesses about it), other extreme a, middle b
    Ia = np.where(high, Ilo, Ihi)
    Ic = np.where(high, Ihi, Ilo)
    Wa = np.where(high, Wlo, Whi)
    Wc = np.where(high, Whi, Wlo)
    Ta = np.where(high, Tlo, Thi)
    Tc = np.where(high, Thi, Tlo)
    dca = np.abs(Ic - Ia)
    dcb = np.abs(Ic - Ib)
    dba = np.abs(Ib - Ia)
    # |2E I_c - M²| and |M² - 2E I_a| as sums of non-negative terms
    Dc = Ta * dca + Tb * dcb
    Da = Tb * dba + Tc * dca
    ident = G == 0
    Gs = np.where(ident, 1.0, G)
    Das = np.where(ident, 1.0, Da)
    m = np.minimum(dba * Dc / (dcb * Das), 1.0)
    m1 = dca * np.abs(Db) / (dcb * Das)
    ms = np.where(ident, 0.5, m)
    m1s = np.where(ident, 0.5, m1)
    s = np.where(Wc < 0, -1.0, 1.0)
    a0 = np.where(high, l0, h0)
    a1 = np.where(high, l1, h1)
    c0 = np.where(high, h0, l0)
    c1 = np.where(high, h1, l1)
    b2 = ~(b0 | b1)
    # (ib - ia) mod 3 == 1: (a, b) in {(0, 1), (1, 2), (2, 0)}
    chi = np.where((a0 & b1) | (a1 & b2) | (b0 & ~(a0 | a1)), 1.0, -1.0)
    sgn = np.where(Ic > Ib, chi, -chi) * s
    IaIbIc = Ia * Ib * Ic
    nu = sgn * np.sqrt(dcb * Da / IaIbIc)
    sa = np.sqrt(Ia * dca)
    sb = np.sqrt(Ib * dcb)
    rDc = np.sqrt(Dc)
    Aa = rDc / sa
    Ab = rDc / sb
    Ac = np.sqrt(Da / (Ic * dca))
    # phase at t = 0: sn, cn, dn of u0 straight from Ω(0)
    X = Wa * sa
    Y = Wb * sb
    phi0 = np.arctan2(Y, X)
    rho = np.sqrt(X * X + Y * Y)
    rz = rho == 0
    rhos = np.where(rz, 1.0, rho)
    cn0 = np.where(rz, 1.0, X / rhos)
    sn0 = Y / rhos
    dn0 = np.sqrt(cn0 * cn0 + m1s * (sn0 * sn0))      # 1 - m sn0², no cancellation near m = 1
    kap = np.minimum(Ic * Ac / Gs, 1.0)
    d = np.arccosh(1.0 / np.sqrt(np.maximum(ms, 1e-300)))
    iG = 1.0 / Gs
    ex = np.where(c0, s, 0.0)
    ey = np.where(c1, s, 0.0)
    ez = np.where(c0 | c1, 0.0, s)
    B0 = _Bmin(ex, ey, ez, I1 * ux * iG, I2 * uy * iG, I3 * uz * iG)
    return dict(n=n, ident=ident, sn0=sn0, cn0=cn0, dn0=dn0, phi0=phi0, ms=ms, m1s=m1s,
                nu=nu, kap=kap, d=d, P=twoE / Gs, Q=(twoE - Gs * Gs / Ic) / Gs,
                aa=Ia * Dc / (Gs * Gs * dca), ka=Ia * Aa * iG, kb=Ib * Ab * iG,
                kc=s * Ic * Ac * iG, a0=a0, a1=a1, b0=b0, b1=b1, ex=ex, ey=ey, ez=ez,
                B0w=B0[0], B0x=B0[1], B0y=B0[2], B0z=B0[3])


_NO_B0 = ("n", "B0w", "B0x", "B0y", "B0z")


def _ell_take(C, j, skip=("n",)):
    """Constants of the elements j (index array)."""
    out = {k: v[j] for k, v in C.items() if k not in skip}
    out["n"] = int(np.size(j))
    return out


def _Bmin(ex, ey, ez, px, py, pz):
    """Minimal rotation taking the unit axis e to the unit vector p: (1 + e·p, e × p) normalised."""
    w = 1.0 + ex * px + ey * py + ez * pz
    bx = ey * pz - ez * py
    by = ez * px - ex * pz
    bz = ex * py - ey * px
    k = 1.0 / np.sqrt(2.0 * w)      # |(w, b)|² = 2 w for unit p
    return (w * k, bx * k, by * k, bz * k)


def _ell_eval(C, t, pre=None):
    """Point at time t (array, or None for 1) on the prepared elliptic geodesics.

    With ``pre`` (quaternion components, see :class:`Geodesics`) returns
    ``pre ⊗ Rot(n, ψ) ⊗ B(M(t))ᵀ`` instead, i.e. with ``B(m)`` replaced by
    ``pre`` (and ``pre`` itself where G = 0)."""
    n = C["n"]
    ident = C["ident"]
    sn0, cn0, dn0, phi0 = C["sn0"], C["cn0"], C["dn0"], C["phi0"]
    ms, m1s, kap, d = C["ms"], C["m1s"], C["kap"], C["d"]
    nu = C["nu"] if t is None else C["nu"] * t
    # phase at t = 1 by the addition theorem, after removing whole periods
    # ((sn, cn, dn)(u + 2K) = (-sn, -cn, dn), am(u + 2K) = am(u) + π), in pieces
    # of |ν| <= 2.5 so that each |Δφ| <= |piece| < π resolves the branch
    # (K >= π/2, so |ν| < π/2 never wraps and needs one piece)
    jper = np.zeros(n)
    nur = nu
    nsub = np.ones(n)
    longv = np.abs(nu) >= 0.5 * np.pi
    if np.any(longv):
        j = np.nonzero(longv)[0]
        Kq = special.ellipkm1(m1s[j])
        jj = np.round(nu[j] / (2.0 * Kq))             # K = ∞ on the separatrix: jper = 0
        jper[j] = jj
        nur = nu.copy()
        nur[j] = np.where(jj == 0, nu[j], nu[j] - jj * np.where(jj == 0, 0.0, 2.0 * Kq))
        nsub[j] = np.maximum(np.ceil(np.abs(nur[j]) * 0.4), 1.0)
        snv, cnv, dnv = _sncndn(nur / nsub, ms)
    else:
        snv, cnv, dnv = _sncndn(nu, ms)
    sn1, cn1, dn1, dphi = _add_step(sn0, cn0, dn0, snv, cnv, dnv, ms, m1s)
    multi = nsub > 1.0
    if np.any(multi):
        j = np.nonzero(multi)[0]
        s_, c_, d_, p_ = sn1[j], cn1[j], dn1[j], dphi[j]
        a_ = (snv[j], cnv[j], dnv[j], ms[j], m1s[j])
        nj = nsub[j]
        for k in range(1, int(nj.max())):
            s2, c2, d2, dp = _add_step(s_, c_, d_, *a_)
            more = k < nj
            s_ = np.where(more, s2, s_)
            c_ = np.where(more, c2, c_)
            d_ = np.where(more, d2, d_)
            p_ = p_ + np.where(more, dp, 0.0)
        sn1[j], cn1[j], dn1[j], dphi[j] = s_, c_, d_, p_
    wrap = jper != 0
    if np.any(wrap):
        sg = np.where(np.fmod(jper, 2.0) == 0, 1.0, -1.0)
        sn1 *= sg
        cn1 *= sg
    phi1 = phi0 + dphi + jper * np.pi       # dphi: the part within one period
    # ψ integral ∫_{φ0}^{φ1} κ / (1 + κ Δ(θ)) dθ by Gauss-Legendre where the
    # branch points θ = π/2 + kπ ± i acosh(m^-1/2) of Δ lie outside the
    # Bernstein ellipse that gives 1e-16
    cen = phi0 + 0.5 * dphi
    L = np.maximum(0.5 * np.abs(dphi), 1e-30)
    x = (0.5 * np.pi + np.pi * np.round((cen - 0.5 * np.pi) / np.pi) - cen) / L
    y = d / L
    y2 = y * y
    ea = 0.5 * (np.sqrt((x + 1.0) ** 2 + y2) + np.sqrt((x - 1.0) ** 2 + y2))
    lrho = np.log(ea + np.sqrt(ea * ea - 1.0))
    near = ~ident
    Jint = np.zeros(n)
    fast = np.zeros(n, dtype=bool)
    if np.any(wrap):
        # whole periods: jper ∫_0^π h by the trapezoidal rule (periodic analytic
        # integrand: error ~ exp(-2 N d))
        fullok = ~wrap
        lo_ = np.inf
        for NT, s2T in _TRAP:
            thr = 18.0 / NT
            sel = wrap & (d > thr) & (d <= lo_)
            lo_ = thr
            if not np.any(sel):
                continue
            j = np.nonzero(sel)[0]
            kc, mj = kap[j], m1s[j]
            acc = np.zeros(j.size)
            for s2 in s2T:
                acc += 1.0 / (1.0 + kc * np.sqrt((1.0 - s2) + mj * s2))
            Jint[j] = jper[j] * (np.pi / NT) * kc * acc
            fullok[j] = True
        near &= fullok
    lo_ = np.inf
    for N, (gx, gw) in _TIERS:
        thr = 36.0 / (2 * N)
        sel = near & (lrho > thr) & (lrho <= lo_)
        lo_ = thr
        if not np.any(sel):
            continue
        j = np.nonzero(sel)[0]
        fast[j] = True
        if j.size == n:
            hd, kc, cj, mj = 0.5 * dphi, kap, cen, m1s
        else:
            hd, kc, cj, mj = 0.5 * dphi[j], kap[j], cen[j], m1s[j]
        acc = np.zeros(j.size)
        # symmetric nodes ±x: one sin and one cos of the centre serve both
        sc, cc = np.sin(cj), np.cos(cj)
        for k in range(N // 2):
            x = hd * gx[N - 1 - k]
            sx, cx = np.sin(x), np.cos(x)
            a1 = sc * cx
            a2 = cc * sx
            for sth in (a1 + a2, a1 - a2):
                s2 = sth * sth
                acc += gw[k] / (1.0 + kc * np.sqrt((1.0 - s2) + mj * s2))
        Jint[j] += (hd * kc) * acc
    slow = ~fast & ~ident
    if np.any(slow):
        j = np.nonzero(slow)[0]
        a_ = (ms[j], m1s[j], kap[j], C["aa"][j], kap[j] * kap[j] * ms[j])
        Hhalf = _H_any(np.full(j.size, 0.5 * np.pi), *a_)
        Jint[j] = _ell_Hfull(phi1[j], *a_, Hhalf) - _ell_Hfull(phi0[j], *a_, Hhalf)
    nu1 = C["nu"]                                  # ψ(t) = t P - Q J(t) / ν(1)
    nus = np.where(nu1 == 0, 1.0, nu1)
    if t is None:
        psi = C["P"] - C["Q"] * Jint / nus
    else:
        psi = C["P"] * t - C["Q"] * Jint / nus
    # unit body momentum at t, in x, y, z
    Ma = C["ka"] * cn1
    Mb = C["kb"] * sn1
    Mc = C["kc"] * dn1
    a0, a1, b0, b1 = C["a0"], C["a1"], C["b0"], C["b1"]
    m1x = np.where(a0, Ma, np.where(b0, Mb, Mc))
    m1y = np.where(a1, Ma, np.where(b1, Mb, Mc))
    m1z = np.where(a0 | a1, np.where(b0 | b1, Mc, Mb), Ma)
    ex, ey, ez = C["ex"], C["ey"], C["ez"]
    B1 = _Bmin(ex, ey, ez, m1x, m1y, m1z)
    ch = np.cos(0.5 * psi)
    shh = np.sin(0.5 * psi)
    Z = (ch, shh * ex, shh * ey, shh * ez)
    if pre is None:
        q = _qmul(_qmul((C["B0w"], C["B0x"], C["B0y"], C["B0z"]), Z), _qconj(B1))
        if np.any(ident):
            q = (np.where(ident, 1.0, q[0]),) + tuple(np.where(ident, 0.0, c) for c in q[1:])
    else:
        q = _qmul(_qmul(pre, Z), _qconj(B1))
        if np.any(ident):
            q = tuple(np.where(ident, pre[k], q[k]) for k in range(4))
    # non-finite only in degenerate corners (e.g. exactly on the separatrix
    # with the phase at its limit): the caller integrates those numerically
    bad = ~(np.isfinite(q[0]) & np.isfinite(q[1]) & np.isfinite(q[2]) & np.isfinite(q[3]))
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
    """End point at time 1 of the left-invariant geodesic from the identity
    (1-D component arrays -> quaternion components), in cache-sized blocks."""
    n = ux.shape[0]
    if n <= _EXP_CHUNK:
        return _exp_id_block(ux, uy, uz, I1, I2, I3)
    out = [np.empty(n) for _ in range(4)]
    for a in range(0, n, _EXP_CHUNK):
        sl = slice(a, a + _EXP_CHUNK)
        r = _exp_id_block(ux[sl], uy[sl], uz[sl], I1[sl], I2[sl], I3[sl])
        for k in range(4):
            out[k][sl] = r[k]
    return tuple(out)


def _exp_id_block(ux, uy, uz, I1, I2, I3):
    """End point at time 1 of the left-invariant geodesic from the identity.

    1-D component arrays; returns quaternion components (w, x, y, z).
    """
    n = ux.shape[0]
    out = [np.empty(n) for _ in range(4)]
    e12 = I1 == I2
    e13 = I1 == I3
    e23 = I2 == I3
    sym = e12 | e13 | e23
    if np.any(sym):
        c = np.where(e23, 0, np.where(e13, 1, 2))
        idx = np.nonzero(sym)[0]
        r = _exp_sym(ux[idx], uy[idx], uz[idx], I1[idx], I2[idx], I3[idx], c[idx])
        for k in range(4):
            out[k][idx] = r[k]
    gen = ~sym
    if not np.any(sym):                  # common case: no gather / scatter
        r, bad = _exp_ell(ux, uy, uz, I1, I2, I3)
        if not np.any(bad):
            return r
        out = [c.copy() for c in r]
        idx = np.arange(n)
        bad_all = bad
    elif np.any(gen):
        idx = np.nonzero(gen)[0]
        r, bad_all = _exp_ell(ux[idx], uy[idx], uz[idx], I1[idx], I2[idx], I3[idx])
        for k in range(4):
            out[k][idx] = r[k]
    if np.any(gen):
        bad = bad_all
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

def _rot_inv(q, v):
    """Rotate 3-vectors by the inverse of quaternions q (component tuples)."""
    w, x, y, z = q
    vx, vy, vz = v
    # t = 2 (-qv) × v ; v' = v + w t + (-qv) × t
    tx = 2.0 * (-y * vz + z * vy)
    ty = 2.0 * (-z * vx + x * vz)
    tz = 2.0 * (-x * vy + y * vx)
    return (vx + w * tx + (-y * tz + z * ty),
            vy + w * ty + (-z * tx + x * tz),
            vz + w * tz + (-x * ty + y * tx))


def _eval(u, I, r):
    """End point q = exp_id(u) and residual F = Log(q⁻¹ r)."""
    q = _exp_id(u[0], u[1], u[2], *I)
    return _qlog(*_qmul(_qconj(q), r)), q


def _norm3(f):
    return np.sqrt(f[0] * f[0] + f[1] * f[1] + f[2] * f[2])


def _inv3(J):
    a, b, c, d, e, f, g, h, i = J
    A = e * i - f * h
    B = f * g - d * i
    C = d * h - e * g
    det = a * A + b * B + c * C
    k = 1.0 / np.where(det == 0, 1e-300, det)
    return (A * k, (c * h - b * i) * k, (b * f - c * e) * k,
            B * k, (a * i - c * g) * k, (c * d - a * f) * k,
            C * k, (b * g - a * h) * k, (a * e - b * d) * k)


def _mat3(A, B):
    return tuple(A[3 * i] * B[j] + A[3 * i + 1] * B[3 + j] + A[3 * i + 2] * B[6 + j]
                 for i in range(3) for j in range(3))


def _fd_dir(u, I):
    """Unit direction e3 ∝ u × I⁻¹((I u) × u) of the forward-difference column,
    its step h and the mask where it is used (:func:`_step_matrix` and the line
    search's end points evaluated ahead both take them from here: the same bits)."""
    I1, I2, I3 = I
    ux, uy, uz = u
    mx, my, mz = I1 * ux, I2 * uy, I3 * uz
    d2 = ((my * uz - mz * uy) / I1, (mz * ux - mx * uz) / I2, (mx * uy - my * ux) / I3)
    d3 = (uy * d2[2] - uz * d2[1], uz * d2[0] - ux * d2[2], ux * d2[1] - uy * d2[0])
    nu_ = _norm3(u)
    n2 = _norm3(d2)
    n3 = _norm3(d3)
    good = (n3 > 1e-3 * nu_ * n2) & (nu_ > 1e-6)
    hs = 1e-7 * np.maximum(1.0, nu_)
    n3s = np.where(good, n3, 1.0)
    return tuple(d3[k] / n3s for k in range(3)), hs, good


_SPEC_MAX = 2048     # line search: evaluate the next Jacobian's end point ahead below this batch size ...
_SPEC_RN = 1e-7      # ... for elements whose residual is above this (else they converge)


def _step_matrix(u, I, q, JE_old=None, have_old=None, sy=None, pre=None):
    """Newton step matrix K (d = K F, u_new = u + d) and the Jacobian J_E of
    u -> end point (body frame), both as row-major 9-tuples.

    With ξ = q⁻¹ dq: two directions are exact from the symmetries of the
    problem: scaling u -> (1+ε) u moves the end point along the geodesic
    (δ1 = u, ξ1 = Ω(1) = I⁻¹ q⁻¹ (I u) q), and shifting the start along the
    geodesic (u -> Ω(ε)) gives δ2 = I⁻¹((I u) × u), ξ2 = Ω(1) - q⁻¹ u q.  The
    third direction δ3 ∝ δ1 × δ2 uses the previous iterate's J_E where given
    (``have_old``), else a forward difference.  Where δ1, δ2 are (nearly)
    parallel all three columns are forward differences along x, y, z.
    """
    I1, I2, I3 = I
    ux, uy, uz = u
    mx, my, mz = I1 * ux, I2 * uy, I3 * uz
    M1 = _rot_inv(q, (mx, my, mz))
    W1 = (M1[0] / I1, M1[1] / I2, M1[2] / I3)
    d2 = ((my * uz - mz * uy) / I1, (mz * ux - mx * uz) / I2, (mx * uy - my * ux) / I3)
    uq = _rot_inv(q, u)
    x2 = (W1[0] - uq[0], W1[1] - uq[1], W1[2] - uq[2])
    e3all, hs, good = _fd_dir(u, I)
    n = ux.shape[0]
    K = [np.zeros(n) for _ in range(9)]
    JE = [np.zeros(n) for _ in range(9)]
    qc = _qconj(q)
    j = np.nonzero(good)[0]
    if j.size:
        e3 = tuple(c[j] for c in e3all)                     # unit direction
        x3 = [np.empty(j.size) for _ in range(3)]
        if have_old is None:
            fd = np.ones(j.size, dtype=bool)
        else:
            fd = ~have_old[j]
            o = np.nonzero(~fd)[0]
            if o.size:
                Jo = tuple(c[j[o]] for c in JE_old)
                eo = tuple(c[o] for c in e3)
                for k in range(3):
                    x3[k][o] = Jo[3 * k] * eo[0] + Jo[3 * k + 1] * eo[1] + Jo[3 * k + 2] * eo[2]
                if sy is not None:
                    # secant (Broyden) correction of the carried column: J s = y,
                    # applied along e3 only, so the exact columns stay exact
                    jo = j[o]
                    s_ = tuple(c[jo] for c in sy[:3])
                    y_ = tuple(c[jo] for c in sy[3:])
                    es = eo[0] * s_[0] + eo[1] * s_[1] + eo[2] * s_[2]
                    ok_ = np.abs(es) > 0.2 * _norm3(s_)
                    inv = np.where(ok_, 1.0 / np.where(ok_, es, 1.0), 0.0)
                    for k in range(3):
                        Js = Jo[3 * k] * s_[0] + Jo[3 * k + 1] * s_[1] + Jo[3 * k + 2] * s_[2]
                        x3[k][o] += (y_[k] - Js) * inv
        f = np.nonzero(fd)[0]
        if f.size:
            jf = j[f]
            h = hs[jf]
            if pre is not None and pre[1][jf].any():
                # end points exp(u + h e3) computed ahead by the line search
                # (same u, same expressions: the same bits)
                hp = pre[1][jf]
                qp = [c[jf].copy() for c in pre[0]]
                nf = np.nonzero(~hp)[0]
                if nf.size:
                    jn = jf[nf]
                    up = tuple(u[k][jn] + h[nf] * e3[k][f[nf]] for k in range(3))
                    qn = _exp_id(*up, *_sub(I, jn))
                    for k in range(4):
                        qp[k][nf] = qn[k]
            else:
                up = tuple(u[k][jf] + h * e3[k][f] for k in range(3))
                qp = _exp_id(*up, *_sub(I, jf))
            xf = _qlog(*_qmul(_sub(qc, jf), qp))
            for k in range(3):
                x3[k][f] = xf[k] / h
        Xi = (W1[0][j], x2[0][j], x3[0], W1[1][j], x2[1][j], x3[1], W1[2][j], x2[2][j], x3[2])
        De = (ux[j], d2[0][j], e3[0], uy[j], d2[1][j], e3[1], uz[j], d2[2][j], e3[2])
        Kj = _mat3(De, _inv3(Xi))
        Jj = _mat3(Xi, _inv3(De))
        for k in range(9):
            K[k][j] = Kj[k]
            JE[k][j] = Jj[k]
    j = np.nonzero(~good)[0]
    if j.size:
        cols = []
        for c in range(3):
            up = [u[k][j] for k in range(3)]
            up[c] = up[c] + hs[j]
            qp = _exp_id(*up, *_sub(I, j))
            cols.append(tuple(x / hs[j] for x in _qlog(*_qmul(_sub(qc, j), qp))))
        Xi = (cols[0][0], cols[1][0], cols[2][0],
              cols[0][1], cols[1][1], cols[2][1],
              cols[0][2], cols[1][2], cols[2][2])
        Kj = _inv3(Xi)
        for k in range(9):
            K[k][j] = Kj[k]
            JE[k][j] = Xi[k]
    return K, JE


def _newton(r, I1, I2, I3, u, tol, max_iter, state=None, want_state=False):
    """Damped Newton on F(u) = Log(exp_id(u)⁻¹ r) = 0.

    With ξ = q⁻¹ dq the body-frame derivative of the end point,
    dF = -J_l(F)⁻¹ ξ, and J_l(F) F = F, so the exact Newton step is
    d = J⁻¹ F with J the Jacobian of u -> ξ (see :func:`_step_matrix`: two
    columns exact, the third by one forward difference at the first iterate and
    carried over from the previous iterate afterwards).  Steps are capped at
    1 rad and shortened (x 1/4, up to 5 times) until the residual decreases.  Whole-batch, with the active set compressed as
    elements converge.  Returns (u, residual, residual norm), and with
    ``want_state`` also ``(q,)``, the end points at u, which a following solve
    from the same u and metric takes as ``state`` instead of re-evaluating them.

    Small batches (per-call overhead dominates): the remaining step lengths of
    a line search are evaluated in one exp call (``_LS_FUSE``), and the
    full-step candidates' call also evaluates the forward-difference end point
    the next Jacobian needs (``_SPEC_MAX``); both give the same bits as the
    plain path.
    """
    I = (I1, I2, I3)
    n = u[0].shape[0]
    u = [c.copy() for c in u]
    JEall = [np.zeros(n) for _ in range(9)]
    have = np.zeros(n, dtype=bool)        # J_E of an earlier iterate stored
    SY = [np.zeros(n) for _ in range(6)]  # last step s and end-point change y
    if state is None:
        res, q = _eval(u, I, r)
    else:
        # same u and metric as the end of a previous solve (continuation in the
        # target): its end point carries over (the same bits as re-evaluating
        # it), only r changed.  (Carrying the Jacobian over too was tried: it
        # changes the continuation path and lost pairs at 170°.)
        q = tuple(c.copy() for c in state[0])
        res = _qlog(*_qmul(_qconj(q), r))
    res = list(res)
    q = list(q)
    rn = _norm3(res)
    PQ = None                             # end points exp(u + h e3) evaluated ahead ...
    pre_ok = np.zeros(n, dtype=bool)      # ... valid for the current u
    act = np.nonzero(rn > tol)[0]
    for _it in range(max_iter):
        if act.size == 0:
            break
        a = act
        ua = [u[k][a] for k in range(3)]
        Ia = _sub(I, a)
        ra = _sub(r, a)
        f0 = _sub(res, a)
        rn0 = rn[a]
        K, JEa = _step_matrix(ua, Ia, _sub(q, a), _sub(JEall, a), have[a], _sub(SY, a),
                              None if PQ is None else (_sub(PQ, a), pre_ok[a]))
        pre_ok[a] = False
        for k in range(9):
            JEall[k][a] = JEa[k]
        d = tuple(K[3 * i] * f0[0] + K[3 * i + 1] * f0[1] + K[3 * i + 2] * f0[2] for i in range(3))
        dn = _norm3(d)
        sc = np.where(dn > 1.0, 1.0 / np.maximum(dn, 1e-300), 1.0)
        d = tuple(c * sc for c in d)
        lam = np.ones(a.size)
        pend = np.arange(a.size)
        newu = [c.copy() for c in ua]
        newf = [c.copy() for c in f0]
        newq = [c.copy() for c in _sub(q, a)]
        newrn = rn0.copy()
        moved = np.zeros(a.size, dtype=bool)

        def accept(gp, rows, cand, fc, qc, rc):
            """Elements ``gp`` take the candidates ``rows`` (a mask or indices)."""
            for k in range(3):
                newu[k][gp] = cand[k][rows]
                newf[k][gp] = fc[k][rows]
            for k in range(4):
                newq[k][gp] = qc[k][rows]
            newrn[gp] = rc[rows]
            moved[gp] = True

        spec = None
        for _ls in range(6):
            cand = [ua[k][pend] + lam[pend] * d[k][pend] for k in range(3)]
            if _ls == 0 and a.size <= _SPEC_MAX:
                # small batch (per-call overhead dominates): evaluate ahead, in
                # the same exp call, the forward-difference end point that the
                # next iteration's Jacobian needs at the full step
                e3c, hc, gc = _fd_dir(cand, Ia)
                long_ = (_norm3(tuple(cand[k] - ua[k] for k in range(3)))
                         > _CARRY * np.maximum(_norm3(cand), 0.1))
                spec = np.nonzero(gc & long_ & (rn0 > _SPEC_RN))[0]
                m_ = a.size
                allu = [np.concatenate((cand[k], cand[k][spec] + hc[spec] * e3c[k][spec]))
                        for k in range(3)]
                Iall = tuple(np.concatenate((c, c[spec])) for c in Ia)
                qall = _exp_id(*allu, *Iall)
                qc = tuple(c[:m_] for c in qall)
                qs = tuple(c[m_:] for c in qall)
                fc = _qlog(*_qmul(_qconj(qc), ra))
            else:
                fc, qc = _eval(cand, _sub(Ia, pend), _sub(ra, pend))
            rc = _norm3(fc)
            good = (rc < rn0[pend]) & np.isfinite(rc)
            gp = pend[good]
            if spec is not None and _ls == 0:
                # keep the speculative end points of the elements that moved
                if PQ is None:
                    PQ = tuple(np.zeros(n) for _ in range(4))
                acc_ = good[spec]
                ja = a[spec[acc_]]
                for k in range(4):
                    PQ[k][ja] = qs[k][acc_]
                pre_ok[ja] = True
            accept(gp, good, cand, fc, qc, rc)
            pend = pend[~good]
            if pend.size == 0:
                break
            lam[pend] *= 0.25
            nrest = 5 - _ls
            if 0 < nrest and pend.size * nrest <= _LS_FUSE:
                # few left: all remaining step lengths in one exp call (the
                # per-call overhead dominates); the first that decreases |F|
                # wins, exactly as the sequential search would choose
                m_ = pend.size
                lk = np.concatenate([lam[pend] * 0.25 ** i for i in range(nrest)])
                cand = [np.tile(ua[k][pend], nrest) + lk * np.tile(d[k][pend], nrest)
                        for k in range(3)]
                fc, qc = _eval(cand, tuple(np.tile(c[pend], nrest) for c in Ia),
                               tuple(np.tile(c[pend], nrest) for c in ra))
                rc = _norm3(fc)
                goodm = ((rc < np.tile(rn0[pend], nrest)) & np.isfinite(rc)).reshape(nrest, m_)
                anyg = goodm.any(axis=0)
                sel = np.argmax(goodm, axis=0) * m_ + np.arange(m_)
                sel = sel[anyg]
                accept(pend[anyg], sel, cand, fc, qc, rc)
                break
        yv = _qlog(*_qmul(_qconj(_sub(q, a)), newq))
        for k in range(3):
            SY[k][a] = newu[k] - ua[k]
            SY[3 + k][a] = yv[k]
            u[k][a] = newu[k]
            res[k][a] = newf[k]
        for k in range(4):
            q[k][a] = newq[k]
        rn[a] = newrn
        # a failed line search with a transported column retries with a fresh one
        retry = ~moved & have[a]
        # carry J_E over only after a short step (its error is O(step))
        have[a] = moved & (_norm3(tuple(c[a] for c in SY[:3]))
                           <= _CARRY * np.maximum(_norm3(newu), 0.1))
        act = a[(moved | retry) & (newrn > tol)]
    if want_state:
        return u, res, rn, (q,)
    return u, res, rn


def _sub(t, j):
    return tuple(c[j] for c in t)


def _energy3(u, I1, I2, I3):
    return 0.5 * (I1 * u[0] * u[0] + I2 * u[1] * u[1] + I3 * u[2] * u[2])


def _cont_target(r, w, I, u_start, K, tol, max_iter):
    """Continuation in the target: solve exp_id(u) = Exp(s w), s = 1/K, ..., 1."""
    u = u_start
    st = None
    for k in range(1, K + 1):
        s = k / K
        rs = r if k == K else _qexp(s * w[0], s * w[1], s * w[2])
        u, res, rn, st = _newton(rs, *I, u, tol if k == K else _STAGE_TOL,
                                 max_iter if k == K else _STAGE_ITER, st, True)
    return u, rn


def _cont_metric(r, w, I, K, tol, max_iter):
    """Continuation in the metric from the bi-invariant one: I(s) = I^s."""
    L = tuple(np.log(c) for c in I)
    u = w
    for k in range(1, K + 1):
        s = k / K
        Is = tuple(np.exp(s * c) for c in L)
        u, res, rn = _newton(r, *Is, u, tol if k == K else _STAGE_TOL,
                             max_iter if k == K else _STAGE_ITER)
    return u, rn


# shooting parameters (tuned on the benchmark batch and the 170° / [0.05, 20] test set)
_RESTART_STACK = 64    # fixed restarts: one stacked Newton batch up to this many elements
_FIRST_ITER = 8        # Newton iterations before an element goes to continuation
_CARRY = 0.02          # carry J_E over steps shorter than this fraction of |u|
_LS_FUSE = 4096       # line search: fuse the remaining step lengths below this many evaluations
_STAGE_TOL = 1e-3      # intermediate continuation stages: residual target ...
_STAGE_ITER = 4        # ... and iteration cap
_TARGET_K = (8, 32)    # stage counts of the continuation in the target
_METRIC_K = (4,)       # stage counts of the continuation in the metric


def _series_start(w, I1, I2, I3, want_mask=False):
    """Start for Newton from the series Log exp_id(u) = u + Ω1/2 + Ω2/6 + u×Ω1/12 + O(u⁴)
    (Ω1 = I⁻¹((Iu)×u), Ω2 = I⁻¹((IΩ1)×u + (Iu)×Ω1)), inverted by three
    fixed-point sweeps; used where the correction is < 0.3 |w| and the sweeps
    settle, else w itself."""
    u = w
    prev = w
    for _ in range(3):
        prev = u
        c = _series_corr(u, I1, I2, I3)
        u = (w[0] - c[0], w[1] - c[1], w[2] - c[2])
    c2 = _norm3(c)
    moved = _norm3(tuple(u[k] - prev[k] for k in range(3)))
    wn = _norm3(w)
    safe = (c2 <= 0.3 * wn) & (moved <= 0.1 * c2 + 1e-300)
    out = [np.where(safe, u[k], w[k]) for k in range(3)]
    # where the sweeps do not settle (strong anisotropy: their contraction
    # factor exceeds 1), invert the same series by Newton (cheap: no special
    # functions); used where that converges to a small correction
    j = np.nonzero(~safe & (wn > 0))[0]
    if j.size:
        wj = tuple(c[j] for c in w)
        Ij = (I1[j], I2[j], I3[j])
        uj = _series_newton(wj, Ij, _SERIES_NEWTON_ITER)
        cj = _norm3(tuple(uj[k] - wj[k] for k in range(3)))
        fj = _series_corr(uj, *Ij)
        rj = _norm3(tuple(uj[k] + fj[k] - wj[k] for k in range(3)))
        use = np.isfinite(rj) & (rj <= 1e-8 * wn[j]) & (cj <= _SERIES_NEWTON_MAX * wn[j])
        ju = j[use]
        for k in range(3):
            out[k][ju] = uj[k][use]
        if want_mask:
            mask = np.zeros(wn.shape, dtype=bool)
            mask[ju] = True
            return tuple(out), mask
    if want_mask:
        return tuple(out), np.zeros(wn.shape, dtype=bool)
    return tuple(out)


_SERIES_NEWTON_ITER = 6     # Newton iterations inverting the series start
_FAR = 0.3                  # (see _log_id)
_SERIES_NEWTON_MAX = 0.5    # ... used where its correction is below this fraction of |w|


def _series_corr(u, I1, I2, I3):
    """Ω1/2 + Ω2/6 + u×Ω1/12 (the series of Log exp_id(u) - u to third order)."""
    ux, uy, uz = u
    mx, my, mz = I1 * ux, I2 * uy, I3 * uz
    ax = (my * uz - mz * uy) / I1
    ay = (mz * ux - mx * uz) / I2
    az = (mx * uy - my * ux) / I3
    nx, ny, nz = I1 * ax, I2 * ay, I3 * az
    bx = (ny * uz - nz * uy + my * az - mz * ay) / I1
    by = (nz * ux - nx * uz + mz * ax - mx * az) / I2
    bz = (nx * uy - ny * ux + mx * ay - my * ax) / I3
    cx = uy * az - uz * ay
    cy = uz * ax - ux * az
    cz = ux * ay - uy * ax
    return (0.5 * ax + bx / 6.0 + cx / 12.0, 0.5 * ay + by / 6.0 + cy / 12.0,
            0.5 * az + bz / 6.0 + cz / 12.0)


def _series_newton(w, I, iters):
    """Solve u + corr(u) = w by Newton from u = w (Jacobian by forward differences
    of the cubic series), elements leaving once |F| <= 1e-10 |w|."""
    uf = [c.copy() for c in w]
    wn = _norm3(w)
    act = np.arange(w[0].shape[0])
    for _ in range(iters):
        # elements drop out once converged (elementwise: no batch dependence)
        u = tuple(c[act] for c in uf)
        Ia = tuple(c[act] for c in I)
        f = _series_corr(u, *Ia)
        F = tuple(u[k] + f[k] - w[k][act] for k in range(3))
        more = ~(_norm3(F) <= 1e-10 * wn[act])      # (the series itself is far less exact)
        if not more.all():
            act = act[more]
            if act.size == 0:
                break
            u = tuple(c[more] for c in u)
            F = tuple(c[more] for c in F)
            Ia = tuple(c[more] for c in Ia)
            f = tuple(c[more] for c in f)
        h = 1e-6 * np.maximum(_norm3(u), 1e-3)
        ih = 1.0 / h
        cols = []
        for c in range(3):
            up = list(u)
            up[c] = u[c] + h
            fp = _series_corr(up, *Ia)
            cols.append(tuple((fp[k] - f[k]) * ih + (1.0 if k == c else 0.0) for k in range(3)))
        J = (cols[0][0], cols[1][0], cols[2][0],
             cols[0][1], cols[1][1], cols[2][1],
             cols[0][2], cols[1][2], cols[2][2])
        K = _inv3(J)
        for i in range(3):
            uf[i][act] = u[i] - (K[3 * i] * F[0] + K[3 * i + 1] * F[1] + K[3 * i + 2] * F[2])
    return tuple(uf)


def _log_id(r, I1, I2, I3, tol=1e-11, max_iter=30):
    """Shooting log from the identity: u with exp_id(u) = r.  Returns (u 3-tuple, ok).

    Candidates (each a damped Newton solve), in this fixed order: Newton from
    the bi-invariant Log r; for elements that failed or whose energy exceeds
    that of the one-parameter-subgroup path (an upper bound of the minimum),
    continuation in the target (8 then 32 stages) and in the metric (4
    stages), for angles > 90° Newton from the long-way Log, and for what is
    still unsolved Newton from 8 fixed offsets around Log r (stopping at the
    first success).  The converged candidate of least energy wins (ties:
    first in that order).
    """
    I = (I1, I2, I3)
    w0 = _qlog(*r)
    Ebound = _energy3(w0, *I) * (1.0 + 1e-9)
    g0, gn = _series_start(w0, I1, I2, I3, want_mask=True)
    u, res, rn = _newton(r, *I, g0, tol, min(max_iter, _FIRST_ITER))
    u = list(u)
    ok = rn <= tol
    E = np.where(ok, _energy3(u, *I), np.inf)
    # starts from the series inverted by Newton (strong anisotropy) that failed
    # or ended far from where they started: also Newton from Log r (the start
    # the sweeps fall back to), the least energy wins
    far = gn & (~ok | (_norm3(tuple(u[k] - g0[k] for k in range(3))) > _FAR * _norm3(w0)))
    j = np.nonzero(far)[0]
    suspect = np.zeros(far.shape, dtype=bool)
    if j.size:
        uc, resc, rnc = _newton(_sub(r, j), *_sub(I, j), _sub(w0, j), tol, min(max_iter, _FIRST_ITER))
        okc = rnc <= tol
        Ec = np.where(okc, _energy3(uc, *_sub(I, j)), np.inf)
        take = (okc & (Ec < E[j] * (1.0 - 1e-9))) | (~ok[j] & ~okc & (rnc < rn[j]))
        jj = j[take]
        for c in range(3):
            u[c][jj] = uc[c][take]
        E[jj] = Ec[take]
        rn[jj] = rnc[take]
        ok[jj] = okc[take]
        # where Newton from Log r fails, continuation runs as it would have
        suspect[j[~okc]] = True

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
    j = np.nonzero(~ok | (E > Ebound) | suspect)[0]
    for K in _TARGET_K:
        if j.size == 0:
            break
        zero = np.zeros(j.size)
        uc, rnc = _cont_target(_sub(r, j), _sub(w0, j), _sub(I, j), [zero, zero, zero], K, tol, max_iter)
        consider(j, uc, rnc)
        suspect[:] = False
        j = np.nonzero(~ok | (E > Ebound))[0]
    # 2. continuation in the metric
    for K in _METRIC_K:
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
    # 4. fixed restarts around Log r for what is left (folds of the continuation paths)
    j = np.nonzero(~ok)[0]
    if 0 < j.size <= _RESTART_STACK:
        # few left: all restarts in one Newton batch (per-call overhead
        # dominates), then taken in order for the elements still failing:
        # the same results as the sequential loop below
        nr = len(_RESTARTS)
        m_ = j.size
        scale = np.maximum(th[j], 0.3)
        st = tuple(np.concatenate([w0[k][j] + scale * dlt[k] for dlt in _RESTARTS]) for k in range(3))
        jt = np.tile(j, nr)
        uc, resc, rnc = _newton(_sub(r, jt), *_sub(I, jt), st, tol, min(max_iter, 15))
        for i in range(nr):
            if j.size == 0:
                break
            rows = i * m_ + np.searchsorted(jt[:m_], j)   # rows of the still-failing elements
            consider(j, tuple(c[rows] for c in uc), rnc[rows])
            j = j[~ok[j]]
        j = j[:0]
    if j.size:
        for dlt in _RESTARTS:
            if j.size == 0:
                break
            scale = np.maximum(th[j], 0.3)   # (codec helper: recomputed as j shrinks)
            st = tuple(w0[k][j] + scale * dlt[k] for k in range(3))
            uc, resc, rnc = _newton(_sub(r, j), *_sub(I, j), st, tol, min(max_iter, 15))
            consider(j, uc, rnc)
            j = j[~ok[j]]
    bad = ~ok & ~(np.isfinite(u[0]) & np.isfinite(u[1]) & np.isfinite(u[2]))
    for k in range(3):
        u[k] = np.where(bad, w0[k], u[k])
    return tuple(u), ok


# deterministic restart offsets (relative to max(|Log r|, 0.3)), fixed once
_RESTARTS = tuple(tuple(c) for c in 0.7 * np.random.default_rng(20261213).normal(size=(8, 3)))



# ---------------------------------------------------------------------------
# compiled kernels (geoanim._ckernel): dispatch, fallbacks, lean entry points
# ---------------------------------------------------------------------------

_F64 = np.dtype(np.float64)
_MAXI = 1 << 30


def _take(x, j, n):
    """Rows j of a flat per-element argument (array of n values, or a scalar)."""
    return np.broadcast_to(np.asarray(x), (n,))[j]


def _exp_ck(P, V, B, G, S, T, normalize):
    """exp(p, t·v) by the C kernel on flat inputs (P (n, 4), V (n, 3); B, G, S,
    T arrays of n values or scalars; ``normalize``: P not yet normalised).
    Elements whose exact solution is not finite are recomputed by the NumPy
    path.  Returns (n, 4), or None where the inputs are invalid (the caller
    validates them in Python and raises)."""
    n = P.shape[0]
    out = np.empty((n, 4))
    bad = np.empty(n, dtype=np.int8)
    code, nbad = _CK.exp(P, V, B, G, S, T, normalize, out, bad)
    if code:
        return None
    if nbad:
        j = np.flatnonzero(bad)
        Pj = _unit(P[j], "p") if normalize else P[j]
        out[j] = _exp_flat_np(Pj, V[j], _take(B, j, n), _take(G, j, n), _take(S, j, n), (j.size,),
                              None if T is None else _take(T, j, n))
    return out


def _log_ck(P, Q, B, G, S, tol, max_iter, normalize):
    """log by the C kernel (every candidate of :func:`_log_id`, element by
    element); the elements it did not solve (no candidate converged, or a
    non-finite exp on the way) are solved again by the NumPy
    :func:`_log_flat_np`, which decides their ``ok`` and best-effort ``v``.
    Returns (v (n, 3), ok (n,)), or None where the inputs are invalid."""
    n = P.shape[0]
    v = np.empty((n, 3))
    ok = np.empty(n, dtype=bool)
    code, nrej = _CK.log(P, Q, B, G, S, tol, min(max_iter, _MAXI), normalize, v, ok)
    if code:
        return None
    if nrej:
        j = np.flatnonzero(~ok)
        Pj, Qj = P[j], Q[j]
        if normalize:
            Pj, Qj = _unit(Pj, "p"), _unit(Qj, "q")
        vj, okj = _log_flat_np(Pj, Qj, _take(B, j, n), _take(G, j, n), _take(S, j, n), (j.size,),
                               tol, max_iter)
        v[j] = vj
        ok[j] = okj
    return v, ok


def _lean_q(x):
    return type(x) is np.ndarray and x.dtype == _F64 and x.ndim >= 1 and x.flags.c_contiguous


def _lean_par(x, lead):
    """beta / gamma / t for the lean path: a Python number or a float64
    C-contiguous array of the leading shape; None otherwise."""
    tx = type(x)
    if tx is float or tx is int or tx is np.float64:
        return float(x)
    if tx is np.ndarray and x.dtype == _F64 and x.shape == lead and x.flags.c_contiguous:
        return x.reshape(-1)
    return None


def _lean_side(side, lead):
    if type(side) is str:
        return 0 if side == "left" else (1 if side == "right" else None)
    if (type(side) is np.ndarray and side.dtype.kind in "biu" and side.dtype.isnative
            and side.shape == lead and side.flags.c_contiguous):
        return side.reshape(-1)
    return None


def _lean_args(p, other, beta, gamma, side, width):
    """Arguments for the C kernel straight from the caller's arrays when they
    need no broadcasting or conversion (the validation is done in C); else None."""
    if not (_lean_q(p) and _lean_q(other) and p.shape[-1] == 4 and other.shape[-1] == width
            and p.shape[:-1] == other.shape[:-1]):
        return None
    lead = p.shape[:-1]
    b = _lean_par(beta, lead)
    g = _lean_par(gamma, lead)
    s = _lean_side(side, lead)
    if b is None or g is None or s is None:
        return None
    return lead, p.reshape(-1, 4), other.reshape(-1, width), b, g, s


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
    if _CK is not None:
        a = _lean_args(p, v, beta, gamma, side, 3)
        if a is not None:
            out = _exp_ck(*a[1:], None, True)
            if out is not None:
                return out.reshape(a[0] + (4,))
    p = _unit(p, "p")
    v = _float_array(v, "v", 3)
    b, g, s, shape = _prep(p, beta, gamma, side, [v.shape[:-1]], "p, v, beta, gamma, side")
    return _exp_flat(p, v, b, g, s, shape).reshape(shape + (4,))


_EXP_CHUNK = 16384  # exp works in blocks of this many elements (16384: ~6 % faster than 8192)


def _exp_flat(p, v, b, g, s, shape, t=None):
    """exp(p, v) (or exp(p, t·v) with ``t`` given) on flattened, broadcast inputs -> (n, 4)."""
    if _CK is None:
        return _exp_flat_np(p, v, b, g, s, shape, t)
    T = None if t is None else _flat(t, shape)
    return _exp_ck(_flat(p, shape, 4), _flat(v, shape, 3), _flat(b, shape), _flat(g, shape),
                   _flat(s, shape), T, False)


def _exp_flat_np(p, v, b, g, s, shape, t=None):
    """The NumPy path of :func:`_exp_flat`."""
    # row-major (n, 4) / (n, 3) views (no copy when the inputs already have the
    # full shape); the chunks read their columns with a stride
    P = _flat(p, shape, 4)
    V = _flat(v, shape, 3)
    B = _flat(b, shape)
    G = _flat(g, shape)
    S = _flat(s, shape)
    T = None if t is None else _flat(t, shape)
    n = B.shape[0]
    out = np.empty((4, n))
    for a in range(0, n, _EXP_CHUNK):
        sl = slice(a, a + _EXP_CHUNK)
        Sc = S[sl]
        sg = np.where(Sc, -1.0, 1.0)
        Bc = B[sl]
        Vc = V[sl]
        # sg = ±1: (sg·t)·v is bitwise sg·(t·v)
        f = sg if T is None else sg * T[sl]
        e = _exp_id(f * Vc[:, 0], f * Vc[:, 1], f * Vc[:, 2], np.ones_like(Bc), Bc, G[sl])
        Pc = P[sl]
        pw, px, py, pz = Pc[:, 0], Pc[:, 1], Pc[:, 2], Pc[:, 3]
        ew, ex, ey, ez = e
        # left p·e, right conj(e)·p in one pass: both are
        # (pw ew - sg pv·ev, sg pw ev + ew pv + pv × ev), sg = +1 left, -1 right
        spw = sg * pw
        out[0, sl] = pw * ew - sg * (px * ex + py * ey + pz * ez)
        out[1, sl] = spw * ex + ew * px + (py * ez - pz * ey)
        out[2, sl] = spw * ey + ew * py + (pz * ex - px * ez)
        out[3, sl] = spw * ez + ew * pz + (px * ey - py * ex)
    return out.T


def log(p, q, beta, gamma, side, *, tol=1e-11, max_iter=30):
    """Riemannian logarithm by shooting: initial velocity of the geodesic from
    ``p`` to ``q``.

    Parameters
    ----------
    p, q : (..., 4) unit quaternions.
    beta, gamma, side : as in :func:`exp`.
    tol : convergence threshold on the end-point error (radians); 1e-11 by
        default (the exact exp rounds at ~1e-13 to 1e-12 for large ``|v|``).
    max_iter : maximum Newton iterations.

    Returns
    -------
    v : (..., 3) initial velocity (body for left, spatial for right) with
        ``exp(p, v) == q``.  Always finite; where not ``ok`` it is a
        best-effort value.
    ok : (...) bool, True where the end point matched ``q`` within ``tol``.
    """
    if _CK is not None and type(tol) is float and type(max_iter) is int and tol >= 0.0 and max_iter >= 0:
        a = _lean_args(p, q, beta, gamma, side, 4)
        if a is not None:
            r = _log_ck(*a[1:], tol, max_iter, True)
            if r is not None:
                return r[0].reshape(a[0] + (3,)), r[1].reshape(a[0])
    p = _unit(p, "p")
    q = _unit(q, "q")
    try:
        tol = float(tol)
        max_iter = int(max_iter)
    except (TypeError, ValueError):
        raise GeoanimError("tol must be a float and max_iter an int") from None
    if not (tol >= 0.0) or max_iter < 0:
        raise GeoanimError("tol must be >= 0 and max_iter >= 0")
    b, g, s, shape = _prep(p, beta, gamma, side, [q.shape[:-1]], "p, q, beta, gamma, side")
    v, ok = _log_flat(p, q, b, g, s, shape, tol, max_iter)
    return v.reshape(shape + (3,)), ok.reshape(shape)


def log_or_zero(p, q, beta, gamma, side, **kw):
    """:func:`log` for callers that fall back where it fails.

    Same arguments (``tol``, ``max_iter`` as keywords).  Returns ``(v, ok)``:
    ``v`` (..., 3) float64 with 0 where ``ok`` is False, ``ok`` (...) bool, False
    where the shooting did not converge or ``v`` is not finite.  Floating-point
    warnings of failed solves are silenced.
    """
    with np.errstate(all="ignore"):
        return _or_zero(*log(p, q, beta, gamma, side, **kw))


def _or_zero(v, ok):
    """``(v, ok)`` of a log with ``ok`` also False where ``v`` is not finite, ``v`` 0 there."""
    v = np.asarray(v, dtype=np.float64)
    ok = np.asarray(ok, dtype=bool) & np.all(np.isfinite(v), axis=-1)
    return np.where(ok[..., None], v, 0.0), ok


def _log_flat(p, q, b, g, s, shape, tol, max_iter):
    if _CK is None:
        return _log_flat_np(p, q, b, g, s, shape, tol, max_iter)
    return _log_ck(_flat(p, shape, 4), _flat(q, shape, 4), _flat(b, shape), _flat(g, shape),
                   _flat(s, shape), tol, max_iter, False)


def _log_flat_np(p, q, b, g, s, shape, tol, max_iter):
    """The NumPy path of :func:`_log_flat`."""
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
    (e.g. a different time per pair).  Returns (..., 4).  Equivalent to
    ``exp(p, t[..., None] * v, ...)``; for many samples of the same
    geodesics, :class:`Geodesics` is faster.
    """
    if _CK is not None:
        a = _lean_args(p, v, beta, gamma, side, 3)
        if a is not None:
            tl = _lean_par(t, a[0])
            if tl is not None:
                out = _exp_ck(*a[1:], tl, True)
                if out is not None:
                    return out.reshape(a[0] + (4,))
    p = _unit(p, "p")
    v = _float_array(v, "v", 3)
    t = _float_array(t, "t")
    b, g, s, shape = _prep(p, beta, gamma, side, [v.shape[:-1], t.shape], "p, v, beta, gamma, side, t")
    return _exp_flat(p, v, b, g, s, shape, t).reshape(shape + (4,))


class Geodesics:
    """Prepared geodesics ``t ↦ exp(p, t·v)`` for repeated sampling.

    ``Geodesics(p, v, beta, gamma, side)`` takes the arguments of :func:`exp`
    (leading shape ``S``) and computes the per-geodesic constants of the
    exact solution once; :meth:`sample` then costs about 60 % of an ``exp``.
    ``shape`` is ``S``.
    """

    def __init__(self, p, v, beta, gamma, side):
        p = _unit(p, "p")
        v = _float_array(v, "v", 3)
        b, g, s, shape = _prep(p, beta, gamma, side, [v.shape[:-1]], "p, v, beta, gamma, side")
        self.shape = shape
        self._P = np.ascontiguousarray(_flat(p, shape, 4).T)
        S = _flat(s, shape)
        sg = np.where(S, -1.0, 1.0)
        V = _flat(v, shape, 3)
        self._S = S
        self._U = (sg * V[:, 0], sg * V[:, 1], sg * V[:, 2])
        B = _flat(b, shape)
        G = _flat(g, shape)
        self._ckc = None
        if _CK is not None:
            # the C kernel's per-geodesic constants; the flat inputs are kept
            # for the (rare) elements whose exact solution is not finite
            P = _flat(p, shape, 4)
            ckc = np.empty((B.shape[0], _CK.PREP_NC))
            if _CK.prep(P, V, B, G, S, False, ckc) == 0:
                self._ck = _CK
                self._ckc = ckc
                self._fb = (P, V, B, G, S)
                return
        self._I = (np.ones_like(B), B, G)
        I1, I2, I3 = self._I
        self._sym = (I1 == I2) | (I1 == I3) | (I2 == I3)
        gen = np.nonzero(~self._sym)[0]
        self._gpos = np.full(B.shape[0], -1, dtype=np.int64)
        self._gpos[gen] = np.arange(gen.size)
        with np.errstate(all="ignore"):
            self._C = _ell_setup(*(c[gen] for c in self._U), *(c[gen] for c in self._I))
        # fold p into the constant factor: left p·B(m), right conj(p)·B(m) (then conjugate)
        C = self._C
        pg = tuple(self._P[k][gen] for k in range(4))
        Sg = S[gen]
        pin = tuple(np.where(Sg & (k > 0), -pg[k], pg[k]) for k in range(4))
        pre = _qmul(pin, (C["B0w"], C["B0x"], C["B0y"], C["B0z"]))
        idg = C["ident"]
        self._pre = tuple(np.where(idg, pin[k], pre[k]) for k in range(4))

    def sample(self, t, index=None):
        """Points at times ``t``.

        Parameters
        ----------
        t : array broadcastable to ``shape`` (``index`` None) or to ``index.shape``.
        index : optional int array of flat indices (row-major into ``shape``)
            choosing the geodesic of each sample (e.g. per-frame segment
            indices in a decoder).

        Returns
        -------
        (..., 4) unit quaternions: shape ``shape + (4,)`` or ``index.shape + (4,)``.
        """
        if self._ckc is not None and (type(t) is float or (
                type(t) is np.ndarray and t.dtype == _F64 and t.flags.c_contiguous)):
            # lean path: no broadcasting needed, the checks are done in C
            scalar = type(t) is float
            tl = t if scalar else t.reshape(-1)
            if index is None and (scalar or t.shape == self.shape):
                r = self._eval_ck(None, tl)
                if r is not None:
                    return r.reshape(self.shape + (4,))
            elif (type(index) is np.ndarray and index.dtype == np.int64 and index.flags.c_contiguous
                  and (scalar or t.shape == index.shape)):
                r = self._eval_ck(index.reshape(-1), tl)
                if r is not None:
                    return r.reshape(index.shape + (4,))
        t = _float_array(t, "t")
        n = self._fb[0].shape[0] if self._ckc is not None else self._S.shape[0]
        if index is None:
            out_shape = _broadcast([self.shape, t.shape], "t and the geodesics")
            if out_shape != self.shape:
                raise GeoanimError(f"t of shape {t.shape} does not broadcast to {self.shape}")
            idx = None
            tf = _flat(t, self.shape)
        else:
            try:
                index = np.asarray(index)
            except Exception:  # pragma: no cover
                raise GeoanimError("index must be an integer array") from None
            if index.dtype.kind not in "iu":
                raise GeoanimError("index must be an integer array")
            if index.size and (index.min() < 0 or index.max() >= n):
                raise GeoanimError(f"index out of range for {n} geodesics")
            out_shape = _broadcast([index.shape, t.shape], "t and index")
            idx = _flat(index, out_shape).astype(np.int64)
            tf = _flat(t, out_shape)
        if self._ckc is not None:
            return self._eval_ck(idx, tf).reshape(out_shape + (4,))
        m = tf.shape[0]
        out = np.empty((4, m))
        for a in range(0, m, _EXP_CHUNK):
            sl = slice(a, a + _EXP_CHUNK)
            tt = tf[sl]
            gi = np.arange(a, min(a + _EXP_CHUNK, m)) if idx is None else idx[sl]
            res = self._eval(gi, tt, None if idx is not None else sl)
            for k in range(4):
                out[k, sl] = res[k]
        return out.T.reshape(out_shape + (4,))

    def _eval_ck(self, idx, tf):
        """C kernel: samples at flat indices ``idx`` (None: one per geodesic)
        and times ``tf`` -> (m, 4); None where the checks fail."""
        m = self._ckc.shape[0] if idx is None else idx.shape[0]
        out = np.empty((m, 4))
        bad = np.empty(m, dtype=np.int8)
        code, nbad = self._ck.prep_eval(self._ckc, idx, tf, out, bad)
        if code:
            return None
        if nbad:
            j = np.flatnonzero(bad)
            gi = j if idx is None else idx[j]
            P, V, B, G, S = self._fb
            out[j] = _exp_flat_np(P[gi], V[gi], B[gi], G[gi], S[gi], (j.size,), _take(tf, j, m))
        return out

    def _eval(self, gi, tt, sl):
        k = gi.shape[0]
        e = [np.empty(k) for _ in range(4)]
        sym = self._sym[gi]
        if np.any(sym):
            j = np.nonzero(sym)[0]
            g = gi[j]
            I1, I2, I3 = (c[g] for c in self._I)
            c = np.where(I2 == I3, 0, np.where(I1 == I3, 1, 2))
            r = _exp_sym(*(u[g] * tt[j] for u in self._U), I1, I2, I3, c)
            for q in range(4):
                e[q][j] = r[q]
        if not np.all(sym):
            j = np.nonzero(~sym)[0]
            if sl is not None and j.size == k and np.all(self._gpos[gi] == gi):
                C = {key: (val[sl] if key != "n" else k) for key, val in self._C.items()}
                pre = tuple(c[sl] for c in self._pre)
            else:
                gp = self._gpos[gi[j]]
                C = _ell_take(self._C, gp, _NO_B0)
                pre = tuple(c[gp] for c in self._pre)
            h, bad = _ell_eval(C, tt[j], pre)
            Sj = self._S[gi[j]]
            if j.size == k and not np.any(sym) and not np.any(bad):
                # all elliptic: done (conjugate for right)
                sg = np.where(Sj, -1.0, 1.0)
                return (h[0], sg * h[1], sg * h[2], sg * h[3])
            done = np.zeros(k, dtype=bool)
            ok_ = ~bad
            jo = j[ok_]
            sg = np.where(Sj[ok_], -1.0, 1.0)
            fin = (h[0][ok_], sg * h[1][ok_], sg * h[2][ok_], sg * h[3][ok_])
            done[jo] = True
            # placeholders for the elliptic ones; composed results written at the end
            for q in range(4):
                e[q][j] = 1.0 if q == 0 else 0.0
            if np.any(bad):
                jb = j[bad]
                g = gi[jb]
                uu = tuple(u[g] * tt[jb] for u in self._U)
                ii = tuple(c[g] for c in self._I)
                ns = _steps(*uu, *ii)
                for N in np.unique(ns):
                    w = ns == N
                    r = _exp_rk(*(x[w] for x in uu), *(x[w] for x in ii), int(N))
                    for q in range(4):
                        e[q][jb[w]] = r[q]
        else:
            done = np.zeros(k, dtype=bool)
        S = self._S[gi]
        pc = tuple(self._P[q][gi] for q in range(4))
        left = _qmul(pc, tuple(e))
        right = _qmul(_qconj(tuple(e)), pc)
        out = [np.where(S, right[q], left[q]) for q in range(4)]
        if np.any(done):
            for q in range(4):
                out[q][jo] = fin[q]
        return tuple(out)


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
    geo = Geodesics(pb, v, b, g, s)
    T = t.shape[0]
    n = int(np.prod(shape, dtype=np.int64))
    idx = np.repeat(np.arange(n), T)
    pts = geo.sample(np.tile(t, n), index=idx)
    return pts.reshape(shape + (T, 4))
