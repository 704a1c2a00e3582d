"""Smooth (C¹) interpolation built from the fitted metric's exp and log.

The ``smooth`` geodesic-family mode: on each key segment a cubic Hermite curve
in the *normal coordinates of the joint's metric* at the segment's first key,
with key velocities from a cubic-spline (C²-type) condition written in those
coordinates.  At ``beta = gamma = 1`` every segment has the form of scipy's
:class:`~scipy.spatial.transform.RotationSpline` (``q_k Exp(cubic(t))``; with
RotationSpline's key rates it *is* RotationSpline).  See ``docs/smooth.md``.

Conventions
-----------
Quaternions ``(w, x, y, z)``, unit, last axis.  Velocities are rotation
vectors in rad/s: body velocity ``p⁻¹ṗ`` for a left-invariant joint
(``side = 0``), spatial velocity ``ṗp⁻¹`` for a right-invariant one
(``side = 1``), as in :mod:`geoanim.geodesic`.  ``exp_p(v)`` and
``log_p(q)`` are :func:`geoanim.geodesic.exp` / :func:`~geoanim.geodesic.log`
of the joint's metric ``Z = diag(1, beta, gamma)`` and side.

Construction (one joint, keys ``q_k`` at times ``t_k``, ``Δ_k = t_{k+1} - t_k``)
--------------------------------------------------------------------------
* Chart of key ``k``: ``φ_k(x) = exp_{q_k}(x)`` (normal coordinates).
  ``X_k = log_{q_k}(q_{k+1})`` (one metric log per segment) and
  ``Y_k = log_{q_{k+1}}(q_k)``, obtained without a second log from the
  conserved momentum (``Y_k = -Z⁻¹ R(q_k⁻¹q_{k+1})ᵀ Z X_k`` for left,
  ``-Z⁻¹ R(q_{k+1}q_k⁻¹) Z X_k`` for right).
* ``D(x)``: the differential of ``exp_1`` at ``x`` in the side's
  trivialisation, so that the velocity of ``φ_k(x(t))`` is ``D(x) ẋ``.  At
  ``beta = gamma = 1`` it is the right (left) Jacobian of SO(3); otherwise it
  is a central difference of the metric exp (step ``1e-4``).
* Key velocities ``m_k`` solve, for inner keys, the cubic-spline condition in
  chart ``k``:
  ``Δ_k D(Y_{k-1})⁻¹ m_{k-1} + 2(Δ_{k-1} + Δ_k) m_k + Δ_{k-1} D(X_k)⁻¹ m_{k+1}
  = 3(-Δ_k Y_{k-1} / Δ_{k-1} + Δ_{k-1} X_k / Δ_k)``,
  with natural ends ``2 m_0 + D(X_0)⁻¹ m_1 = 3 X_0 / Δ_0`` and
  ``D(Y_{K-2})⁻¹ m_{K-2} + 2 m_{K-1} = -3 Y_{K-2} / Δ_{K-2}``: one sparse
  block-tridiagonal solve for all joints.
* Segment ``k``, ``s = (t - t_k) / Δ_k``:
  ``γ(s) = exp_{q_k}(x(s))``, ``x(s) = (s³ - 2s² + s) V0 + (3s² - 2s³) X_k + (s³ - s²) V1``
  with ``V0 = Δ_k m_k`` and ``V1 = Δ_k D(X_k)⁻¹ m_{k+1}``.

``γ(0) = q_k``, ``γ(1) = exp_{q_k}(X_k) = q_{k+1}``, velocity ``m_k`` at the
start (``D(0) = I``) and ``D(X_k) V1 / Δ_k = m_{k+1}`` at the end, where the
next segment starts with ``m_{k+1}``: C¹ at every key.  Cost per segment: one
metric log and (unless ``beta = gamma = 1``) the metric exps of the
differentials (see below); per sample: one metric exp.

Per-joint key-velocity rule (:data:`KEY_RULES`): 0 the spline system above,
1 the local Bessel rates of :func:`bessel_rates` (at ``beta = gamma = 1`` on
uniform keys: Squad's Catmull-Rom tangents), 2 the Bessel rates plus
per-key corrections that the encoder fits to the source frames by linear
least squares (:func:`fit_rate_offsets`; stored in container section
``VRAT``), and per-joint key-velocity scale ``λ`` (``m_k -> λ m_k``, from
:data:`SCALE_GRID`).  The codec's choice (:func:`choose_bone_curves`, in the
decoded pose) offers rules 0 and 2 by default (:data:`DEFAULT_RULES`); the
rules are stored in ``VRUL``, the scales in ``VSCL``.  C¹ for every rule and
``λ``: only ``V1 = Δ_k D(X_k)⁻¹ m_{k+1}`` must use the true differential.
Rule 0 costs 12 metric exps per segment for the two differentials, rules 1
and 2 six.

Translations (the smooth mode in the codec): C¹ cubic Hermite curves with the
Bessel slopes plus fitted corrections (:func:`smooth_vectors`,
:func:`fit_vector_offsets`; container section ``TRAT``).

Joints whose metric log fails on any segment, or whose differential is too
far from the identity for the key-velocity system to be regular
(``|D⁻¹|₂ >= DOMINANCE``), are interpolated with ``beta = gamma = 1`` (the
same construction), which keeps them C¹.
"""

from __future__ import annotations


import numpy as np

from ..core import geodesic as gd
from ..core import quaternion as qm
from ..errors import GeoanimError
from .keys import align_next, check_keys, finish_segments, metric_array, segments, side_array

__all__ = ["smooth_interpolate", "smooth_mode", "smooth_controls", "terminal_velocity", "exp_differential", "hermite_basis",
           "bessel_rates", "fit_rate_offsets", "key_spans", "quantize_rate_offsets",
           "dequantize_rate_offsets",
           "DOMINANCE", "KEY_RULES",
           "RATE_RIDGE"]

FD_STEP = 1e-4
DOMINANCE = 1.95
FAIL_FAST_SEGMENTS = 8
"""Segments per joint tested first when failed joints are discarded anyway (speed)."""
"""Largest accepted spectral norm of ``D(x)⁻¹`` (see :func:`smooth_controls`)."""


# ---------------------------------------------------------------------------
# small helpers
# ---------------------------------------------------------------------------

def hermite_basis(s):
    """Cubic Hermite basis ``(h10, h01, h11)`` at ``s`` (``h00`` multiplies 0 here)."""
    s = np.asarray(s, dtype=np.float64)
    s2 = s * s
    s3 = s2 * s
    return s3 - 2.0 * s2 + s, 3.0 * s2 - 2.0 * s3, s3 - s2


def _relative(p, q, right):
    """``p⁻¹ q`` where left, ``q p⁻¹`` where right (``right`` (...,) bool)."""
    r = np.asarray(right)[..., None]
    pc = qm.conj(p)
    if not np.any(r):
        return qm.mul(pc, q)
    return qm.mul(np.where(r, q, pc), np.where(r, pc, q))


def terminal_velocity(v, rel, beta, gamma, side):
    """Velocity at time 1 of the geodesic with initial velocity ``v``.

    Parameters
    ----------
    v : (..., 3) initial velocity (body for left, spatial for right).
    rel : (..., 4) the geodesic's displacement at time 1, ``p(0)⁻¹ p(1)``
        (left) or ``p(1) p(0)⁻¹`` (right), i.e. ``exp(identity, v)``.
    beta, gamma, side : broadcastable to the leading shape (side 0/1 or bool).

    Returns
    -------
    (..., 3) velocity at time 1 in the same trivialisation, from the conserved
    momentum: ``Z⁻¹ R(rel)ᵀ Z v`` (left: the spatial angular momentum of the
    free rigid body is constant) and ``Z⁻¹ R(rel) Z v`` (right: the body
    momentum is constant), ``Z = diag(1, beta, gamma)``.  Minus this is
    ``log_{p(1)}(p(0))``.
    """
    v = np.asarray(v, dtype=np.float64)
    b = np.asarray(beta, dtype=np.float64)
    zd = np.stack(np.broadcast_arrays(np.ones_like(b), b, np.asarray(gamma, dtype=np.float64)),
                  axis=-1)
    right = np.asarray(side).astype(bool)
    rel = np.asarray(rel, dtype=np.float64)
    r = np.where(right[..., None], rel, qm.conj(rel))
    return qm.rotate(r, zd * v) / zd


def _hat(x):
    z = np.zeros(x.shape[:-1] + (3, 3))
    z[..., 0, 1] = -x[..., 2]
    z[..., 0, 2] = x[..., 1]
    z[..., 1, 0] = x[..., 2]
    z[..., 1, 2] = -x[..., 0]
    z[..., 2, 0] = -x[..., 1]
    z[..., 2, 1] = x[..., 0]
    return z


def _jacobian_inverse_biinvariant(x, right):
    """``D(x)⁻¹`` for ``beta = gamma = 1``: ``J_r(x)⁻¹`` (left), ``J_l(x)⁻¹`` (right).

    ``J_r(x)⁻¹ = I + ½[x]× + (1/θ² - (1 + cos θ)/(2θ sin θ))[x]×²`` and
    ``J_l(x)⁻¹ = J_r(-x)⁻¹``.
    """
    th = np.linalg.norm(x, axis=-1)
    small = th < 1e-4
    ths = np.where(small, 1.0, th)
    with np.errstate(all="ignore"):
        c = np.where(small, 1.0 / 12.0 + th * th / 720.0,
                     (1.0 - 0.5 * ths / np.tan(0.5 * ths)) / (ths * ths))
    H = _hat(np.where(right[..., None], -x, x))
    return np.eye(3) + 0.5 * H + c[..., None, None] * (H @ H)


def exp_differential(x, beta, gamma, side, *, inverse=True, base=None):
    """Differential ``D(x)`` of ``exp_1`` of the metric (or its inverse).

    Parameters
    ----------
    x : (N, 3) velocities at the identity.
    beta, gamma : (N,) metric ratios; side : (N,) bool (True = right).
    inverse : return ``D(x)⁻¹`` (default) instead of ``D(x)``.
    base : optional (N, 4) ``exp_1(x)`` when known (e.g. the key displacement
        of a segment, equal to it up to the log's tolerance): saves one metric
        exp per element of the central difference.

    Returns
    -------
    (N, 3, 3): the curve ``exp_p(x + t ξ)`` has velocity ``D(x) ξ`` at ``t = 0``
    (body velocity for left, spatial for right; the same for every base ``p``).
    Elements with ``beta = gamma = 1`` use the closed form (the Jacobian of
    SO(3)); the others a central difference of :func:`geoanim.geodesic.exp`
    with step ``FD_STEP`` along each axis.
    """
    x = np.asarray(x, dtype=np.float64)
    N = x.shape[0]
    b = np.asarray(beta, dtype=np.float64)
    g = np.asarray(gamma, dtype=np.float64)
    right = np.asarray(side).astype(bool)
    out = np.empty((N, 3, 3))
    bi = (b == 1.0) & (g == 1.0)
    if np.any(bi):
        Jinv = _jacobian_inverse_biinvariant(x[bi], right[bi])
        out[bi] = Jinv if inverse else np.linalg.inv(Jinv)
    gen_all = np.nonzero(~bi)[0]
    # element blocks of DIFF_CHUNK (memory: the difference needs ~1.4 kB per element)
    for c0 in range(0, gen_all.size, DIFF_CHUNK):
        gen = gen_all[c0:c0 + DIFF_CHUNK]
        n = gen.size
        xg = x[gen]
        h = FD_STEP
        m = 7 if base is None else 6
        pts = np.empty((m, n, 3))                                       # x ± h e_i (and x)
        pts[:] = xg[None]
        for i in range(3):
            pts[m - 6 + i, :, i] += h
            pts[m - 3 + i, :, i] -= h
        bb = np.ascontiguousarray(np.broadcast_to(b[gen], (m, n)))
        gg = np.ascontiguousarray(np.broadcast_to(g[gen], (m, n)))
        ss = np.ascontiguousarray(np.broadcast_to(right[gen], (m, n))).astype(np.int8)
        E = gd.exp(qm.identity((m, n)), pts, bb, gg, ss)                # (m, n, 4)
        E0 = E[0] if base is None else np.asarray(base, dtype=np.float64)[gen]
        D = _fd_columns(E0, E[m - 6:], right[gen], h)                   # (n, 3, 3): column i
        if inverse:
            out[gen] = _inv3(D)                                         # NaN marks a singular D
        else:
            out[gen] = D
    return out


DIFF_CHUNK = 1 << 16
"""Elements per block of :func:`exp_differential`'s central difference (memory; same values)."""


def _fd_columns(E0, E, right, h):
    """Central-difference columns ``(to_rotvec(rel(E0, E[i])) - to_rotvec(rel(E0, E[3+i]))) / 2h``.

    E0 (n, 4), E (6, n, 4), right (n,) bool; ``rel`` is ``E0⁻¹E`` (left) or ``E E0⁻¹``
    (right).  Component by component, with the operations of :func:`quaternion.mul` and
    :func:`quaternion.to_rotvec` (the same values), on contiguous planes.  Returns (n, 3, 3).
    """
    n = E0.shape[0]
    Et = np.ascontiguousarray(np.moveaxis(E, -1, 0))                    # (4, 6, n)
    ew, ex, ey, ez = Et[0], Et[1], Et[2], Et[3]
    b0 = np.ascontiguousarray(E0.T)
    w0, x0, y0, z0 = b0[0], b0[1], b0[2], b0[3]
    r = np.asarray(right, dtype=bool)
    # rel = conj(E0) * E (left) / E * conj(E0) (right): the cross terms swap order
    w = w0 * ew + x0 * ex + y0 * ey + z0 * ez
    comps = []
    for a, pa, pb, qa, qb in ((w0 * ex - x0 * ew, y0, ez, z0, ey),
                              (w0 * ey - y0 * ew, z0, ex, x0, ez),
                              (w0 * ez - z0 * ew, x0, ey, y0, ex)):
        P = pa * pb
        Q = qa * qb
        left = (a - P) + Q
        if np.any(r):
            left = np.where(r, (a - Q) + P, left)
        comps.append(left)
    ux, uy, uz = comps
    neg = w < 0
    if np.any(neg):
        sg = np.where(neg, -1.0, 1.0)
        w, ux, uy, uz = w * sg, ux * sg, uy * sg, uz * sg
    nn = np.sqrt((ux * ux + uy * uy) + uz * uz)
    th = 2.0 * np.arctan2(nn, w)
    small = nn < 1e-8
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        if np.any(small):
            ws = np.where(small, w, 1.0)
            f = np.where(small, 2.0 / ws * (1.0 - nn * nn / (3.0 * ws * ws)),
                         th / np.where(small, 1.0, nn))
        else:
            f = th / nn
    out = np.empty((n, 3, 3))
    for a, u in enumerate((ux, uy, uz)):
        lg = f * u                                                      # (6, n)
        out[:, a, :] = ((lg[:3] - lg[3:]) / (2.0 * h)).T
    return out


def _inv3(D):
    """Inverses of (n, 3, 3) matrices by the adjugate; NaN where singular (|det| < 1e-12)."""
    a, b, c = D[:, 0], D[:, 1], D[:, 2]                                 # rows
    c0 = np.cross(b, c)
    c1 = np.cross(c, a)
    c2 = np.cross(a, b)
    det = np.einsum("ni,ni->n", a, c0)
    with np.errstate(all="ignore"):
        inv = np.stack([c0, c1, c2], axis=-1) / det[:, None, None]
    sing = ~np.isfinite(det) | (np.abs(det) < 1e-12) | ~np.all(np.isfinite(inv), axis=(1, 2))
    inv[sing] = np.nan
    return inv


def _side_bool(side, J):
    return side_array(side, (J,)).astype(bool)


# ---------------------------------------------------------------------------
# key velocities and segment data
# ---------------------------------------------------------------------------

KEY_RULES = ("spline", "bessel", "fitted")
"""Key-velocity rules of the smooth mode (index = the stored code): ``spline``
the cubic-spline system of the module docstring, ``bessel`` the local rates of
:func:`bessel_rates`, ``fitted`` the Bessel rates plus stored per-key
corrections fitted by the encoder to the source frames
(:func:`fit_rate_offsets`)."""

RATE_RIDGE = 1e-3
"""Ridge weight of :func:`fit_rate_offsets` (per key, on the unit-free offsets):
keeps the least-squares system regular where a key has few in-between frames
(step 2, the clip's ends) and pulls those offsets towards 0, the Bessel rates."""


def key_spans(key_times):
    """(K,) ``Δ̄_k``: the mean of key ``k``'s adjacent intervals (the one interval at
    the ends; 1 for a single key), the unit of the rule-2 rate offsets."""
    kt = np.asarray(key_times, dtype=np.float64)
    K = kt.shape[0]
    if K < 2:
        return np.ones(K)
    d = np.diff(kt)
    out = np.empty(K)
    out[0], out[-1] = d[0], d[-1]
    out[1:-1] = 0.5 * (d[:-1] + d[1:])
    return out


def quantize_rate_offsets(offsets, quantum):
    """Integers ``round(o / quantum)`` (round half to even) of unit-free rate offsets,
    clipped to the int32 range; :func:`dequantize_rate_offsets` inverts it."""
    n = np.rint(np.asarray(offsets, dtype=np.float64) / float(quantum))
    return np.clip(n, -(2 ** 31 - 1), 2 ** 31 - 1).astype(np.int64)


def dequantize_rate_offsets(n, quantum):
    """Rate offsets ``n * quantum`` (rad) of stored integers."""
    return np.asarray(n, dtype=np.float64) * float(quantum)


RATE_CHUNK = 1 << 18
"""Frames x joints per block when the rate fits accumulate their normal equations (memory)."""


def offset_sums(K, J):
    """Zero per-segment sums of the offsets' normal equations (see :func:`offset_add`)."""
    return [np.zeros((K - 1, J)), np.zeros((K - 1, J)), np.zeros((K - 1, J)),
            np.zeros((K - 1, J, 3)), np.zeros((K - 1, J, 3))]


def offset_add(sums, seg, h10, h11, r0, w):
    """Add frames to the sums: seg, h10, h11 (n,) segment and Hermite weights of each
    frame; r0 (n, J, 3) base residuals (already multiplied by ``w``); w (n, J) weights."""
    S00, S01, S11, R0, R1 = sums
    np.add.at(S00, seg, w * (h10 * h10)[:, None])
    np.add.at(S01, seg, w * (h10 * h11)[:, None])
    np.add.at(S11, seg, w * (h11 * h11)[:, None])
    np.add.at(R0, seg, h10[:, None, None] * r0)
    np.add.at(R1, seg, h11[:, None, None] * r0)


def offset_solve(kt, sums, A, ridge):
    """Least-squares offsets (K, J, 3) of ``Σ |r0 + h10 ρ0 o_k + h11 ρ1 A_k o_{k+1}|² w
    + ridge Σ |o_k|²`` from the per-segment sums of :func:`offset_add` (one banded
    solve per group of joints; NaN for joints whose solve failed).  kt (K,) key times; A (K-1, J, 3, 3) the end-velocity maps
    ``D(X_k)⁻¹`` (None: identity, vectors); ``ρ0 = Δ_k / Δ̄_k``, ``ρ1 = Δ_k / Δ̄_{k+1}``."""
    S00, S01, S11, R0, R1 = sums
    K = kt.shape[0]
    J = S00.shape[1]
    dt = np.diff(kt)
    span = key_spans(kt)
    rho0 = dt / span[:-1]
    rho1 = dt / span[1:]
    eye = np.eye(3)
    if A is None:
        A = np.broadcast_to(eye, (K - 1, J, 3, 3))
    # blocks: G_k (diagonal), U_k (row key k, column key k+1); rhs -Σ aᵀ r0, -Σ cᵀ r0
    G = np.zeros((K, J, 3, 3)) + ridge * eye
    G[:-1] += (rho0 ** 2)[:, None, None, None] * S00[..., None, None] * eye
    AtA = np.einsum("kjba,kjbc->kjac", A, A)
    G[1:] += (rho1 ** 2)[:, None, None, None] * S11[..., None, None] * AtA
    U = (rho0 * rho1)[:, None, None, None] * S01[..., None, None] * A
    rhs = np.zeros((K, J, 3))
    rhs[:-1] -= rho0[:, None, None] * R0
    rhs[1:] -= rho1[:, None, None] * np.einsum("kjba,kjb->kja", A, R1)
    return _block_tridiagonal_solve(G, U, np.swapaxes(U, -1, -2), rhs)


def fit_rate_offsets(key_times, key_q, times, target_q, beta, gamma, side, *, ridge=RATE_RIDGE):
    """Least-squares key-velocity corrections of the ``fitted`` rule (rule 2).

    Parameters
    ----------
    key_times : (K,) strictly increasing, K >= 2; key_q : (K, J, 4) keys.
    times : (T,) times of the source frames to fit (frames at a key time are
        ignored); target_q : (T, J, 4) source rotations at ``times``.
    beta, gamma, side : (J,) the joint metrics (as :func:`smooth_interpolate`).
    ridge : weight of ``Σ |o_k|²`` (:data:`RATE_RIDGE`).

    Returns
    -------
    offsets : (K, J, 3) unit-free corrections ``o_k`` (rad) such that the
        rule-2 curve's key velocities ``m_k = bessel_k + o_k / Δ̄_k`` minimise

            Σ_frames |x_k(s) − log_{q_k}(target)|² + ridge Σ_keys |o_k|²

        with ``x_k(s)`` the segment's Hermite cubic in the normal coordinates of
        ``q_k`` (``docs/smooth.md``): linear in the ``o_k`` (``V0``, ``V1`` are),
        so one banded solve per clip (block tridiagonal, SPD).
    good : (J,) bool, joints whose metric logs and differentials are valid; the
        others are fitted (and, by the decoder, interpolated) with
        ``beta = gamma = 1``, as every smooth curve falls back.

    Frames whose metric log fails get weight 0.  The Euclidean norm of the
    normal-coordinate difference is, to first order near ``q_k``, the rotation
    angle between the curve and the target (not the metric's distance when
    ``Z`` is not the identity): the fit minimises rotation angles.
    """
    kt, kq, t = check_keys(key_times, key_q, times)
    K, J = kq.shape[:2]
    tq = np.asarray(target_q, dtype=np.float64)
    if tq.shape != (t.shape[0], J, 4):
        raise GeoanimError(f"target rotations have shape {tq.shape}, expected ({t.shape[0]}, {J}, 4)")
    out = np.zeros((K, J, 3))
    if K < 2:
        return out, np.ones(J, dtype=bool)
    b = np.array(metric_array(beta, "beta", (J,)))
    g = np.array(metric_array(gamma, "gamma", (J,)))
    sd = _side_bool(side, J)
    gs = max(1, CONTROL_CHUNK // max(1, K - 1))
    if J > gs:                  # groups of joints (memory; every joint's fit is its own)
        good = np.empty(J, dtype=bool)
        for j0 in range(0, J, gs):
            js = slice(j0, min(J, j0 + gs))
            out[:, js], good[js] = fit_rate_offsets(kt, kq[:, js], t, tq[:, js], b[js], g[js],
                                                    sd[js], ridge=ridge)
        return out, good
    kq = align_next(kq)
    X, V0, V1, _, ok, A = smooth_controls(kt, kq, b, g, sd, rule=2, return_differential=True)
    good = np.all(ok, axis=0)
    if not np.all(good):
        bad = ~good
        one = np.ones(int(bad.sum()))
        X1, V01, V11, _, _, A1 = smooth_controls(kt, kq[:, bad], one, one, sd[bad], rule=2,
                                                 return_differential=True)
        X[:, bad], V0[:, bad], V1[:, bad], A[:, bad] = X1, V01, V11, A1
        b, g = np.where(bad, 1.0, b), np.where(bad, 1.0, g)
    seg, u = segments(kt, t)
    inner = (u > 0.0) & (u < 1.0)
    if not np.any(inner):
        return out, good
    fi = np.nonzero(inner)[0]
    sums = offset_sums(K, J)
    step = max(1, RATE_CHUNK // max(J, 1))
    for i0 in range(0, len(fi), step):          # normal equations, frame block by block
        ii = fi[i0:i0 + step]
        sg = seg[ii]
        n = len(ii)
        h10, h01, h11 = hermite_basis(u[ii])
        y, oky = gd.log_or_zero(kq[sg], tq[ii], np.broadcast_to(b, (n, J)),
                                np.broadcast_to(g, (n, J)), np.broadcast_to(sd, (n, J)))
        w = oky.astype(np.float64)
        # base residual r0 = x_bessel(s) - y; the offsets enter as h10 ρ0 o_k + h11 ρ1 A_k o_{k+1}
        r0 = (h10[:, None, None] * V0[sg] + h01[:, None, None] * X[sg]
              + h11[:, None, None] * V1[sg] - y) * w[..., None]
        offset_add(sums, sg, h10, h11, r0, w)
    o = offset_solve(kt, sums, A, ridge)
    fin = np.all(np.isfinite(o), axis=(0, 2))
    out[:, fin] = o[:, fin]
    return out, good


def bessel_rates(dt, X, Y):
    """Local (Bessel / Catmull-Rom) key velocities in the metric's charts.

    dt : (K-1,) key intervals; X : (K-1, J, 3) ``log_{q_k}(q_{k+1})``;
    Y : (K-1, J, 3) ``log_{q_{k+1}}(q_k)``.  Returns m (K, J, 3):
    ``m_k = (Δ_k (−Y_{k−1}/Δ_{k−1}) + Δ_{k−1} X_k/Δ_k) / (Δ_{k−1} + Δ_k)`` for inner
    keys (the two chord velocities at ``q_k``, weighted as Bessel's parabola),
    the chord velocities ``X_0/Δ_0`` and ``−Y_{K−2}/Δ_{K−2}`` at the ends.  For
    uniform keys and ``beta = gamma = 1`` these are Squad's (Catmull-Rom) key
    tangents.
    """
    Km1, J = X.shape[:2]
    h = np.asarray(dt, dtype=np.float64)[:, None, None]
    out_f = X / h                     # chord velocity leaving key k, k = 0 .. K-2
    in_b = -Y / h                     # chord velocity arriving at key k+1
    m = np.empty((Km1 + 1, J, 3))
    m[0] = out_f[0]
    m[-1] = in_b[-1]
    if Km1 > 1:
        d0, d1 = h[:-1], h[1:]
        m[1:-1] = (d1 * in_b[:-1] + d0 * out_f[1:]) / (d0 + d1)
    return m


def _solve_key_velocities(dt, X, Y, Dinv_f, Dinv_b):
    """Solve the block-tridiagonal spline system; returns m (K, J, 3)."""
    Km1, J = X.shape[:2]
    K = Km1 + 1
    diag = np.empty(K)
    up = np.zeros(K)                    # coefficient of D(X_k)⁻¹ m_{k+1} in row k
    lo = np.zeros(K)                    # coefficient of D(Y_{k-1})⁻¹ m_{k-1} in row k
    diag[0] = diag[-1] = 2.0
    up[0] = 1.0
    lo[-1] = 1.0
    rhs = np.empty((K, J, 3))
    rhs[0] = 3.0 * X[0] / dt[0]
    rhs[-1] = -3.0 * Y[-1] / dt[-1]
    if K > 2:
        diag[1:-1] = 2.0 * (dt[:-1] + dt[1:])
        up[1:-1] = dt[:-1]
        lo[1:-1] = dt[1:]
        rhs[1:-1] = 3.0 * (-(dt[1:] / dt[:-1])[:, None, None] * Y[:-1]
                           + (dt[:-1] / dt[1:])[:, None, None] * X[1:])
    eye = np.eye(3)
    return _block_tridiagonal_solve(diag[:, None, None, None] * eye,
                                    up[:-1, None, None, None] * Dinv_f,
                                    lo[1:, None, None, None] * Dinv_b, rhs)


def _block_tridiagonal_solve(D, Up, Lo, rhs):
    """Solve, for every joint, the block-tridiagonal system with 3x3 blocks ``D[k]`` (row k,
    column k; (K, J or 1, 3, 3)), ``Up[k]`` (row k, column k+1) and ``Lo[k]`` (row k+1,
    column k) ((K-1, J, 3, 3)): returns (K, J, 3), NaN for joints whose solve failed.

    Unknown (j, k, c) is (j K + k) 3 + c, so the system is banded with 5 sub- and 5
    super-diagonals (entry (c, c') of block d of key k on band 5 + c - c' - 3 d; LAPACK's
    banded solver).  It is block diagonal over joints: solved in groups of joints of at most
    :data:`SOLVE_UNKNOWNS` unknowns (memory; the banded LU does not pivot across the zero
    blocks between joints, so the same values).
    """
    from scipy.linalg import solve_banded
    K, J = rhs.shape[:2]
    D = np.broadcast_to(D, (K, J, 3, 3))
    m = np.empty((J, K, 3))
    gs = max(1, SOLVE_UNKNOWNS // max(1, 3 * K))
    for j0 in range(0, J, gs):
        j1 = min(J, j0 + gs)
        g = j1 - j0
        ab = np.zeros((11, g, K, 3))
        for c in range(3):
            for c2 in range(3):
                ab[5 + c - c2, :, :, c2] = D[:, j0:j1, c, c2].T
                ab[5 + c - c2 - 3, :, 1:, c2] = Up[:, j0:j1, c, c2].T        # block +1 of key k
                ab[5 + c - c2 + 3, :, :-1, c2] = Lo[:, j0:j1, c, c2].T       # block -1 of key k+1
        try:
            m[j0:j1] = solve_banded((5, 5), ab.reshape(11, 3 * K * g),
                                    np.moveaxis(rhs[:, j0:j1], 1, 0).ravel(),
                                    check_finite=False).reshape(g, K, 3)
        except (ValueError, np.linalg.LinAlgError):
            m[j0:j1] = np.nan
    return np.moveaxis(m, 0, 1)


SOLVE_UNKNOWNS = 1 << 18
"""Unknowns per banded solve of the spline key-velocity system (memory; same values)."""


def _spectral_norm(A):
    """(...,) spectral norms of (..., 3, 3) matrices (inf where not finite); exact where the
    Frobenius bound reaches :data:`DOMINANCE`, else the Frobenius norm (an upper bound)."""
    with np.errstate(all="ignore"):
        fro = np.sqrt(np.einsum("...ab,...ab->...", A, A))
        fro = np.where(np.isfinite(fro), fro, np.inf)
        big = (fro >= DOMINANCE) & np.isfinite(fro)
        if np.any(big):
            Ab = A[big] / fro[big][:, None, None]          # unit Frobenius norm: well scaled
            try:
                ev = np.linalg.eigvalsh(np.swapaxes(Ab, -1, -2) @ Ab)[..., -1]
                fro[big] = np.sqrt(np.abs(ev)) * fro[big]
            except np.linalg.LinAlgError:
                pass                                        # keep the (upper) Frobenius bound
    return fro


def smooth_controls(key_times, key_q, beta, gamma, side, *, scale=1.0, key_velocities=None,
                    rule=0, rate_offsets=None, return_differential=False, _fail_fast=False):
    """Per-segment data of the smooth curve.

    Parameters
    ----------
    key_times : (K,) strictly increasing seconds, K >= 2.
    key_q : (K, J, 4) hemisphere-continuous unit keys.
    beta, gamma : (J,) metric ratios, > 0.
    side : (J,) bool, True = right-invariant.
    scale : key-velocity scale (1 = the spline velocities).
    key_velocities : optional (K, J, 3) key velocities to use instead of the
        spline system (rad/s, each key's trivialisation).
    rule : scalar or (J,) key-velocity rule per joint (:data:`KEY_RULES`):
        0 the spline system, 1 the local Bessel rates (:func:`bessel_rates`),
        2 the Bessel rates plus ``rate_offsets`` (the encoder's fitted rates).
    rate_offsets : optional (K, J, 3) corrections of the rule-2 joints' key
        velocities, unit-free (rad): ``m_k = bessel_k + o_k / Δ̄_k`` with
        ``Δ̄_k`` the mean of the key's adjacent intervals (:func:`key_spans`);
        ignored for the other joints (None: zero).
    return_differential : also return ``Dinv`` (K-1, J, 3, 3), ``D(X_k)⁻¹``
        (identity where ``ok`` is False).

    Returns
    -------
    X : (K-1, J, 3) ``log_{q_k}(q_{k+1})``.
    V0, V1 : (K-1, J, 3) chart velocities of the Hermite cubic at s = 0, 1.
    m : (K, J, 3) key velocities (rad/s).
    ok : (K-1, J) bool, False where the metric log did not converge.
    """
    kt = np.asarray(key_times, dtype=np.float64)
    kq = np.asarray(key_q, dtype=np.float64)
    K, J = kq.shape[:2]
    dt = np.diff(kt)
    bb = np.broadcast_to(beta, (K - 1, J))
    gg = np.broadcast_to(gamma, (K - 1, J))
    ss = np.broadcast_to(side, (K - 1, J))
    p, q = kq[:-1], kq[1:]
    live = np.ones(J, dtype=bool)
    if _fail_fast and K - 1 > FAIL_FAST_SEGMENTS:
        # the joints that fail are discarded by the caller: test each joint on its
        # FAIL_FAST_SEGMENTS largest key displacements first (log, then |D(X)⁻¹|, which grows
        # with the displacement), and compute the survivors on all segments (element by
        # element as in the full call, so the survivors get the same values)
        T = FAIL_FAST_SEGMENTS
        top = np.argpartition(-qm.angle(p, q), T - 1, axis=0)[:T]                        # (T, J)
        jj = np.broadcast_to(np.arange(J), (T, J))
        pt, qt = p[top, jj], q[top, jj]
        bt, gt, st = bb[top, jj], gg[top, jj], ss[top, jj]
        Xt, okt = gd.log_or_zero(pt, qt, bt, gt, st)
        Dt = exp_differential(Xt.reshape(T * J, 3), bt.ravel(), gt.ravel(), st.ravel(),
                              base=_relative(pt, qt, st).reshape(T * J, 4))
        nt = _spectral_norm(Dt).reshape(T, J)
        live = np.all(okt & np.isfinite(nt) & (nt < DOMINANCE), axis=0)
    if np.all(live):
        X, ok = gd.log_or_zero(p, q, bb, gg, ss)
    else:
        X = np.zeros((K - 1, J, 3))
        ok = np.zeros((K - 1, J), dtype=bool)
        if np.any(live):
            X[:, live], ok[:, live] = gd.log_or_zero(p[:, live], q[:, live], bb[:, live],
                                                     gg[:, live], ss[:, live])
    rel = _relative(p, q, ss)                       # exp_1(X) (and exp_1(Y) = its inverse)
    Y = -terminal_velocity(X, rel, bb, gg, ss)
    n = (K - 1) * J
    # D(Y)⁻¹ enters only the spline system: not computed for bessel joints or given velocities
    need_b = np.zeros(J, dtype=bool)
    if key_velocities is None:
        need_b = np.broadcast_to(np.asarray(rule), (J,)) == 0
    # The key-velocity system is block diagonally dominant (hence regular) when every
    # |D⁻¹|₂ < 2 (at beta = gamma = 1, |J_r⁻¹|₂ <= π/2).  Segments beyond that (near
    # conjugate points of a strongly anisotropic metric) count as failed: their joint is
    # interpolated with beta = gamma = 1.
    if _fail_fast:
        live &= np.all(ok, axis=0)
    if np.all(live):
        Dinv_f = exp_differential(X.reshape(n, 3), bb.ravel(), gg.ravel(), ss.ravel(),
                                  base=rel.reshape(n, 4)).reshape(K - 1, J, 3, 3)
    else:
        Dinv_f = np.broadcast_to(np.eye(3), (K - 1, J, 3, 3)).copy()
        nl = (K - 1) * int(live.sum())
        if nl:
            Dinv_f[:, live] = exp_differential(
                X[:, live].reshape(nl, 3), bb[:, live].ravel(), gg[:, live].ravel(),
                ss[:, live].ravel(), base=rel[:, live].reshape(nl, 4)).reshape(K - 1, -1, 3, 3)
    nf = _spectral_norm(Dinv_f)
    if _fail_fast:
        # joints that already failed (log or D(X)) are discarded by the caller: no D(Y)
        need_b = need_b & np.all(ok & np.isfinite(nf) & (nf < DOMINANCE), axis=0)
    nbj = int(need_b.sum())
    Dinv_b = np.broadcast_to(np.eye(3), (K - 1, J, 3, 3)).copy()
    if nbj:
        nb_ = (K - 1) * nbj
        Dinv_b[:, need_b] = exp_differential(
            Y[:, need_b].reshape(nb_, 3), bb[:, need_b].ravel(), gg[:, need_b].ravel(),
            ss[:, need_b].ravel(), base=qm.conj(rel[:, need_b]).reshape(nb_, 4)
        ).reshape(K - 1, nbj, 3, 3)
    nb = _spectral_norm(Dinv_b)
    good_d = np.isfinite(nf) & np.isfinite(nb) & (nf < DOMINANCE) & (nb < DOMINANCE)
    ok &= good_d
    eye = np.eye(3)
    Dinv_f = np.where(ok[..., None, None], Dinv_f, eye)
    Dinv_b = np.where(ok[..., None, None], Dinv_b, eye)
    if key_velocities is None:
        rl = np.broadcast_to(np.asarray(rule), (J,))
        dead = ~np.all(ok, axis=0) if _fail_fast else np.zeros(J, dtype=bool)
        if np.any(dead):
            # failed joints (discarded by the caller): no solve; the system is block
            # diagonal per joint, so the others get the same values
            m = np.zeros((K, J, 3))
            bes = (rl >= 1) & ~dead
            if np.any(bes):
                m[:, bes] = bessel_rates(dt, X[:, bes], Y[:, bes])
            sp_ = (rl == 0) & ~dead
            if np.any(sp_):
                m[:, sp_] = _solve_key_velocities(dt, X[:, sp_], Y[:, sp_], Dinv_f[:, sp_],
                                                  Dinv_b[:, sp_])
        elif not np.any(rl):
            m = _solve_key_velocities(dt, X, Y, Dinv_f, Dinv_b)
        else:
            m = np.empty((K, J, 3))
            bes = rl >= 1
            m[:, bes] = bessel_rates(dt, X[:, bes], Y[:, bes])
            if not np.all(bes):
                sp_ = ~bes
                m[:, sp_] = _solve_key_velocities(dt, X[:, sp_], Y[:, sp_], Dinv_f[:, sp_],
                                                  Dinv_b[:, sp_])
        fit2 = rl == 2
        if rate_offsets is not None and np.any(fit2):
            o = np.asarray(rate_offsets, dtype=np.float64)[:, fit2]
            m[:, fit2] += o / key_spans(kt)[:, None, None]
        fin = np.all(np.isfinite(m), axis=(0, 2))                     # (J,)
        if not np.all(fin):
            ok &= fin[None, :]
            m = np.where(fin[None, :, None], m, 0.0)
    else:
        m = np.asarray(key_velocities, dtype=np.float64).reshape(K, J, 3)
    m = scale * m
    h = dt[:, None, None]
    V0 = h * m[:-1]
    V1 = h * np.einsum("kjab,kjb->kja", Dinv_f, m[1:])
    if return_differential:
        return X, V0, V1, m, ok, Dinv_f
    return X, V0, V1, m, ok


# ---------------------------------------------------------------------------
# the mode
# ---------------------------------------------------------------------------


CONTROL_CHUNK = 1 << 16
"""Segments x joints per group of the smooth curve's set-up (:class:`_Prepared`,
:func:`fit_rate_offsets`): memory on long clips, the same values."""


class _Prepared:
    """Segment data of one clip: keys, metric, chart data at scale 1."""

    def __init__(self, kt, kq, beta, gamma, side, key_velocities=None, rule=None, rate_offsets=None):
        K, J = kq.shape[:2]
        rule = np.zeros(J, dtype=np.int64) if rule is None else rule
        gs = max(1, CONTROL_CHUNK // max(1, K - 1))
        if J > gs:
            # groups of joints (memory: the differentials of all segments at once are large);
            # every joint's data are its own, so the same values
            parts = []
            for j0 in range(0, J, gs):
                js = slice(j0, min(J, j0 + gs))
                parts.append(_Prepared(
                    kt, kq[:, js], beta[js], gamma[js], side[js],
                    None if key_velocities is None else key_velocities[:, js], rule[js],
                    None if rate_offsets is None else np.asarray(rate_offsets)[:, js]))
            self.kt, self.kq, self.side = kt, kq, side
            self.beta = np.concatenate([p_.beta for p_ in parts])
            self.gamma = np.concatenate([p_.gamma for p_ in parts])
            self.X = np.concatenate([p_.X for p_ in parts], axis=1)
            self.V0 = np.concatenate([p_.V0 for p_ in parts], axis=1)
            self.V1 = np.concatenate([p_.V1 for p_ in parts], axis=1)
            self.good = np.concatenate([p_.good for p_ in parts])
            return
        self.kt, self.kq = kt, kq
        self.beta, self.gamma, self.side = beta, gamma, side
        # _fail_fast: the joints that fail are recomputed below, their values are not used
        X, V0, V1, _, ok = smooth_controls(kt, kq, beta, gamma, side, key_velocities=key_velocities,
                                           rule=rule, rate_offsets=rate_offsets, _fail_fast=True)
        good = np.all(ok, axis=0)                         # (J,)
        if not np.all(good):
            bad = ~good
            one = np.ones(int(bad.sum()))
            kv = None if key_velocities is None else key_velocities[:, bad]
            ro = None if rate_offsets is None else np.asarray(rate_offsets)[:, bad]
            X1, V01, V11, _, _ = smooth_controls(kt, kq[:, bad], one, one, side[bad],
                                                 key_velocities=kv, rule=rule[bad], rate_offsets=ro)
            X[:, bad], V0[:, bad], V1[:, bad] = X1, V01, V11
            self.beta = np.where(bad, 1.0, beta)
            self.gamma = np.where(bad, 1.0, gamma)
        self.X, self.V0, self.V1, self.good = X, V0, V1, good

    def evaluate(self, seg, u, scale):
        """Curve values (T, J, 4) at segments ``seg`` (T,), parameters ``u`` (T,),
        key-velocity scale ``scale`` (J,)."""
        kq = self.kq
        J = kq.shape[1]
        out = kq[seg].copy()                              # exact keys where u == 0
        inner = (u > 0.0) & (u < 1.0)
        if not np.any(inner):
            return out
        ti = np.nonzero(inner)[0]
        sg = seg[ti]
        h10, h01, h11 = hermite_basis(u[ti])
        sc = np.asarray(scale, dtype=np.float64)[None, :, None]
        x = (h10[:, None, None] * sc * self.V0[sg] + h01[:, None, None] * self.X[sg]
             + h11[:, None, None] * sc * self.V1[sg])
        n = ti.shape[0]
        out[ti] = gd.exp(kq[sg], x, np.broadcast_to(self.beta, (n, J)),
                         np.broadcast_to(self.gamma, (n, J)), np.broadcast_to(self.side, (n, J)))
        return out


def scale_array(scale, J):
    try:
        s = np.asarray(scale, dtype=np.float64)
        s = np.broadcast_to(s, (J,)).copy()
    except (TypeError, ValueError):
        raise GeoanimError(f"key-velocity scale must be a number or {J} numbers") from None
    if not np.all(np.isfinite(s)) or np.any(s < 0):
        raise GeoanimError("key-velocity scale must be finite and >= 0")
    return s


def _rule_array(rule, J):
    try:
        r = np.asarray(rule)
        r = np.array(np.broadcast_to(r, (J,)))
    except (TypeError, ValueError):
        raise GeoanimError(f"key-velocity rule must be 0, 1, 2 or {J} of them") from None
    if r.dtype.kind not in "iub" and not (r.dtype.kind == "f" and np.all(np.isfinite(r))
                                          and np.all(r == np.round(r))):
        raise GeoanimError("key-velocity rule must be 0 (spline), 1 (bessel) or 2 (fitted)")
    r = r.astype(np.int64)
    if np.any((r < 0) | (r >= len(KEY_RULES))):
        raise GeoanimError("key-velocity rule must be 0 (spline), 1 (bessel) or 2 (fitted)")
    return r


def prepare(key_times, key_q, times, beta, gamma, side, key_velocities=None, rule=0,
             rate_offsets=None):
    kt, kq, t = check_keys(key_times, key_q, times)
    K, J = kq.shape[:2]
    seg, u = segments(kt, t)
    if K == 1:
        return kt, kq, seg, u, None
    if key_velocities is not None:
        key_velocities = np.asarray(key_velocities, dtype=np.float64)
        if key_velocities.shape != (K, J, 3) or not np.all(np.isfinite(key_velocities)):
            raise GeoanimError(f"key velocities must be finite with shape ({K}, {J}, 3)")
    b = metric_array(beta, "beta", (J,))
    g = metric_array(gamma, "gamma", (J,))
    sd = _side_bool(side, J)
    rl = _rule_array(rule, J)
    if rate_offsets is not None:
        rate_offsets = np.asarray(rate_offsets, dtype=np.float64)
        if rate_offsets.shape != (K, J, 3) or not np.all(np.isfinite(rate_offsets)):
            raise GeoanimError(f"rate offsets must be finite with shape ({K}, {J}, 3)")
    return kt, kq, seg, u, _Prepared(kt, align_next(kq), b, g, sd, key_velocities, rl,
                                     rate_offsets)


EVAL_CHUNK = 1 << 19
"""Times x joints per block of :func:`smooth_interpolate` (memory; same values)."""


def smooth_interpolate(key_times, key_q, times, beta, gamma, side, *, scale=1.0,
                       key_velocities=None, rule=0, rate_offsets=None, return_ok=False):
    """Smooth (C¹) interpolation with per-joint invariant metrics.

    Parameters
    ----------
    key_times : (K,) strictly increasing seconds, K >= 1 (any spacing).
    key_q : (K, J, 4) key rotations (w, x, y, z).
    times : (T,) query seconds, clamped to ``[key_times[0], key_times[-1]]``.
    beta, gamma : (J,) or scalars, ratios of ``Z = diag(1, beta, gamma)``, > 0.
    side : (J,) 0 = left-, 1 = right-invariant, or ``"left"`` / ``"right"``.
    scale : scalar or (J,) key-velocity scale, >= 0 (1 for the curve of the
        module docstring; 0 stops at every key).
    key_velocities : optional (K, J, 3) key velocities (rad/s, body for left,
        spatial for right) replacing the spline system (e.g. scipy
        RotationSpline's rates, with which ``beta = gamma = 1`` reproduces it).
    rule : scalar or (J,) key-velocity rule (:data:`KEY_RULES`): 0 the spline
        system of the module docstring (default), 1 the local Bessel rates
        (:func:`bessel_rates`; at ``beta = gamma = 1`` Squad's key tangents),
        2 the Bessel rates plus ``rate_offsets``.
    rate_offsets : optional (K, J, 3) unit-free corrections of the rule-2
        joints' key velocities (:func:`fit_rate_offsets`, :func:`key_spans`).
    return_ok : also return the (J,) bool mask of joints whose metric logs all
        converged (False joints were interpolated with ``beta = gamma = 1``).

    Returns
    -------
    (T, J, 4) unit quaternions, hemisphere-continuous along time, equal to the
    keys (up to sign) at the key times, C¹ at inner keys.  With two keys,
    ``beta = gamma = 1`` and scale 1 it is slerp.
    """
    kt, kq, seg, u, prep = prepare(key_times, key_q, times, beta, gamma, side, key_velocities, rule,
                                    rate_offsets)
    J = kq.shape[1]
    s = scale_array(scale, J)
    if prep is None:
        out = finish_segments(kq[seg].copy(), kq, seg, u)
        return (out, np.ones(J, dtype=bool)) if return_ok else out
    T = seg.shape[0]
    step = max(1, EVAL_CHUNK // max(J, 1))
    if T <= step:
        out = finish_segments(prep.evaluate(seg, u, s), kq, seg, u)
    else:
        # in blocks of times (temporaries stay small): _finish per block, then the sign
        # continuity along time carried across the blocks (the same values as one call)
        out = np.empty((T, J, 4))
        prev = None
        for i0 in range(0, T, step):
            blk = finish_segments(prep.evaluate(seg[i0:i0 + step], u[i0:i0 + step], s), kq,
                          seg[i0:i0 + step], u[i0:i0 + step])
            if prev is not None:
                flip = np.sum(blk[0] * prev, axis=-1) < 0                 # (J,)
                blk[:, flip] *= -1.0
            out[i0:i0 + step] = blk
            prev = blk[-1]
    return (out, prep.good) if return_ok else out


def smooth_mode(key_times, key_q, times, beta, gamma, side, scale=1.0, rule=0, rate_offsets=None):
    """Registry entry of :data:`geoanim.interpolation.GEODESIC_MODES` (``"smooth"``)."""
    return smooth_interpolate(key_times, key_q, times, beta, gamma, side, scale=scale, rule=rule,
                              rate_offsets=rate_offsets)


