"""The exponential of an invariant metric on SO(3) from the identity: Euler's equations of a
free rigid body with inertia ``diag(1, beta, gamma)`` solved in closed form (Jacobi elliptic
functions), with a Runge-Kutta path where the closed form is ill-conditioned; quaternion
helpers on component arrays.  The batched entry points are in :mod:`geoanim.core.geodesic`."""

from __future__ import annotations

import numpy as np
from .indices import unique

EXP_CHUNK = 16384  # exp works in blocks of this many elements (16384: ~6 % faster than 8192)


# ---------------------------------------------------------------------------
# component-array quaternion helpers (w, x, y, z as separate 1-D arrays)
# ---------------------------------------------------------------------------

def qmul(a, b):
    aw, ax, ay, az = a
    bw, bx, by, bz = b
    return (aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw)


def qconj(a):
    return (a[0], -a[1], -a[2], -a[3])


def qexp(x, y, z):
    """Exp of a rotation vector -> quaternion components."""
    th2 = x * x + y * y + z * z
    th = np.sqrt(th2)
    small = th < 1e-3
    safe = np.where(small, 1.0, th)
    s = np.where(small, 0.5 - th2 / 48.0 + th2 * th2 / 3840.0, np.sin(0.5 * safe) / safe)
    c = np.where(small, 1.0 - th2 / 8.0 + th2 * th2 / 384.0, np.cos(0.5 * safe))
    return (c, s * x, s * y, s * z)


def qlog(w, x, y, z):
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

def exp_sym(ux, uy, uz, I1, I2, I3, c):
    """Exact symmetric-top solution; ``c`` in {0,1,2}: the distinct axis (int array)."""
    # I_perp: inertia of the two equal axes
    Ip = np.where(c == 0, I2, I1)
    Ic = np.where(c == 0, I1, np.where(c == 1, I2, I3))
    mx, my, mz = I1 * ux, I2 * uy, I3 * uz
    Mc = np.where(c == 0, mx, np.where(c == 1, my, mz))
    w = (1.0 / Ic - 1.0 / Ip) * Mc
    a = qexp(mx / Ip, my / Ip, mz / Ip)
    zero = np.zeros_like(w)
    b = qexp(np.where(c == 0, w, zero), np.where(c == 1, w, zero), np.where(c == 2, w, zero))
    return qmul(a, b)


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
    from scipy import special          # imported on first use: 0.3 s that a symmetric-top run never needs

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
    return ell_eval(ell_setup(ux, uy, uz, I1, I2, I3), None)


def ell_setup(ux, uy, uz, I1, I2, I3):
    """Per-geodesic constants of the elliptic solution from the identity with
    velocity u (time scale 1); :func:`ell_eval` gives the point at time t."""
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


NO_B0 = ("n", "B0w", "B0x", "B0y", "B0z")


def ell_take(C, j, skip=("n",)):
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


def ell_eval(C, t, pre=None):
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
        from scipy import special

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
        q = qmul(qmul((C["B0w"], C["B0x"], C["B0y"], C["B0z"]), Z), qconj(B1))
        if np.any(ident):
            q = (np.where(ident, 1.0, q[0]),) + tuple(np.where(ident, 0.0, c) for c in q[1:])
    else:
        q = qmul(qmul(pre, Z), qconj(B1))
        if np.any(ident):
            q = tuple(np.where(ident, pre[k], q[k]) for k in range(4))
    # non-finite only in degenerate corners (e.g. exactly on the separatrix
    # with the phase at its limit): the caller integrates those numerically
    bad = ~(np.isfinite(q[0]) & np.isfinite(q[1]) & np.isfinite(q[2]) & np.isfinite(q[3]))
    return q, bad


def _euler_rhs(wx, wy, wz, a1, a2, a3):
    return a1 * wy * wz, a2 * wz * wx, a3 * wx * wy


def exp_rk(ux, uy, uz, I1, I2, I3, nsteps):
    """Classical RK4 on (q, Ω) over [0, 1], ``nsteps`` steps (scalar int)."""
    a1 = (I2 - I3) / I1
    a2 = (I3 - I1) / I2
    a3 = (I1 - I2) / I3
    h = 1.0 / nsteps
    q = (np.ones_like(ux), np.zeros_like(ux), np.zeros_like(ux), np.zeros_like(ux))
    W = (ux.copy(), uy.copy(), uz.copy())

    def f(q, W):
        dW = _euler_rhs(W[0], W[1], W[2], a1, a2, a3)
        dq = qmul(q, (0.0 * W[0], 0.5 * W[0], 0.5 * W[1], 0.5 * W[2]))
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


def exp_id(ux, uy, uz, I1, I2, I3):
    """End point at time 1 of the left-invariant geodesic from the identity
    (1-D component arrays -> quaternion components), in cache-sized blocks."""
    n = ux.shape[0]
    if n <= EXP_CHUNK:
        return exp_id_block(ux, uy, uz, I1, I2, I3)
    out = [np.empty(n) for _ in range(4)]
    for a in range(0, n, EXP_CHUNK):
        sl = slice(a, a + EXP_CHUNK)
        r = exp_id_block(ux[sl], uy[sl], uz[sl], I1[sl], I2[sl], I3[sl])
        for k in range(4):
            out[k][sl] = r[k]
    return tuple(out)


def exp_id_block(ux, uy, uz, I1, I2, I3):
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
        r = exp_sym(ux[idx], uy[idx], uz[idx], I1[idx], I2[idx], I3[idx], c[idx])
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
            ns = steps(ux[idx], uy[idx], uz[idx], I1[idx], I2[idx], I3[idx])
            for N in unique(ns):
                j = idx[ns == N]
                r = exp_rk(ux[j], uy[j], uz[j], I1[j], I2[j], I3[j], int(N))
                for k in range(4):
                    out[k][j] = r[k]
    return tuple(out)


def steps(ux, uy, uz, I1, I2, I3):
    """Per-element RK4 step count (power of two), from the body-rate bound."""
    imax = np.maximum(np.maximum(I1, I2), I3)
    imin = np.minimum(np.minimum(I1, I2), I3)
    rate = np.sqrt(ux * ux + uy * uy + uz * uz) * np.sqrt(imax / imin)
    n = np.maximum(64.0, np.ceil(rate * 400.0))
    return (2.0 ** np.ceil(np.log2(n))).astype(np.int64)


