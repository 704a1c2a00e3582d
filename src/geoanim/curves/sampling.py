"""Rotations and vectors sampled from keys at source-frame positions: the decoder's path
(bounded memory), which the encoder's validation calls with the same arguments."""

from __future__ import annotations

import numpy as np

from ..errors import GeoanimError
from . import interpolation as ip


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
