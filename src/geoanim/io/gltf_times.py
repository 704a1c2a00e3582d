"""glTF key times to frames: a sampler's value at any time, the frame grid a clip gets
(the key rate when the keys lie on one grid, else the coarsest rate of
:data:`RESAMPLE_RATES` whose resampling error is within the bound), and that error.
See ``docs/gltf.md``, "Frame grid"."""

from __future__ import annotations

import math

import numpy as np

from ..core import quaternion as qm
from ..errors import FormatError, GeoanimError

DEFAULT_FPS = 30.0
"""Frame rate of a clip whose keys are all at one time; the least rate of CUBICSPLINE
curves on a coarser key grid (sampled at a multiple of the key rate)."""

MAX_FRAMES = 1_000_000
MAX_SAMPLES = 10_000_000          # frames x joints (~165 B/sample while resampling,
                                  # so a few-kB file with far-apart keys stays under ~2 GB)
MAX_GRID_DIVISOR = 100            # key grid step may be the smallest key gap / 1..100
MAX_KEY_RATE = 1000.0             # a finer key grid is not taken as the frame rate
RESAMPLE_RATES = (24.0, 25.0, 30.0, 48.0, 50.0, 60.0, 120.0, 240.0)
"""Frame rates tried, coarsest first, for keys that are not on one grid (or whose only
grid is finer than one of these); the last is the cap."""
RESAMPLE_MAX_ROT_DEG = 0.01       # resampling error bound: rotation angle, degrees
RESAMPLE_MAX_REL = 1e-5           # ... translation / skeleton height, and scale (absolute)


def evaluate_sampler(times, t, vals, a, b, interp, rotation: bool, snap: float = 0.0) -> np.ndarray:
    """Sampler value at ``times`` (clamped outside the keys).

    Query times within ``snap`` seconds of a key are moved onto the key, so that
    frames on the key grid reproduce the key values exactly (float32 key times
    are a few ulps off ``f / fps``).
    """
    K = len(t)
    T = len(times)
    if snap > 0 and K > 1:
        j = np.clip(np.searchsorted(t, times), 1, K - 1)
        j = np.where(np.abs(times - t[j - 1]) <= np.abs(times - t[j]), j - 1, j)
        times = np.where(np.abs(times - t[j]) <= snap, t[j], times)
    if K == 1:
        out = np.repeat(vals[:1], T, axis=0)
        return qm.normalize(out) if rotation else out
    if interp == "STEP":
        i = np.clip(np.searchsorted(t, times, side="right") - 1, 0, K - 1)
        return vals[i]
    i = np.clip(np.searchsorted(t, times, side="right") - 1, 0, K - 2)
    t0, t1 = t[i], t[i + 1]
    dt = t1 - t0
    u = np.where(dt > 0, (times - t0) / np.where(dt > 0, dt, 1.0), 1.0)
    u = np.clip(u, 0.0, 1.0)
    if interp == "LINEAR":
        if rotation:
            return qm.slerp(vals[i], vals[i + 1], u)
        return vals[i] + u[:, None] * (vals[i + 1] - vals[i])
    # CUBICSPLINE (glTF 2.0 spec, Appendix C): tangents scaled by the key interval
    u2, u3 = u * u, u * u * u
    h00 = 2 * u3 - 3 * u2 + 1
    h10 = u3 - 2 * u2 + u
    h01 = -2 * u3 + 3 * u2
    h11 = u3 - u2
    d = dt[:, None]
    out = (h00[:, None] * vals[i] + (h10[:, None] * d) * b[i]
           + h01[:, None] * vals[i + 1] + (h11[:, None] * d) * a[i + 1])
    if rotation:
        nr = np.linalg.norm(out, axis=1, keepdims=True)
        if np.any(nr < 1e-12):
            raise FormatError("CUBICSPLINE rotation passes through a zero quaternion")
        out = out / nr
    return out


def _check_fps(fps):
    try:
        fps = float(fps)
    except (TypeError, ValueError):
        raise GeoanimError(f"frame rate {fps!r} is not a number") from None
    if not (math.isfinite(fps) and fps > 0):
        raise GeoanimError(f"frame rate {fps!r} is not a positive number")
    return fps


def _key_grid(all_times: list):
    """(t0, t1, rate, n, m) for the union of the channels' key times: the coarsest grid
    ``t0 + k h`` holding every key (tolerance ``1e-3 h + 1e-6`` s), with
    ``h = (smallest key gap) / m``, ``m`` in 1..:data:`MAX_GRID_DIVISOR`, ``n = (t1 - t0) / h``
    steps; ``rate = 1 / h`` (snapped to an integer within 1e-4).  ``rate`` is None when
    there is no such grid at or below :data:`MAX_KEY_RATE` (or fewer than two key times)."""
    tt = np.concatenate(all_times)
    t0, t1 = float(tt.min()), float(tt.max())
    span = t1 - t0
    if span <= 1e-9:
        return t0, t1, None, 0, 0
    u = np.unique(tt)
    u = u[np.concatenate([[True], np.diff(u) > 1e-6])]
    if len(u) < 2:
        return t0, t1, None, 0, 0
    gap = float(np.min(np.diff(u)))
    for m in range(1, MAX_GRID_DIVISOR + 1):
        n = int(round(span * m / gap))
        if n <= 0 or n > MAX_FRAMES or n / span > MAX_KEY_RATE:
            break
        h = span / n
        tol = 1e-3 * h + 1e-6
        k = (u - t0) / h
        if np.max(np.abs(k - np.round(k))) * h <= tol:
            rate = n / span
            snapped = round(rate)
            if snapped > 0 and abs(rate - snapped) <= 1e-4 * rate:
                k = (u - t0) * snapped
                if np.max(np.abs(k - np.round(k))) / snapped <= tol:
                    rate = float(snapped)
            return t0, t1, rate, n, m
    return t0, t1, None, 0, 0


def _resampling_error(sampled, t0: float, rate: float, frames: int, height: float,
                      stop: bool = False):
    """(max rotation error in degrees, max translation error / ``height`` or scale
    error) of resampling the channels on the grid ``t0 + f / rate``, ``f < frames``:
    each sampler is evaluated at the grid times with its own interpolation, the grid
    values are interpolated back (slerp / lerp, as the written LINEAR samplers do) at
    the sampler's key times (and, for CUBICSPLINE, the midpoints between keys) and
    compared with the sampler there.  ``stop``: return as soon as a bound is exceeded."""
    times = t0 + np.arange(frames) / rate
    snap = 1e-3 / rate + 1e-7
    rot_err = rel_err = 0.0
    seen = set()
    for _, p, smp in sampled:
        if id(smp) in seen:
            continue
        seen.add(id(smp))
        t, vals, a, b, interp = smp
        rotation = p == "rotation"
        grid = evaluate_sampler(times, t, vals, a, b, interp, rotation, snap=snap)
        probe = t
        if interp == "CUBICSPLINE" and len(t) > 1:
            probe = np.sort(np.concatenate([t, 0.5 * (t[1:] + t[:-1])]))
        ref = evaluate_sampler(probe, t, vals, a, b, interp, rotation)
        u = (probe - t0) * rate
        u = np.where(np.abs(u - np.round(u)) <= 1e-6, np.round(u), u)
        if frames == 1:
            back = grid[np.zeros(len(probe), dtype=np.int64)]
        else:
            i = np.clip(np.floor(u).astype(np.int64), 0, frames - 2)
            w = np.clip(u - i, 0.0, 1.0)
            if rotation:
                back = qm.slerp(grid[i], grid[i + 1], w)
            else:
                back = grid[i] + w[:, None] * (grid[i + 1] - grid[i])
        if rotation:
            rot_err = max(rot_err, float(np.degrees(np.max(qm.angle(ref, back)))))
        elif p == "translation":
            rel_err = max(rel_err, float(np.max(np.linalg.norm(ref - back, axis=1))) / height)
        else:
            rel_err = max(rel_err, float(np.max(np.abs(ref - back))))
        if stop and (rot_err > RESAMPLE_MAX_ROT_DEG or rel_err > RESAMPLE_MAX_REL):
            break
    return rot_err, rel_err


def _resampled_frames(span: float, rate: float) -> int:
    """Frames of a grid from 0 covering ``span``: a last key within 1e-3 frame of a frame
    (float32 times) ends there, as :func:`evaluate_sampler` snaps it."""
    return int(math.ceil(span * rate - 1e-3)) + 1 if span > 1e-9 else 1


def choose_grid(sampled, fps, height: float):
    """(t0, rate, frames, keys on one grid, info) of the clip's frame grid.

    The clip starts at the earliest key ``t0`` (frame 0; negative times allowed).
    1. ``fps`` given: that rate.
    2. Every key on one grid whose step is the smallest key gap (``m = 1`` in
       :func:`_key_grid`): the key rate; with a CUBICSPLINE sampler (not linear between
       keys) the smallest integer multiple of it that is at least :data:`DEFAULT_FPS`.
       STEP samplers change only at keys, so they are exact on the key grid.
    3. Otherwise the coarsest of :data:`RESAMPLE_RATES` (below the keys' own finer
       grid, when they have one) whose resampling error (:func:`_resampling_error`)
       is within :data:`RESAMPLE_MAX_ROT_DEG` and :data:`RESAMPLE_MAX_REL`; if none is,
       the keys' own grid when they have one at or below the last rate (error 0),
       else the last rate (the cap), whatever its error.

    ``info`` (``clip.extra["gltf_time_grid"]``): ``mode`` ``"keys"`` / ``"resampled"`` /
    ``"fps"`` / ``"single"``, ``fps``, ``key_grid_fps`` (the keys' grid or None),
    ``max_rot_deg`` and ``max_rel`` (resampling error), ``bound_rot_deg``, ``bound_rel``.
    """
    t0, t1, key_rate, n, m = _key_grid([s[2][0] for s in sampled])
    span = t1 - t0
    dense = any(s[2][4] == "CUBICSPLINE" for s in sampled)
    h = height if height > 0 else 1.0
    info = {"key_grid_fps": key_rate, "bound_rot_deg": RESAMPLE_MAX_ROT_DEG,
            "bound_rel": RESAMPLE_MAX_REL}

    def on_key_grid():
        mult = max(1, int(math.ceil(DEFAULT_FPS / key_rate - 1e-9))) if dense else 1
        info.update(mode="keys", fps=key_rate * mult, max_rot_deg=0.0, max_rel=0.0)
        return t0, key_rate * mult, n * mult + 1, True, info

    if fps is not None:
        fps = _check_fps(fps)
        F = _resampled_frames(span, fps)
        if F <= MAX_FRAMES and F * len(sampled) <= MAX_SAMPLES:
            e_rot, e_rel = _resampling_error(sampled, t0, fps, F, h)
        else:
            e_rot = e_rel = None
        info.update(mode="fps", fps=fps, max_rot_deg=e_rot, max_rel=e_rel)
        return t0, fps, F, key_rate is not None, info
    if span <= 1e-9:
        info.update(mode="single", fps=DEFAULT_FPS, max_rot_deg=0.0, max_rel=0.0)
        return t0, DEFAULT_FPS, 1, False, info
    if key_rate is not None and m == 1:
        return on_key_grid()
    cands = [r for r in RESAMPLE_RATES if key_rate is None or r < key_rate * (1 - 1e-9)]
    last = None
    for r in cands:
        F = _resampled_frames(span, r)
        if F > MAX_FRAMES or F * len(sampled) > MAX_SAMPLES:   # too long: the caller refuses
            info.update(mode="resampled", fps=r, max_rot_deg=None, max_rel=None)
            return t0, r, F, key_rate is not None, info
        e_rot, e_rel = _resampling_error(sampled, t0, r, F, h, stop=True)
        last = (r, F)
        if e_rot <= RESAMPLE_MAX_ROT_DEG and e_rel <= RESAMPLE_MAX_REL:
            info.update(mode="resampled", fps=r, max_rot_deg=e_rot, max_rel=e_rel)
            return t0, r, F, key_rate is not None, info
    if key_rate is not None and key_rate <= RESAMPLE_RATES[-1] * (1 + 1e-9):
        return on_key_grid()
    r = RESAMPLE_RATES[-1]
    if last is None or last[0] != r:
        last = (r, _resampled_frames(span, r))
        if last[1] > MAX_FRAMES or last[1] * len(sampled) > MAX_SAMPLES:
            info.update(mode="resampled", fps=r, max_rot_deg=None, max_rel=None)
            return t0, r, last[1], key_rate is not None, info
    e_rot, e_rel = _resampling_error(sampled, t0, r, last[1], h)
    info.update(mode="resampled", fps=r, max_rot_deg=e_rot, max_rel=e_rel)
    return t0, r, last[1], key_rate is not None, info
