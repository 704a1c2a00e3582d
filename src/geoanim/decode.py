"""The decoder: ``.geoanim`` bytes -> :class:`~geoanim.clip.Clip`.

Reads the container (:mod:`geoanim.format`), rebuilds the keys and samples the stored curves
(:mod:`geoanim.curves`) at the output frames.  Imports only ``core``, ``curves`` and
``format``: nothing of the encoder."""

from __future__ import annotations

import math

import numpy as np

from .clip import Clip
from .curves.keys import SIDES, parse_side
from .curves.sampling import CHUNK_SAMPLES, sample_own_keys, sample_rotations, sample_vectors
from .curves.smooth import KEY_RULES, dequantize_rate_offsets, smooth_interpolate
from .curves.smooth_vectors import smooth_vectors
from .errors import GeoanimError
from .format import container as ct
from .format import v3
from .sampler import Animation

__all__ = ["decode_bytes", "decode_contents", "container_info", "fill_masked_keys", "DEFAULT_MAX_SAMPLES"]


DEFAULT_MAX_SAMPLES = 10 ** 7
"""Default decode bound on output frames x joints (``--force`` lifts it): decoding
costs ~180 B per sample to GLB and ~300 B to BVH, so the bound keeps a tiny container
from asking for more than ~2-3 GB."""


def _check_metric(metric):
    try:
        b, g, s = metric
        b, g = float(b), float(g)
    except (TypeError, ValueError):
        raise GeoanimError("metric must be BETA,GAMMA,SIDE (e.g. 2,0.5,left)") from None
    lo, hi = ct.METRIC_RANGE
    if not (math.isfinite(b) and math.isfinite(g) and lo <= b <= hi and lo <= g <= hi):
        raise GeoanimError(f"metric BETA and GAMMA must be between {lo:g} and {hi:g}")
    return b, g, parse_side(s)


def _output_positions(frames: int, src_fps: float, fps: float) -> np.ndarray:
    """Output sample positions in source frames: ``k * src_fps / fps`` for every
    ``k`` with ``k / fps <= (frames - 1) / src_fps`` (1e-9 frame tolerance)."""
    r = src_fps / fps
    n = int(math.floor((frames - 1) / r + 1e-9)) + 1
    x = np.arange(n, dtype=np.float64) * r
    return np.minimum(x, frames - 1)


def fill_masked_keys(c: ct.Contents, beta=None, gamma=None, side=None, *, in_place=False) -> np.ndarray:
    """(K, J, 4) key rotations with the entries a per-bone key mask drops filled in.

    ``c.key_mask`` (K, J) bool or None (then ``c.rotations`` is returned as is).  Each joint
    with dropped keys is interpolated between its own kept keys, by its piecewise geodesic
    (``beta``, ``gamma``, ``side``: (J,) metrics, default the stored ones; the decoder's
    :func:`geoanim.fit.sample_rotations` path), at the dropped key times.  Decoding the full
    grid afterwards follows sub-arcs of the same geodesics: the same curve as interpolating
    each joint between its own keys (docs/format.md, KMSK).  ``in_place``: fill
    ``c.rotations`` itself (returned; memory) instead of a copy."""
    m = getattr(c, "key_mask", None)
    if m is None:
        return c.rotations
    m = np.asarray(m, dtype=bool)
    beta = c.beta if beta is None else beta
    gamma = c.gamma if gamma is None else gamma
    side = c.side if side is None else side
    rot = c.rotations if in_place and c.rotations.dtype == np.float64 else np.array(c.rotations, dtype=np.float64)
    kf = np.asarray(c.key_frames)
    keyed = ~np.asarray(c.rot_const, dtype=bool)
    fill = keyed & ~m.all(axis=0)
    n = (~m).sum(axis=0)                          # entries to fill per joint
    # joints keeping their first and last key, in groups of at most CHUNK_SAMPLES entries, a
    # group in one pass (sample_own_keys: the values of the per-joint calls below, bit for bit)
    batch = fill & m[0] & m[-1] & (n <= CHUNK_SAMPLES)
    groups, size = [[]], 0
    for j in np.nonzero(batch)[0]:
        if size + n[j] > CHUNK_SAMPLES:
            groups.append([])
            size = 0
        groups[-1].append(j)
        size += int(n[j])
    b, g, s = np.asarray(beta), np.asarray(gamma), np.asarray(side)
    for js in groups:
        if js:
            js = np.array(js)
            jd, idd = np.nonzero(~m[:, js].T)
            rot[idd, js[jd]] = sample_own_keys(kf, rot[:, js], m[:, js], b[js], g[js], s[js])
    for j in np.nonzero(fill & ~batch)[0]:       # per joint: its own key times
        kk = m[:, j]
        rot[~kk, j] = sample_rotations("geodesic", kf[kk], rot[kk, j:j + 1],
                                       kf[~kk].astype(np.float64), beta[j:j + 1],
                                       gamma[j:j + 1], side[j:j + 1])[:, 0]
    return rot


def decode_contents(c: ct.Contents, *, fps=None, metric=None, max_samples=DEFAULT_MAX_SAMPLES, force=False,
                    path=None, interp=None) -> Clip:
    """Decode unpacked :class:`~geoanim.container.Contents` (see :func:`decode_bytes`).

    ``interp`` overrides the stored interpolation mode (for comparisons: with
    ``metric=(1, 1, 0)`` and ``interp="geodesic"`` the result is plain SLERP)."""
    if fps is None:
        fps = c.fps
    try:
        fps = float(fps)
    except (TypeError, ValueError):
        raise GeoanimError(f"frame rate {fps!r} is not a number", path) from None
    if not (math.isfinite(fps) and fps > 0):
        raise GeoanimError(f"frame rate {fps!r} must be a positive number", path)
    J = c.joints
    n_est = (c.frames - 1) * fps / c.fps + 1
    if not force and n_est * J > max_samples:
        raise GeoanimError(f"decoding at {fps:g} fps gives {int(n_est)} frames x {J} joints,"
                           f" more than {max_samples} samples (use --force)", path)
    x = _output_positions(c.frames, c.fps, fps)
    if metric is not None:
        b, g, s = _check_metric(metric)
        beta, gamma, side = np.full(J, b), np.full(J, g), np.full(J, s, dtype=np.int8)
    else:
        beta, gamma, side = c.beta, c.gamma, c.side
    kf = c.key_frames
    T = len(x)
    rot = np.empty((T, J, 4))
    const = np.asarray(c.rot_const, dtype=bool)
    krot = fill_masked_keys(c, beta, gamma, side)   # per-bone key mask (else c.rotations)
    rot[:, const] = krot[0, const][None]
    keyed = np.nonzero(~const)[0]
    if len(keyed):
        # output samples on a key take the key itself; the others are interpolated
        ki = np.clip(np.searchsorted(kf, x), 0, len(kf) - 1)
        hit = kf[ki] == x
        if np.any(hit):
            rot[np.ix_(np.nonzero(hit)[0], keyed)] = krot[ki[hit]][:, keyed]
        if not np.all(hit):
            miss = np.nonzero(~hit)[0]
            vs = getattr(c, "vscale", None)
            vr = getattr(c, "vrule", None)
            if (interp or c.interp) == "smooth" and (vs is not None or vr is not None) and metric is None:
                vs = np.ones(c.joints) if vs is None else np.asarray(vs)
                vr = np.zeros(c.joints, dtype=np.int64) if vr is None else np.asarray(vr)
                vt = getattr(c, "vrate", None)
                ro = None
                if vt is not None:        # rule 2: the stored rate offsets (VRAT)
                    ro = dequantize_rate_offsets(np.asarray(vt)[:, keyed], c.vrate_quantum)
                with np.errstate(all="ignore"):
                    rot[np.ix_(miss, keyed)] = smooth_interpolate(
                        kf.astype(np.float64), krot[:, keyed], x[miss], beta[keyed],
                        gamma[keyed], side[keyed], scale=vs[keyed], rule=vr[keyed],
                        rate_offsets=ro)
            else:
                rot[np.ix_(miss, keyed)] = sample_rotations(interp or c.interp, kf, krot[:, keyed],
                                                            x[miss], beta[keyed], gamma[keyed], side[keyed])
    if not np.all(np.isfinite(rot)):
        raise GeoanimError("decoding produced non-finite rotations", path)
    tr = sample_vectors(kf, c.translations, x)
    trt = getattr(c, "trate", None)
    if trt is not None and (interp or c.interp) == "smooth" and len(kf) > 1:
        tk = np.nonzero(~np.asarray(c.trans_const, dtype=bool))[0]
        tr[:, tk] = smooth_vectors(kf.astype(np.float64), c.translations[:, tk], x,
                                   dequantize_rate_offsets(np.asarray(trt)[:, tk], c.trate_quantum))
    sc = sample_vectors(kf, c.scales, x) if c.scales is not None else None
    extra = dict(c.extra)
    return Clip(skeleton=c.skeleton, fps=fps, rotations=rot, translations=tr, scales=sc,
                animated_rotation=c.animated_rotation, animated_translation=c.animated_translation,
                animated_scale=c.animated_scale, name=c.name, source_format="geoanim", extra=extra)


def decode_bytes(data: bytes, path=None, *, fps=None, metric=None, max_samples=DEFAULT_MAX_SAMPLES,
                 force=False) -> Clip:
    """Decode a ``.geoanim`` container into a :class:`~geoanim.clip.Clip`.

    Parameters
    ----------
    data : the container bytes.
    path : file name for error messages.
    fps : output frame rate (> 0, any value; default the source rate).  The
        output has frames at ``k / fps`` for every ``k`` with
        ``k / fps <= duration``; at the source rate these are the source frames.
    metric : ``(beta, gamma, side)`` overriding every bone's stored metric
        (side ``"left"``/``"right"`` or 0/1).
    max_samples : refuse when output frames x joints exceeds this, unless ``force``
        (default :data:`DEFAULT_MAX_SAMPLES` = 10^7, about 2-3 GB of peak memory).

    Returns a Clip whose skeleton (names, parents, rest pose, BVH channels,
    End Sites, glTF nodes), animated-track flags, name and ``extra`` are the
    source's; ``source_format`` is ``"geoanim"``.  It passes through every
    keyframe exactly.  Raises :class:`~geoanim.errors.GeoanimError` for a
    malformed container or bad arguments.
    """
    if v3.is_v3(data):
        try:
            return _decode_v3(data, path, fps, metric, max_samples, force)
        except GeoanimError as e:
            raise e.with_path(path) if path and not getattr(e, "path", None) else e
    c = ct.unpack(data, path)
    try:
        return decode_contents(c, fps=fps, metric=metric, max_samples=max_samples, force=force)
    except GeoanimError as e:
        raise e.with_path(path) if path else e


def _decode_v3(data, path, fps, metric, max_samples, force) -> Clip:
    """A version-3 container decoded to frames by :class:`geoanim.sampler.Animation`."""
    a = Animation(v3.unpack(data, path))
    if metric is not None:
        raise GeoanimError("a version-3 container stores its velocities in its own metrics;"
                           " --metric applies to version-1 files")
    out = a.fps if fps is None else _rate(fps)
    n_est = (a.frames - 1) * out / a.fps + 1
    if not force and n_est * len(a.joints) > max_samples:
        raise GeoanimError(f"decoding at {out:g} fps gives {int(n_est)} frames x {len(a.joints)} joints,"
                           f" more than {max_samples} samples (use --force)")
    return a.to_clip(fps=out, positions=_output_positions(a.frames, a.fps, out))


def _rate(fps) -> float:
    try:
        fps = float(fps)
    except (TypeError, ValueError):
        raise GeoanimError(f"frame rate {fps!r} is not a number") from None
    if not (math.isfinite(fps) and fps > 0):
        raise GeoanimError(f"frame rate {fps!r} must be a positive number")
    return fps


def container_info(data: bytes, path=None) -> dict:
    """Summary of a container, JSON-ready (``geoanim info X.geoanim --json``)."""
    if v3.is_v3(data):
        return _info_v3(v3.unpack(data, path), len(data))
    c = ct.unpack(data, path)
    J = c.joints
    K = c.keyframes
    km = c.key_mask if c.key_mask is not None else np.ones((K, J), dtype=bool)
    rules = np.zeros(J, dtype=np.int64) if c.vrule is None else np.asarray(c.vrule)
    keyed = ~np.asarray(c.rot_const, dtype=bool)
    extra = {}
    if c.interp == "smooth":
        extra["key_rates"] = {name: int(np.count_nonzero(keyed & (rules == i)))
                              for i, name in enumerate(KEY_RULES)}
    return {
        "format": "geoanim", "version": f"{c.version[0]}.{c.version[1]}", "bytes": len(data),
        "compression": c.stored_compression, "name": c.name, "source_format": c.source_format,
        "joints": J, "frames": c.frames, "fps": c.fps, "source_fps": c.fps,
        "duration_s": (c.frames - 1) / c.fps, "keyframes": K, "bits": c.bits,
        "interp": c.interp, "objective": c.objective, "scales": c.scales is not None,
        "key_times": "per-bone" if c.key_mask is not None else "per-clip",
        "bones": [{"name": c.skeleton.names[j], "beta": float(c.beta[j]),
                   "gamma": float(c.gamma[j]), "side": SIDES[int(c.side[j])],
                   "keyframes": 1 if c.rot_const[j] else int(km[:, j].sum())} for j in range(J)],
        **extra,
    }


def _info_v3(t: v3.Tracks, size: int) -> dict:
    J = t.joints
    keys = {j: len(t.key_lists[x.key_list]) for j, x in t.rot_tracks.items()}
    bones = []
    for j in range(J):
        b = {"name": t.skeleton.names[j], "beta": float(t.beta[j]), "gamma": float(t.gamma[j]),
             "side": SIDES[int(t.side[j])], "keyframes": keys.get(j, 1)}
        if j in t.rot_tracks:
            r = t.rot_tracks[j]
            wb = np.asarray(r.vbits).reshape(-1, 3)
            b.update(first_key_bits=r.qbits, velocity_bits_max=[int(x) for x in wb.max(axis=0)],
                     velocity_bits_mean=float(wb.sum(axis=1).mean()) if len(wb) else 0.0, velocity_step=r.vstep)
        bones.append(b)
    return {
        "format": "geoanim", "version": "3.0", "bytes": size, "compression": t.stored_compression,
        "name": t.name, "source_format": t.source_format, "joints": J, "frames": t.frames, "fps": t.fps,
        "source_fps": t.fps, "duration_s": (t.frames - 1) / t.fps,
        "keyframes": max([len(k) for k in t.key_lists], default=1), "bits": None, "interp": "geodesic",
        "objective": None, "scales": t.scale_const is not None, "key_times": "per-bone",
        "key_lists": len(t.key_lists), "rotation_tracks": len(t.rot_tracks),
        "translation_tracks": len(t.trans_tracks), "scale_tracks": len(t.scale_tracks),
        "bones": bones,
    }
