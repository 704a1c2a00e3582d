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
