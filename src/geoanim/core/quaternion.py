"""Unit-quaternion math on NumPy arrays.

Convention (the one used everywhere in geoanim)
-----------------------------------------------
A rotation is a unit quaternion stored as the last axis of a float64 array,
in the order ``(w, x, y, z)`` (scalar first).  All functions broadcast over
any leading axes.  ``q`` and ``-q`` are the same rotation; sequences along
time are kept *hemisphere-continuous* (``dot(q[t], q[t+1]) >= 0``) by
:func:`make_continuous`.  Composition ``mul(a, b)`` applies ``b`` first, then
``a`` (as matrices: ``R(a) @ R(b)``).  Rotation vectors (``Exp``/``Log``) are
axis times angle in radians.

scipy's :class:`~scipy.spatial.transform.Rotation` stores ``(x, y, z, w)``;
:func:`from_scipy` / :func:`to_scipy` convert.
"""

from __future__ import annotations

import numpy as np

__all__ = [
    "identity", "normalize", "mul", "conj", "inverse", "rotate",
    "from_rotvec", "to_rotvec", "exp", "log", "to_matrix", "from_matrix",
    "angle", "relative", "make_continuous", "slerp", "from_scipy", "to_scipy",
    "from_euler", "to_euler", "normalize_continuous", "normalize_continuous_block",
]


def identity(shape=()) -> np.ndarray:
    """Identity quaternions of the given leading shape."""
    q = np.zeros(tuple(np.atleast_1d(shape)) + (4,) if shape != () else (4,))
    q[..., 0] = 1.0
    return q


def normalize(q: np.ndarray) -> np.ndarray:
    """Scale quaternions to unit norm."""
    q = np.asarray(q, dtype=np.float64)
    return q / np.linalg.norm(q, axis=-1, keepdims=True)


def mul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton product ``a * b`` (rotation ``b`` first, then ``a``)."""
    a = np.asarray(a, dtype=np.float64)
    b = np.asarray(b, dtype=np.float64)
    aw, ax, ay, az = a[..., 0], a[..., 1], a[..., 2], a[..., 3]
    bw, bx, by, bz = b[..., 0], b[..., 1], b[..., 2], b[..., 3]
    out = np.empty(np.broadcast_shapes(a.shape[:-1], b.shape[:-1]) + (4,))
    out[..., 0] = aw * bw - ax * bx - ay * by - az * bz
    out[..., 1] = aw * bx + ax * bw + ay * bz - az * by
    out[..., 2] = aw * by - ax * bz + ay * bw + az * bx
    out[..., 3] = aw * bz + ax * by - ay * bx + az * bw
    return out


def conj(q: np.ndarray) -> np.ndarray:
    """Conjugate ``(w, -x, -y, -z)``; the inverse of a unit quaternion."""
    q = np.asarray(q, dtype=np.float64)
    out = np.empty(q.shape)
    out[..., 0] = q[..., 0]
    np.negative(q[..., 1:], out=out[..., 1:])
    return out


inverse = conj


def relative(p: np.ndarray, q: np.ndarray) -> np.ndarray:
    """``p⁻¹ q``: the rotation that takes ``p`` to ``q`` by right multiplication."""
    return mul(conj(p), q)


def rotate(q: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Rotate 3-vectors ``v`` by unit quaternions ``q``."""
    q = np.asarray(q, dtype=np.float64)
    v = np.asarray(v, dtype=np.float64)
    # v + w t + u × t with t = 2 u × v, component by component (the same operations as
    # np.cross, so the same values to the last bit, without its temporaries)
    w, ux, uy, uz = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    vx, vy, vz = v[..., 0], v[..., 1], v[..., 2]
    tx = 2.0 * (uy * vz - uz * vy)
    ty = 2.0 * (uz * vx - ux * vz)
    tz = 2.0 * (ux * vy - uy * vx)
    out = np.empty(np.broadcast_shapes(q.shape[:-1], v.shape[:-1]) + (3,))
    out[..., 0] = vx + w * tx + (uy * tz - uz * ty)
    out[..., 1] = vy + w * ty + (uz * tx - ux * tz)
    out[..., 2] = vz + w * tz + (ux * ty - uy * tx)
    return out


def from_rotvec(v: np.ndarray) -> np.ndarray:
    """Exp: rotation vector (axis * angle, radians) to unit quaternion."""
    v = np.asarray(v, dtype=np.float64)
    th = np.linalg.norm(v, axis=-1, keepdims=True)
    half = 0.5 * th
    # sin(th/2)/th, with its Taylor series near 0
    small = th < 1e-4
    th2 = th * th
    s = np.where(small, 0.5 - th2 / 48.0 + th2 * th2 / 3840.0,
                 np.sin(half) / np.where(small, 1.0, th))
    return np.concatenate([np.cos(half), s * v], axis=-1)


def to_rotvec(q: np.ndarray) -> np.ndarray:
    """Log: unit quaternion to rotation vector with angle in [0, π]."""
    q = np.asarray(q, dtype=np.float64)
    w = q[..., 0]
    sign = np.where(w < 0, -1.0, 1.0)
    return _rotvec(w * sign, q[..., 1] * sign, q[..., 2] * sign, q[..., 3] * sign)


def _rotvec(w, x, y, z) -> np.ndarray:
    """(..., 3) rotation vector of the quaternion components ``w >= 0`` (or -0), ``x, y, z``."""
    n = np.sqrt((x * x + y * y) + z * z)               # the order of np.linalg.norm(axis=-1)
    th = 2.0 * np.arctan2(n, w)
    small = n < 1e-8
    if small.any():
        # th / n  ->  2 / w  (1 - n^2 / (3 w^2)) near 0 (w > 0.99 there)
        with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
            ws = np.where(small, w, 1.0)
            f = np.where(small, 2.0 / ws * (1.0 - n * n / (3.0 * ws * ws)),
                         th / np.where(small, 1.0, n))
    else:
        f = th / n
    out = np.empty(np.shape(w) + (3,))
    out[..., 0] = f * x
    out[..., 1] = f * y
    out[..., 2] = f * z
    return out


exp = from_rotvec
log = to_rotvec


def to_matrix(q: np.ndarray) -> np.ndarray:
    """Rotation matrices ``(..., 3, 3)`` of unit quaternions."""
    q = np.asarray(q, dtype=np.float64)
    w, x, y, z = np.moveaxis(q, -1, 0)
    m = np.empty(q.shape[:-1] + (3, 3))
    m[..., 0, 0] = 1 - 2 * (y * y + z * z)
    m[..., 0, 1] = 2 * (x * y - w * z)
    m[..., 0, 2] = 2 * (x * z + w * y)
    m[..., 1, 0] = 2 * (x * y + w * z)
    m[..., 1, 1] = 1 - 2 * (x * x + z * z)
    m[..., 1, 2] = 2 * (y * z - w * x)
    m[..., 2, 0] = 2 * (x * z - w * y)
    m[..., 2, 1] = 2 * (y * z + w * x)
    m[..., 2, 2] = 1 - 2 * (x * x + y * y)
    return m


def _Rotation():
    # scipy.spatial costs ~0.2-0.4 s to import: load it only when a conversion needs it,
    # so that decoding (which never does) starts fast.
    from scipy.spatial.transform import Rotation
    return Rotation


def from_scipy(r) -> np.ndarray:
    """Quaternions ``(w, x, y, z)`` of a scipy Rotation."""
    return np.roll(r.as_quat(), 1, axis=-1)


def to_scipy(q: np.ndarray):
    """scipy Rotation of quaternions ``(w, x, y, z)`` (flattened to 1-D stack if batched)."""
    q = np.asarray(q, dtype=np.float64)
    return _Rotation().from_quat(np.roll(q.reshape(-1, 4) if q.ndim > 1 else q, -1, axis=-1))


def from_matrix(m: np.ndarray) -> np.ndarray:
    """Unit quaternions of rotation matrices ``(..., 3, 3)``."""
    m = np.asarray(m, dtype=np.float64)
    shape = m.shape[:-2]
    q = from_scipy(_Rotation().from_matrix(m.reshape(-1, 3, 3)))
    return q.reshape(shape + (4,))


def angle(a: np.ndarray, b: np.ndarray | None = None) -> np.ndarray:
    """Geodesic (bi-invariant) angle in radians between rotations ``a`` and ``b``.

    With one argument, the rotation angle of ``a``.  Accurate for small angles
    (uses ``atan2`` of the vector and scalar parts of ``a⁻¹ b``).
    """
    a = np.asarray(a, dtype=np.float64)
    if b is None:
        w, x, y, z = a[..., 0], a[..., 1], a[..., 2], a[..., 3]
    else:
        # the components of mul(conj(a), b), without the stacked array
        b = np.asarray(b, dtype=np.float64)
        aw, ax, ay, az = a[..., 0], a[..., 1], a[..., 2], a[..., 3]
        bw, bx, by, bz = b[..., 0], b[..., 1], b[..., 2], b[..., 3]
        w = aw * bw + ax * bx + ay * by + az * bz
        x = aw * bx - ax * bw - ay * bz + az * by
        y = aw * by + ax * bz - ay * bw - az * bx
        z = aw * bz - ax * by + ay * bx - az * bw
    n = np.sqrt((x * x + y * y) + z * z)
    return 2.0 * np.arctan2(n, np.abs(w))


def normalize_continuous(q: np.ndarray, block: int = 1 << 14) -> np.ndarray:
    """``make_continuous(normalize(q), axis=0)`` with one copy of ``q`` and small
    temporaries (blocks of ``block`` entries along axis 0): the same values."""
    out = np.array(q, dtype=np.float64, copy=True)
    F = out.shape[0]
    prev = None
    for f0 in range(0, F, block):
        prev = normalize_continuous_block(out[f0:f0 + block], prev)
    return out


def normalize_continuous_block(blk: np.ndarray, prev=None):
    """One block of :func:`normalize_continuous`, in place: ``blk`` (n, ..., 4) normalized and
    made hemisphere-continuous along axis 0, carried from ``prev`` (the previous block's last
    entry, as returned here; None for the first block).  Returns the new last entry (a copy),
    or ``prev`` for an empty block."""
    if not len(blk):
        return prev
    blk /= np.linalg.norm(blk, axis=-1, keepdims=True)
    # sign parity along axis 0, carried from the previous block's last (flipped) entry
    ref = np.concatenate([prev[None], blk[:-1]], axis=0) if prev is not None else blk[:-1]
    d = np.sum((blk if prev is not None else blk[1:]) * ref, axis=-1) < 0
    flips = np.cumsum(d, axis=0) % 2
    if prev is None:
        flips = np.concatenate([np.zeros((1,) + flips.shape[1:], dtype=flips.dtype), flips], axis=0)
    blk *= (1.0 - 2.0 * flips)[..., None]
    return blk[-1].copy()


def make_continuous(q: np.ndarray, axis: int = 0) -> np.ndarray:
    """Flip signs so that consecutive quaternions along ``axis`` have ``dot >= 0``."""
    q = np.array(q, dtype=np.float64, copy=True)
    q = np.moveaxis(q, axis, 0)
    if q.shape[0] > 1:
        d = np.sum(q[1:] * q[:-1], axis=-1)
        flips = np.cumsum(d < 0, axis=0) % 2
        sign = np.concatenate([np.ones((1,) + flips.shape[1:]), 1.0 - 2.0 * flips], axis=0)
        q = q * sign[..., None]
    return np.moveaxis(q, 0, axis)


def shortest_log(p: np.ndarray, q: np.ndarray) -> np.ndarray:
    """``Log(p⁻¹ q')`` with ``q' = ±q`` on ``p``'s hemisphere (``p · q' >= 0``): the rotation
    vector of the shortest arc from ``p`` to ``q``, which :func:`slerp` of ``p`` and ``q'``
    scales by ``t``.  ``p``, ``q`` (..., 4)."""
    p = np.asarray(p, dtype=np.float64)
    q = np.asarray(q, dtype=np.float64)
    pw, px, py, pz = p[..., 0], p[..., 1], p[..., 2], p[..., 3]
    qw, qx, qy, qz = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    dot = pw * qw + px * qx + py * qy + pz * qz        # the order of sum(axis=-1)
    q = np.where((dot < 0)[..., None], -q, q)
    qw, qx, qy, qz = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    # the components of mul(conj(p), q) (a - (-x) y is a + x y, bit for bit), whose w is >= 0
    # (or -0, or NaN) here: to_rotvec's sign step would change nothing
    return _rotvec(pw * qw + px * qx + py * qy + pz * qz, pw * qx - px * qw - py * qz + pz * qy,
                   pw * qy + px * qz - py * qw - pz * qx, pw * qz - px * qy + py * qx - pz * qw)


def slerp(p: np.ndarray, q: np.ndarray, t) -> np.ndarray:
    """Spherical linear interpolation ``p · Exp(t · Log(p⁻¹ q))`` (shortest arc).

    ``t`` broadcasts against the leading axes of ``p`` and ``q``.
    """
    p = np.asarray(p, dtype=np.float64)
    q = np.asarray(q, dtype=np.float64)
    t = np.asarray(t, dtype=np.float64)
    v = to_rotvec(mul(conj(p), q))
    return mul(p, from_rotvec(t[..., None] * v))


def _scipy_seq(order: str) -> str:
    return order.upper()  # intrinsic rotations, as BVH channels are applied


def from_euler(order: str, angles_deg: np.ndarray) -> np.ndarray:
    """Quaternions from intrinsic Euler angles in degrees, applied in channel order.

    ``order`` is e.g. ``"ZXY"`` for channels ``Zrotation Xrotation Yrotation``:
    the matrix is ``Rz @ Rx @ Ry`` (the BVH convention).
    """
    a = np.asarray(angles_deg, dtype=np.float64)
    shape = a.shape[:-1]
    r = _Rotation().from_euler(_scipy_seq(order), a.reshape(-1, 3), degrees=True)
    return from_scipy(r).reshape(shape + (4,))


def to_euler(order: str, q: np.ndarray) -> np.ndarray:
    """Intrinsic Euler angles in degrees (inverse of :func:`from_euler`)."""
    q = np.asarray(q, dtype=np.float64)
    shape = q.shape[:-1]
    import warnings
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # gimbal-lock warning: the angles still compose to q
        e = to_scipy(q.reshape(-1, 4)).as_euler(_scipy_seq(order), degrees=True)
    return e.reshape(shape + (3,))
