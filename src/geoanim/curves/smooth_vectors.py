"""The smooth mode's translations: C¹ cubic Hermite curves through the keys with Bessel slopes
plus per-key slope offsets fitted to the source frames by linear least squares (stored in
container section ``TRAT``); the flat-space counterpart of :mod:`geoanim.curves.smooth`."""

from __future__ import annotations

import numpy as np

from ..errors import GeoanimError
from .keys import segments
from .smooth import (RATE_CHUNK, RATE_RIDGE, bessel_rates, dequantize_rate_offsets, hermite_basis, key_spans,
                     offset_add, offset_solve, offset_sums, quantize_rate_offsets)


def _check_vectors(key_times, key_v, times):
    """(kt, kv, t) as float arrays; GeoanimError unless kt is (K,) strictly increasing and
    finite, kv (K, J, 3) finite and t (T,) finite."""
    kt = np.asarray(key_times, dtype=np.float64)
    kv = np.asarray(key_v, dtype=np.float64)
    t = np.asarray(times, dtype=np.float64)
    if kt.ndim != 1 or kt.shape[0] < 1 or not np.all(np.isfinite(kt)):
        raise GeoanimError("key times must be a non-empty 1-D array of finite numbers")
    if kt.shape[0] > 1 and not np.all(np.diff(kt) > 0):
        raise GeoanimError("key times must be strictly increasing")
    if kv.ndim != 3 or kv.shape[0] != kt.shape[0] or kv.shape[2] != 3 or not np.all(np.isfinite(kv)):
        raise GeoanimError(f"key values have shape {kv.shape}, expected finite ({kt.shape[0]}, J, 3)")
    if t.ndim != 1 or not np.all(np.isfinite(t)):
        raise GeoanimError("query times must be a 1-D array of finite numbers")
    return kt, kv, t


def vector_rates(key_times, key_v):
    """(K, J, 3) Bessel slopes of vector keys (translations): the three-point rates of
    :func:`bessel_rates` with chords ``v_{k+1} - v_k`` (the chord slopes at the ends)."""
    kt = np.asarray(key_times, dtype=np.float64)
    kv = np.asarray(key_v, dtype=np.float64)
    d = np.diff(kv, axis=0)
    return bessel_rates(np.diff(kt), d, -d)


def smooth_vectors(key_times, key_v, times, rate_offsets=None):
    """C¹ cubic Hermite interpolation of vector keys (the smooth mode's translations).

    Parameters
    ----------
    key_times : (K,) strictly increasing; key_v : (K, J, 3) keys; times : (T,)
        query times, clamped to the key range.
    rate_offsets : optional (K, J, 3) corrections of the key slopes, in the
        vectors' unit: ``m_k = vector_rates_k + o_k / Δ̄_k`` (:func:`key_spans`).

    Returns
    -------
    (T, J, 3): ``h00 v_k + h01 v_{k+1} + Δ_k (h10 m_k + h11 m_{k+1})`` on segment
    ``k``; the keys at the key times.  Without offsets the slopes are the
    Bessel (Catmull-Rom on uniform keys) ones.
    """
    kt, kv, t = _check_vectors(key_times, key_v, times)
    K = kt.shape[0]
    seg, u = segments(kt, t)
    if K < 2:
        return kv[seg].copy()
    m = vector_rates(kt, kv)
    if rate_offsets is not None:
        ro = np.asarray(rate_offsets, dtype=np.float64)
        if ro.shape != kv.shape or not np.all(np.isfinite(ro)):
            raise GeoanimError(f"rate offsets must be finite with shape {kv.shape}")
        m = m + ro / key_spans(kt)[:, None, None]
    h10, h01, h11 = hermite_basis(u)
    D = np.diff(kt)[seg][:, None, None]
    out = ((1.0 - h01)[:, None, None] * kv[seg] + h01[:, None, None] * kv[seg + 1]
           + D * (h10[:, None, None] * m[seg] + h11[:, None, None] * m[seg + 1]))
    at0, at1 = u == 0.0, u == 1.0
    out[at0] = kv[seg[at0]]
    out[at1] = kv[seg[at1] + 1]
    return out


def fitted_vectors(key_times, key_v, times, target_v, *, quantum=None, out_times=None):
    """The smooth mode's translations: :func:`smooth_vectors` with the slope offsets of
    :func:`fit_vector_offsets` fitted to ``target_v`` at ``times``.

    quantum : optional step: the offsets are quantized (:func:`quantize_rate_offsets`)
        and the curve uses the dequantized ones, as the decoder will (the codec's ``TRAT``).
    out_times : where to evaluate the curve (default ``times``).

    Returns ``(curve (T', J, 3), codes (K, J, 3) int64 or None)``.
    """
    o = fit_vector_offsets(key_times, key_v, times, target_v)
    codes = None
    if quantum is not None:
        codes = quantize_rate_offsets(o, quantum)
        o = dequantize_rate_offsets(codes, quantum)
    return smooth_vectors(key_times, key_v, times if out_times is None else out_times, o), codes


def fit_vector_offsets(key_times, key_v, times, target_v, *, ridge=RATE_RIDGE):
    """Least-squares slope corrections of :func:`smooth_vectors` (translations).

    key_times (K,), key_v (K, J, 3); times (T,) source frame times (frames at key
    times are ignored), target_v (T, J, 3) source values.  Returns the (K, J, 3)
    offsets (the vectors' unit) minimising
    ``Σ_frames |curve − target|² + ridge Σ_keys |o_k|²``: the curve is linear in
    the offsets, so one banded solve (as :func:`fit_rate_offsets`, with
    ``D⁻¹ = I``).
    """
    kt, kv, t = _check_vectors(key_times, key_v, times)
    tv = np.asarray(target_v, dtype=np.float64)
    K, J = kv.shape[:2]
    if tv.shape != (t.shape[0], J, 3) or not np.all(np.isfinite(tv)):
        raise GeoanimError(f"target values must be finite with shape ({t.shape[0]}, {J}, 3)")
    out = np.zeros((K, J, 3))
    if K < 2 or J == 0:
        return out
    seg, u = segments(kt, t)
    inner = (u > 0.0) & (u < 1.0)
    if not np.any(inner):
        return out
    seg, u, tv, t = seg[inner], u[inner], tv[inner], t[inner]
    sums = offset_sums(K, J)
    step = max(1, RATE_CHUNK // max(J, 1))
    for i0 in range(0, len(seg), step):
        sl = slice(i0, i0 + step)
        h10, _, h11 = hermite_basis(u[sl])
        offset_add(sums, seg[sl], h10, h11, smooth_vectors(kt, kv, t[sl]) - tv[sl],
                    np.ones((len(h10), J)))
    o = offset_solve(kt, sums, None, ridge)
    fin = np.all(np.isfinite(o), axis=(0, 2))
    out[:, fin] = o[:, fin]
    return out
