"""Keyframe selection and every rotation interpolation method geoanim compares.

Conventions
-----------
Quaternions are ``(w, x, y, z)`` unit float64 on the last axis (see
:mod:`geoanim.quaternion`).  Key times are seconds, strictly increasing.
Query times outside ``[key_times[0], key_times[-1]]`` are clamped to it.

A query time ``t`` falls in segment ``i`` when ``key_times[i] <= t <
key_times[i + 1]`` (the last key time belongs to the last segment); the
segment parameter is ``u = (t - key_times[i]) / (key_times[i + 1] -
key_times[i])`` in ``[0, 1]`` (see :func:`segments`).  Every method returns
the key rotation *exactly* (bit for bit, up to sign) at ``u == 0`` and
``u == 1``, so every method passes through the keyframes.  Outputs are
hemisphere-continuous along time (``dot(out[t], out[t + 1]) >= 0``), so the
sign of a returned key may differ from the sign of the input key.

Methods (``interpolate(method, ...)``)
--------------------------------------
``step``
    piecewise constant: the previous key (the last key at and after the last
    key time).
``linear``
    component-wise linear interpolation of the *stored channels* (the
    "cartesian" baseline).  With ``key_euler`` (K, J, 3, degrees, in each
    joint's channel order) and ``orders`` (J strings such as ``"ZXY"``, or
    ``None`` for a joint without Euler channels) the three angles are
    interpolated linearly and converted with :func:`quaternion.from_euler`;
    the angles are taken as given (no unwrapping here: the caller passes the
    file's channels).  Otherwise (and for joints whose order is ``None``) the
    four quaternion components are interpolated linearly and normalised
    (nlerp), after flipping ``q[i + 1]`` into ``q[i]``'s hemisphere.
``slerp``
    ``q_i Exp(u Log(q_i⁻¹ q_{i+1}))`` along the shortest arc.
``squad``
    Shoemake's spherical quadrangle interpolation,
    ``squad(u) = slerp(slerp(q_i, q_{i+1}, u), slerp(s_i, s_{i+1}, u), 2u(1-u))``
    with inner control points
    ``s_i = q_i exp(-(log(q_i⁻¹ q_{i+1}) + log(q_i⁻¹ q_{i-1})) / 4)``
    (quaternion log/exp: ``log`` of a unit quaternion is half its rotation
    vector, so in rotation vectors ``s_i = q_i Exp(-(r_+ + r_-) / 4)`` with
    ``r_± = Log(q_i⁻¹ q_{i±1})``).  Sign handling: the keys are first made
    hemisphere-continuous (each ``q_{i±1}`` is in ``q_i``'s hemisphere, so
    ``Log`` with angle in ``[0, π]`` is the neighbour's own log); the three
    slerps of the formula are then quaternion (S³) slerps
    ``a (a⁻¹ b)^u`` *without* shortest-arc flipping, as in Shoemake's paper, so
    the curve is continuous in ``u`` even when ``s_i`` and ``s_{i+1}`` are
    more than 90° apart on S³.  Endpoint rule: ``s_0 = q_0`` and
    ``s_{K-1} = q_{K-1}``; this is identical to reflecting phantom keys
    ``q_{-1} = q_0 (q_0⁻¹ q_1)⁻¹`` (and likewise at the end).  Non-uniform key
    spacing is *not* compensated: the control points use the key values only
    and each segment is parameterised by its own ``u`` in ``[0, 1]``, so the
    tangent is continuous in ``u`` but its speed in seconds jumps where the
    segment lengths change (e.g. at a shorter last segment).
``spline``
    scipy's :class:`~scipy.spatial.transform.RotationSpline` (cubic in the
    rotation vector, C² angular velocity) through the keys at the key times,
    one spline per joint; with two keys it is slerp.
``geodesic``
    piecewise geodesics of the per-joint invariant metric ``diag(1, beta,
    gamma)`` on SO(3), left- (``side`` 0) or right-invariant (``side`` 1)
    (params ``beta (J,)``, ``gamma (J,)``, ``side (J,)``; scalars and the
    strings ``"left"``/``"right"`` broadcast).  One :func:`geodesic.log` per
    joint and segment, then :func:`geodesic.sample` at the query times.  If
    ``log`` reports not ok for a (segment, joint), that segment is
    interpolated by slerp instead (deterministic fallback); use
    :func:`geodesic_interpolate` with ``return_ok=True`` to get the ok mask.
    ``beta = gamma = 1`` is the bi-invariant metric, i.e. slerp.

Geodesic-family modes are registered in :data:`GEODESIC_MODES` (name ->
``fn(key_times, key_q, times, beta, gamma, side) -> (T, J, 4)``); other
modules (the smooth mode, the codec, the fit) add and look up modes there.

Translations and scales: :func:`interpolate_vectors` interpolates vectors
with each rotation method's *flat-space form* (``VECTOR_METHODS``): the rule
the rotation method reduces to when every key rotation is about one fixed axis,
where rotations add like numbers.  ``step`` holds the previous key; ``linear``,
``slerp`` and ``geodesic`` are linear; ``squad`` is Shoemake's formula with
straight lines for slerps (a cubic Hermite with Catmull-Rom slopes in the
segment parameter); ``spline`` is the C² cubic spline with the end slopes of
RotationSpline (the first and last chords).  :mod:`geoanim.evaluate` uses
these for each row's translations (``translations="own"``) or linear for
every row (``translations="linear"``).

Keyframe selection: :func:`keyframe_indices`; callers use step
:data:`DEFAULT_STEP` (4) when neither a step nor a rate is given.
"""

from __future__ import annotations

import numpy as np

from ..core import quaternion as qm
from ..errors import GeoanimError
from .keys import align_next, check_keys, finish_segments, metric_array, segments, side_array
from .smooth import smooth_mode
from ..core.indices import unique

__all__ = [
    "DEFAULT_STEP", "GEODESIC_MODES", "keyframe_indices", "segments",
    "interpolate", "interpolate_vectors", "geodesic_interpolate", "squad_controls",
    "side_array", "VECTOR_METHODS",
]

DEFAULT_STEP = 4
"""Keyframe step used by the codec and ``geoanim eval`` when none is given."""

# ---------------------------------------------------------------------------
# keyframe selection
# ---------------------------------------------------------------------------

def keyframe_indices(frames, step=None, rate=None) -> np.ndarray:
    """Indices of uniformly spaced keyframes among ``frames`` frames.

    Parameters
    ----------
    frames : int
        Number of frames ``F >= 1``.
    step : int, optional
        Keep every ``step``-th frame (``0, step, 2 step, ...``) plus the last
        frame.  ``step >= 1``.
    rate : float, optional
        Keep a fraction ``rate`` in ``(0, 1]`` of the frames: ``K =
        max(2, floor(rate F + 1/2))`` keys (at most ``F``), at
        ``floor(i (F - 1) / (K - 1) + 1/2)`` for ``i = 0 .. K-1``.

    Give at most one of ``step`` and ``rate``; with neither, ``step =
    DEFAULT_STEP`` (4, the codec's default).

    Returns
    -------
    (K,) int64, strictly increasing, always containing ``0`` and ``F - 1``.
    """
    try:
        F = int(frames)
    except (TypeError, ValueError):
        raise GeoanimError(f"frame count {frames!r} is not an integer") from None
    if F != frames or F < 1:
        raise GeoanimError(f"frame count {frames!r} must be a positive integer")
    if step is not None and rate is not None:
        raise GeoanimError("give either a key step or a key rate, not both")
    if rate is None:
        s = DEFAULT_STEP if step is None else step
        try:
            si = int(s)
        except (TypeError, ValueError):
            raise GeoanimError(f"key step {s!r} is not an integer") from None
        if si != s or si < 1:
            raise GeoanimError(f"key step {s!r} must be an integer >= 1")
        idx = np.arange(0, F, si, dtype=np.int64)
        if idx[-1] != F - 1:
            idx = np.append(idx, np.int64(F - 1))
        return idx
    try:
        r = float(rate)
    except (TypeError, ValueError):
        raise GeoanimError(f"key rate {rate!r} is not a number") from None
    if not (np.isfinite(r) and 0.0 < r <= 1.0):
        raise GeoanimError(f"key rate {rate!r} must be in (0, 1]")
    if F == 1:
        return np.zeros(1, dtype=np.int64)
    K = min(F, max(2, int(np.floor(r * F + 0.5))))
    idx = np.floor(np.arange(K) * ((F - 1) / (K - 1)) + 0.5).astype(np.int64)
    idx[-1] = F - 1
    return unique(idx)


# ---------------------------------------------------------------------------
# helpers
# ---------------------------------------------------------------------------


# ---------------------------------------------------------------------------
# the methods
# ---------------------------------------------------------------------------

def _previous_key(kt, t):
    """Index of the key at or before each (clamped) query time."""
    tc = np.clip(t, kt[0], kt[-1])
    return np.clip(np.searchsorted(kt, tc, side="right") - 1, 0, kt.shape[0] - 1)


def _step(kt, kq, t, **_):
    return qm.make_continuous(kq[_previous_key(kt, t)].copy(), axis=0)


def _nlerp(kq, seg, u):
    a = align_next(kq)
    p = a[seg]
    q = a[np.minimum(seg + 1, a.shape[0] - 1)]
    w = u[:, None, None]
    return (1.0 - w) * p + w * q


def _linear(kt, kq, t, key_euler=None, orders=None, **_):
    seg, u = segments(kt, t)
    K, J = kq.shape[:2]
    out = _nlerp(kq, seg, u)
    if key_euler is not None:
        e = np.asarray(key_euler, dtype=np.float64)
        if e.shape != (K, J, 3):
            raise GeoanimError(f"key_euler has shape {e.shape}, expected ({K}, {J}, 3)")
        if not np.all(np.isfinite(e)):
            raise GeoanimError("key_euler angles are not finite")
        if orders is None or len(orders) != J:
            raise GeoanimError("linear interpolation of Euler angles needs one rotation order per joint")
        e1 = e[np.minimum(seg + 1, K - 1)]
        ang = e[seg] + u[:, None, None] * (e1 - e[seg])       # (T, J, 3)
        groups = {}
        for j, o in enumerate(orders):
            if o is None:
                continue
            o = str(o).upper()
            if len(o) != 3 or set(o) != set("XYZ"):
                raise GeoanimError(f"rotation order {o!r} is not a permutation of XYZ")
            groups.setdefault(o, []).append(j)
        for o in sorted(groups):
            js = np.asarray(groups[o])
            out[:, js] = qm.from_euler(o, ang[:, js])
    return finish_segments(out, kq, seg, u)


def _slerp(kt, kq, t, **_):
    seg, u = segments(kt, t)
    if kq.shape[0] == 1:
        return finish_segments(kq[seg].copy(), kq, seg, u)
    out = qm.slerp(kq[seg], kq[seg + 1], u[:, None])
    return finish_segments(out, kq, seg, u)


def _slerp_s3(p, q, t):
    """Quaternion slerp ``p (p⁻¹ q)^t`` on S³ (no shortest-arc flip); t (..., 1)."""
    d = qm.mul(qm.conj(p), q)
    w = np.clip(d[..., :1], -1.0, 1.0)
    v = d[..., 1:]
    n = np.linalg.norm(v, axis=-1, keepdims=True)
    th = np.arctan2(n, w)                      # half angle in [0, π]
    small = n < 1e-12
    f = np.where(small, 1.0, th / np.where(small, 1.0, n))  # half-angle rotvec factor
    h = t * f * v                              # half rotation vector of d^t
    hn = np.linalg.norm(h, axis=-1, keepdims=True)
    sm = hn < 1e-8
    sinc = np.where(sm, 1.0 - hn * hn / 6.0, np.sin(hn) / np.where(sm, 1.0, hn))
    e = np.concatenate([np.cos(hn), sinc * h], axis=-1)
    return qm.mul(p, e)


def squad_controls(key_q) -> np.ndarray:
    """Shoemake's inner control points ``s_i`` (K, J, 4) of keys (K, J, 4).

    ``s_i = q_i Exp(-(Log(q_i⁻¹ q_{i+1}) + Log(q_i⁻¹ q_{i-1})) / 4)`` for inner
    keys, ``s_0 = q_0`` and ``s_{K-1} = q_{K-1}`` (see the module docstring).
    The keys are made hemisphere-continuous first; ``s`` matches their signs.
    """
    kq = align_next(np.asarray(key_q, dtype=np.float64))
    s = kq.copy()
    if kq.shape[0] >= 3:
        qi = kq[1:-1]
        inv = qm.conj(qi)
        r_next = qm.to_rotvec(qm.mul(inv, kq[2:]))
        r_prev = qm.to_rotvec(qm.mul(inv, kq[:-2]))
        s[1:-1] = qm.mul(qi, qm.from_rotvec(-0.25 * (r_next + r_prev)))
    return s


def _squad(kt, kq, t, **_):
    seg, u = segments(kt, t)
    if kq.shape[0] == 1:
        return finish_segments(kq[seg].copy(), kq, seg, u)
    q = align_next(kq)
    s = squad_controls(q)
    uu = u[:, None, None]
    a = _slerp_s3(q[seg], q[seg + 1], uu)
    b = _slerp_s3(s[seg], s[seg + 1], uu)
    out = _slerp_s3(a, b, 2.0 * uu * (1.0 - uu))
    return finish_segments(out, kq, seg, u)


def _spline(kt, kq, t, **_):
    from scipy.spatial.transform import RotationSpline
    seg, u = segments(kt, t)
    K, J = kq.shape[:2]
    if K < 3:
        return _slerp(kt, kq, t)
    tc = np.clip(t, kt[0], kt[-1])
    out = np.empty((t.shape[0], J, 4))
    for j in range(J):  # RotationSpline is one sequence at a time
        sp = RotationSpline(kt, qm.to_scipy(kq[:, j]))
        out[:, j] = qm.from_scipy(sp(tc))
    return finish_segments(out, kq, seg, u)


def geodesic_interpolate(key_times, key_q, times, beta, gamma, side, *, return_ok=False):
    """Piecewise geodesic interpolation with per-joint invariant metrics.

    Parameters
    ----------
    key_times : (K,) strictly increasing seconds.
    key_q : (K, J, 4) key rotations.
    times : (T,) query seconds (clamped to the key range).
    beta, gamma : (J,) (or scalars) inertia ratios of ``Z = diag(1, beta, gamma)``, > 0.
    side : (J,) 0 = left-, 1 = right-invariant (or ``"left"``/``"right"``).
    return_ok : also return the (K - 1, J) bool mask of segments whose
        ``geodesic.log`` succeeded (False segments were interpolated by slerp).

    Returns
    -------
    (T, J, 4) unit quaternions, hemisphere-continuous; with ``return_ok``,
    ``(q, ok)``.

    One ``geodesic.log`` per segment and joint (vectorised), then one
    ``geodesic.sample`` over all (time, joint) pairs, gathered by segment.
    """
    from ..core import geodesic as gd
    kt, kq, t = check_keys(key_times, key_q, times)
    K, J = kq.shape[:2]
    seg, u = segments(kt, t)
    if K == 1:
        out = finish_segments(kq[seg].copy(), kq, seg, u)
        ok = np.ones((0, J), dtype=bool)
        return (out, ok) if return_ok else out
    b = metric_array(beta, "beta", (J,))
    g = metric_array(gamma, "gamma", (J,))
    sd = side_array(side, (J,))
    a = align_next(kq)
    p, q = a[:-1], a[1:]
    bb = np.broadcast_to(b, (K - 1, J))
    gg = np.broadcast_to(g, (K - 1, J))
    ss = np.broadcast_to(sd, (K - 1, J))
    v, ok = gd.log_or_zero(p, q, bb, gg, ss)
    T = t.shape[0]
    uu = np.ascontiguousarray(np.broadcast_to(u[:, None], (T, J)))
    out = np.asarray(gd.sample(p[seg], v[seg], bb[seg], gg[seg], ss[seg], uu), dtype=np.float64)
    bad = ~ok[seg]                                            # (T, J)
    if np.any(bad):
        ti, ji = np.nonzero(bad)
        si = seg[ti]
        out[ti, ji] = qm.slerp(p[si, ji], q[si, ji], u[ti])
    out = finish_segments(out, kq, seg, u)
    return (out, ok) if return_ok else out


def _geodesic_mode(key_times, key_q, times, beta, gamma, side):
    return geodesic_interpolate(key_times, key_q, times, beta, gamma, side)


GEODESIC_MODES = {"geodesic": _geodesic_mode, "smooth": smooth_mode}
"""Geodesic-family modes: name -> ``fn(key_times, key_q, times, beta, gamma, side) -> (T, J, 4)``."""


_BASIC = {"step": _step, "linear": _linear, "slerp": _slerp, "squad": _squad, "spline": _spline}


def interpolate(method, key_times, key_q, times, **params) -> np.ndarray:
    """Interpolate key rotations at query times with a named method.

    Parameters
    ----------
    method : str
        ``step``, ``linear``, ``slerp``, ``squad``, ``spline``, or a mode of
        :data:`GEODESIC_MODES` (``geodesic``, ...).
    key_times : (K,) strictly increasing seconds, ``K >= 1``.
    key_q : (K, J, 4) key rotations (w, x, y, z); normalised here.
    times : (T,) query seconds, clamped to ``[key_times[0], key_times[-1]]``.
    **params
        ``linear``: ``key_euler`` (K, J, 3) degrees and ``orders`` (J,) (both
        optional, see the module docstring).  Geodesic modes: ``beta``,
        ``gamma``, ``side`` (required).  Other methods take none; unknown
        params are ignored by the basic methods.

    Returns
    -------
    (T, J, 4) unit quaternions, hemisphere-continuous along time, equal to the
    keys (up to sign) at the key times.
    """
    m = str(method)
    if m in GEODESIC_MODES:
        missing = [k for k in ("beta", "gamma", "side") if k not in params]
        if missing:
            raise GeoanimError(f"interpolation mode {m!r} needs metric parameters {', '.join(missing)}")
        kt, kq, t = check_keys(key_times, key_q, times)
        return GEODESIC_MODES[m](kt, kq, t, params["beta"], params["gamma"], params["side"])
    if m not in _BASIC:
        known = ", ".join(list(_BASIC) + sorted(k for k in GEODESIC_MODES if k not in _BASIC))
        raise GeoanimError(f"unknown interpolation method {m!r} (known: {known})")
    kt, kq, t = check_keys(key_times, key_q, times)
    return _BASIC[m](kt, kq, t, **params)


VECTOR_METHODS = ("step", "linear", "squad", "spline")
"""Vector rules of :func:`interpolate_vectors` (see the module docstring)."""


def interpolate_vectors(key_times, key_v, times, method="linear") -> np.ndarray:
    """Interpolation of vectors (translations, scales) at query times.

    Parameters
    ----------
    key_times : (K,) strictly increasing seconds.
    key_v : (K, ...) values.
    times : (T,) seconds, clamped to the key range.
    method : one of :data:`VECTOR_METHODS`, the flat-space form of the rotation
        method of the same name (``slerp`` and ``geodesic`` are ``linear``):

        ``step``
            the previous key (as the rotation ``step``).
        ``linear`` (default)
            ``v_i + u (v_{i+1} - v_i)``.
        ``squad``
            ``L(L(v_i, v_{i+1}, u), L(s_i, s_{i+1}, u), 2u(1-u))`` with ``L`` the
            straight line and ``s_i = v_i - (v_{i+1} - 2 v_i + v_{i-1}) / 4``
            (``s_0 = v_0``, ``s_{K-1} = v_{K-1}``): Shoemake's squad in a flat
            space, a cubic Hermite in ``u`` with slopes ``(v_{i+1} - v_{i-1}) / 2``
            per segment (the chord at the ends); key spacing not compensated,
            as the rotation ``squad``.
        ``spline``
            the C² cubic spline through the keys at the key times with end
            slopes ``(v_1 - v_0) / Δ_0`` and ``(v_{K-1} - v_{K-2}) / Δ_{K-2}``:
            what :class:`~scipy.spatial.transform.RotationSpline` computes for
            rotations about one axis (its first and last angular rates are the
            end chords'); linear with two keys.

    Returns
    -------
    (T, ...): equal to the keys at the key times (bit for bit).
    """
    kt = np.asarray(key_times, dtype=np.float64)
    kv = np.asarray(key_v, dtype=np.float64)
    t = np.asarray(times, dtype=np.float64)
    if kt.ndim != 1 or kt.shape[0] < 1 or kv.shape[:1] != kt.shape:
        raise GeoanimError(f"key values of shape {kv.shape} do not match key times of shape {kt.shape}")
    if kt.shape[0] > 1 and not np.all(np.diff(kt) > 0):
        raise GeoanimError("key times must be strictly increasing")
    if method not in VECTOR_METHODS:
        raise GeoanimError(f"unknown vector interpolation {method!r} (known: {', '.join(VECTOR_METHODS)})")
    seg, u = segments(kt, t)
    K = kt.shape[0]
    if K == 1:
        return kv[seg].copy()
    if method == "step":
        return kv[_previous_key(kt, t)].copy()
    w = u.reshape(u.shape + (1,) * (kv.ndim - 1))
    a, b = kv[seg], kv[seg + 1]
    if method == "linear" or K == 2:
        out = a + w * (b - a)
    elif method == "squad":
        s = kv.copy()
        s[1:-1] = kv[1:-1] - 0.25 * (kv[2:] - 2.0 * kv[1:-1] + kv[:-2])
        lin = a + w * (b - a)
        out = lin + (2.0 * w * (1.0 - w)) * ((s[seg] + w * (s[seg + 1] - s[seg])) - lin)
    else:
        from scipy.interpolate import CubicSpline
        d0 = (kv[1] - kv[0]) / (kt[1] - kt[0])
        d1 = (kv[-1] - kv[-2]) / (kt[-1] - kt[-2])
        out = CubicSpline(kt, kv, axis=0, bc_type=((1, d0), (1, d1)))(np.clip(t, kt[0], kt[-1]))
    at0, at1 = u == 0.0, u == 1.0
    out[at0] = a[at0]
    out[at1] = b[at1]
    return out
