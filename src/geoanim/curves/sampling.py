"""Rotations and vectors sampled from keys at source-frame positions: the decoder's path
(bounded memory), which the encoder's validation calls with the same arguments."""

from __future__ import annotations

import numpy as np

from ..core import geodesic as gd
from ..core import quaternion as qm
from ..errors import GeoanimError
from . import interpolation as ip
from .keys import metric_array, side_array


def constant_tracks(values: np.ndarray, rel_tol: float = 0.0, size: float = 0.0) -> np.ndarray:
    """(J,) bool: joints whose track ``values`` (F, J, n) is constant in time.

    rel_tol = 0 (default): exactly constant.  rel_tol > 0: a track is constant
    when ``max |v(f) - v(0)| <= rel_tol * max(max |v(f)|, size)`` (maxima over
    frames and components), i.e. it varies less than the relative resolution
    ``rel_tol`` of its own magnitude or of ``size`` (e.g. the skeleton height
    for translations): float noise on a still translation or scale.
    """
    v = np.asarray(values)
    ax = tuple(i for i in range(v.ndim) if i != 1)
    exact = np.all(v == v[:1], axis=ax)
    if not rel_tol or v.shape[0] == 0:
        return exact
    dev = np.max(np.abs(v - v[:1]), axis=ax)
    mag = np.maximum(np.max(np.abs(v), axis=ax), float(size) if np.isfinite(size) else 0.0)
    return exact | (dev <= float(rel_tol) * mag)


CHUNK_SAMPLES = 1 << 19
"""Samples (positions x joints) per interpolation call: bounds the decoder's memory."""


def sample_rotations(interp, key_frames, key_q, x, beta, gamma, side) -> np.ndarray:
    """Interpolated rotations at source-frame positions ``x``.

    interp:      mode name in :data:`geoanim.interpolation.GEODESIC_MODES`.
    key_frames:  (K,) key frame indices (the key "times", in frames).
    key_q:       (K, J, 4) key rotations.
    x:           (T,) positions in source frames (``k * fps_source / fps_out``).
    beta, gamma: (J,) metric ratios; side: (J,) 0 left, 1 right.

    Returns (T, J, 4).  This is the decoder's rotation path; the fit's final
    validation calls it with the same arguments, so the encoder measures
    exactly what the decoder produces.
    """
    if interp not in ip.GEODESIC_MODES:
        raise GeoanimError(f"unknown interpolation mode {interp!r}")
    kf = np.asarray(key_frames, dtype=np.float64)
    kq = np.asarray(key_q, dtype=np.float64)
    x = np.asarray(x, dtype=np.float64)
    beta, gamma, side = (np.broadcast_to(np.asarray(a), (kq.shape[1],)) for a in (beta, gamma, side))
    T, J = len(x), kq.shape[1]
    if T * J <= CHUNK_SAMPLES:
        return _interp(interp, kf, kq, x, beta, gamma, side)
    # in pieces of at most CHUNK_SAMPLES samples: by joints (every mode is per joint),
    # and for the piecewise geodesic mode also by time, each piece with only the keys
    # it needs (the mode is local per segment); results are the same element by element
    out = np.empty((T, J, 4))
    jstep = max(1, CHUNK_SAMPLES // max(T, 1))
    tstep = T if (interp != "geodesic" or jstep > 1) else max(2, CHUNK_SAMPLES)
    for a in range(0, J, jstep):
        b = min(J, a + jstep)
        for t0 in range(0, T, tstep):
            t1 = min(T, t0 + tstep)
            xs = x[t0:t1]
            k0, k1 = 0, len(kf)
            if tstep < T:
                k0 = max(0, int(np.searchsorted(kf, xs.min(), side="right")) - 1)
                k1 = min(len(kf), int(np.searchsorted(kf, xs.max(), side="left")) + 1)
                k1 = max(k1, min(len(kf), k0 + 2))
            out[t0:t1, a:b] = _interp(interp, kf[k0:k1], kq[k0:k1, a:b], xs,
                                      beta[a:b], gamma[a:b], side[a:b])
    return out


def _interp(interp, kf, kq, x, beta, gamma, side):
    with np.errstate(all="ignore"):
        return ip.interpolate(interp, kf, kq, x, beta=beta, gamma=gamma, side=side)


def sample_vectors(key_frames, key_v, x) -> np.ndarray:
    """Linear interpolation of (K, J, 3) key translations / scales at positions ``x``."""
    return ip.interpolate_vectors(np.asarray(key_frames, dtype=np.float64), key_v,
                                  np.asarray(x, dtype=np.float64))


def sample_own_keys(key_frames, key_q, mask, beta, gamma, side) -> np.ndarray:
    """(n, 4) rotations at the entries ``~mask`` of ``key_q`` (K, J, 4), each joint interpolated
    by its piecewise geodesic between its own keys (``mask[:, j]``), all joints in one pass.

    ``key_frames`` (K,) strictly increasing; ``mask`` (K, J) bool, every joint keeping its first
    and last key; ``beta``, ``gamma``, ``side`` (J,).  The entries come in ``np.nonzero(~mask.T)``
    order (by joint, then key).  Each value equals, bit for bit, row ``i`` of
    ``sample_rotations("geodesic", key_frames[kk], key_q[kk, j:j + 1], key_frames[~kk], ...)``
    with ``kk = mask[:, j]``: the same checks and normalization of the kept keys (one pass:
    a key :func:`geoanim.curves.keys.check_keys` normalizes is unit to 1e-12 when checked
    again), each joint's keys aligned along its own keys, one metric log per segment used, the
    samples by :func:`geoanim.core.geodesic.sample` with SLERP where the log failed, and the
    results normalized and made hemisphere-continuous along each joint's own samples."""
    kf = np.asarray(key_frames, dtype=np.float64)
    kq = np.asarray(key_q, dtype=np.float64)
    m = np.asarray(mask, dtype=bool)
    K, J = m.shape
    b = metric_array(beta, "beta", (J,))
    g = metric_array(gamma, "gamma", (J,))
    sd = side_array(side, (J,))
    jk, ik = np.nonzero(m.T)                  # kept entries, by joint then key
    jd, idd = np.nonzero(~m.T)                # the entries to fill, in the same order
    if not len(jd):
        return np.zeros((0, 4))
    if np.any(m[0] == 0) or np.any(m[-1] == 0):
        raise GeoanimError("a joint's first or last key is masked")
    # check_keys on each joint's kept keys and query times
    if not np.all(np.isfinite(kf)):
        raise GeoanimError("key or query times are not finite")
    same = jk[1:] == jk[:-1]
    if not np.all(np.diff(kf[ik])[same] > 0):
        raise GeoanimError("key times must be strictly increasing")
    q = kq[ik, jk]
    if not np.all(np.isfinite(q)):
        raise GeoanimError("key rotations are not finite")
    n = np.linalg.norm(q, axis=-1, keepdims=True)
    if np.any(n < 1e-12):
        raise GeoanimError("key rotations contain a zero quaternion")
    q = np.where(np.abs(n - 1.0) < 1e-12, q, q / n)
    # align_next along each joint's own keys: cumulative sign parity, restarted per joint
    flip = np.zeros(len(q), dtype=np.int64)
    flip[1:] = (np.sum(q[1:] * q[:-1], axis=-1) < 0) & same
    start = np.searchsorted(jk, jk)           # each kept entry's joint's first kept entry
    par = np.cumsum(flip)
    par = (par - par[start]) % 2
    a = q * (1.0 - 2.0 * par)[:, None]
    # each filled entry's segment of its joint's own keys: kept entries r - 1 and r
    r = np.searchsorted(jk * K + ik, jd * K + idd)
    seg, inv = np.unique(r, return_inverse=True)
    p0, p1 = a[seg - 1], a[seg]
    jj = jk[seg]
    with np.errstate(all="ignore"):
        v, ok = gd.log_or_zero(p0, p1, b[jj], g[jj], sd[jj])
    t0 = kf[ik[r - 1]]
    u = np.clip((kf[idd] - t0) / (kf[ik[r]] - t0), 0.0, 1.0)
    jq = jk[r]
    with np.errstate(all="ignore"):
        out = np.asarray(gd.sample(p0[inv], v[inv], b[jq], g[jq], sd[jq], u), dtype=np.float64)
        bad = ~ok[inv]
        if np.any(bad):
            out[bad] = qm.slerp(p0[inv][bad], p1[inv][bad], u[bad])
    # finish_segments: unit norm, the keys themselves at u = 0 / 1, continuity per joint
    nn = np.linalg.norm(out, axis=-1, keepdims=True)
    out = np.where(np.abs(nn - 1.0) < 1e-15, out, out / nn)
    for at, k in ((u == 0.0, r - 1), (u == 1.0, r)):
        if np.any(at):
            out[at] = q[k[at]]
    sq = jd[1:] == jd[:-1]
    flip = np.zeros(len(out), dtype=np.int64)
    flip[1:] = (np.sum(out[1:] * out[:-1], axis=-1) < 0) & sq
    start = np.searchsorted(jd, jd)
    par = np.cumsum(flip)
    par = (par - par[start]) % 2
    return out * (1.0 - 2.0 * par)[:, None]
