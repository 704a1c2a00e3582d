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

from ..errors import GeoanimError
from .log_solve import log_id
from .rigid_body import EXP_CHUNK, NO_B0, ell_eval, ell_setup, ell_take, exp_id, exp_rk, exp_sym, qconj, qmul, steps
from .indices import unique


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
    """log by the C kernel (every candidate of :func:`log_id`, element by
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
    for a in range(0, n, EXP_CHUNK):
        sl = slice(a, a + EXP_CHUNK)
        Sc = S[sl]
        sg = np.where(Sc, -1.0, 1.0)
        Bc = B[sl]
        Vc = V[sl]
        # sg = ±1: (sg·t)·v is bitwise sg·(t·v)
        f = sg if T is None else sg * T[sl]
        e = exp_id(f * Vc[:, 0], f * Vc[:, 1], f * Vc[:, 2], np.ones_like(Bc), Bc, G[sl])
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
    rl = qmul(qconj(pq), qq)          # left: p⁻¹ q
    rr = qmul(pq, qconj(qq))          # right: p q⁻¹
    r = tuple(np.where(S, rr[k], rl[k]) for k in range(4))
    one = np.ones_like(B)
    u, ok = log_id(r, one, B, G, tol=tol, max_iter=max_iter)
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
            self._C = ell_setup(*(c[gen] for c in self._U), *(c[gen] for c in self._I))
        # fold p into the constant factor: left p·B(m), right conj(p)·B(m) (then conjugate)
        C = self._C
        pg = tuple(self._P[k][gen] for k in range(4))
        Sg = S[gen]
        pin = tuple(np.where(Sg & (k > 0), -pg[k], pg[k]) for k in range(4))
        pre = qmul(pin, (C["B0w"], C["B0x"], C["B0y"], C["B0z"]))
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
        for a in range(0, m, EXP_CHUNK):
            sl = slice(a, a + EXP_CHUNK)
            tt = tf[sl]
            gi = np.arange(a, min(a + EXP_CHUNK, m)) if idx is None else idx[sl]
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
            r = exp_sym(*(u[g] * tt[j] for u in self._U), I1, I2, I3, c)
            for q in range(4):
                e[q][j] = r[q]
        if not np.all(sym):
            j = np.nonzero(~sym)[0]
            if sl is not None and j.size == k and np.all(self._gpos[gi] == gi):
                C = {key: (val[sl] if key != "n" else k) for key, val in self._C.items()}
                pre = tuple(c[sl] for c in self._pre)
            else:
                gp = self._gpos[gi[j]]
                C = ell_take(self._C, gp, NO_B0)
                pre = tuple(c[gp] for c in self._pre)
            h, bad = ell_eval(C, tt[j], pre)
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
                ns = steps(*uu, *ii)
                for N in unique(ns):
                    w = ns == N
                    r = exp_rk(*(x[w] for x in uu), *(x[w] for x in ii), int(N))
                    for q in range(4):
                        e[q][jb[w]] = r[q]
        else:
            done = np.zeros(k, dtype=bool)
        S = self._S[gi]
        pc = tuple(self._P[q][gi] for q in range(4))
        left = qmul(pc, tuple(e))
        right = qmul(qconj(tuple(e)), pc)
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
