"""Encode a clip into a ``.geoanim`` container and decode it at any frame rate.

* :func:`encode_clip` selects uniform keyframes, quantizes them, fits a metric
  per bone on the *quantized* keys (:mod:`geoanim.fit`), packs the container
  (:mod:`geoanim.container`) and reports the errors of the decoded result.
* :func:`decode_bytes` samples every bone's keyframe-to-keyframe geodesic of
  its stored metric at ``k / fps`` (any ``fps > 0``) and returns a Clip
  carrying the skeleton and writer hints of the source.
* :func:`container_info` summarises a container (``geoanim info --json``).

See ``docs/codec.md`` (behaviour, errors, speed) and ``docs/format.md`` (bytes).
"""

from __future__ import annotations

import copy
import math
import time

import numpy as np

from . import container as ct
from . import interpolation as ip
from . import quaternion as qm
from .clip import Clip
from .errors import GeoanimError
from .fit import constant_tracks, fit_metrics, sample_rotations, sample_vectors

__all__ = ["encode_clip", "decode_bytes", "decode_contents", "container_info", "clip_errors",
           "fill_masked_keys", "DEFAULT_BITS", "DEFAULT_MAX_SAMPLES"]

DEFAULT_BITS = 16
DEFAULT_MAX_SAMPLES = 10 ** 7
"""Default decode bound on output frames x joints (``--force`` lifts it): decoding
costs ~180 B per sample to GLB and ~300 B to BVH, so the bound keeps a tiny container
from asking for more than ~2-3 GB."""
_SIDES = ("left", "right")


def _parse_side(s) -> int:
    if isinstance(s, str):
        t = s.strip().lower()
        if t in ("left", "l", "0"):
            return 0
        if t in ("right", "r", "1"):
            return 1
        raise GeoanimError(f"metric side {s!r} is not 'left' or 'right'")
    if s in (0, 1):
        return int(s)
    raise GeoanimError(f"metric side {s!r} is not 'left' or 'right'")


def _check_metric(metric):
    try:
        b, g, s = metric
        b, g = float(b), float(g)
    except (TypeError, ValueError):
        raise GeoanimError("metric must be BETA,GAMMA,SIDE (e.g. 2,0.5,left)") from None
    lo, hi = ct.METRIC_RANGE
    if not (math.isfinite(b) and math.isfinite(g) and lo <= b <= hi and lo <= g <= hi):
        raise GeoanimError(f"metric BETA and GAMMA must be between {lo:g} and {hi:g}")
    return b, g, _parse_side(s)


# ---------------------------------------------------------------------------
# errors
# ---------------------------------------------------------------------------

ERROR_CHUNK = 4096
"""Frames per piece of :func:`clip_errors` (memory does not grow with the clip)."""


def _errors_chunked(src: Clip, frames, decoded) -> dict:
    """Errors of decoded frames against ``src`` over ``frames``, ERROR_CHUNK frames at a time.

    ``decoded(i0, i1)`` returns ``(rot (m, J, 4), tr (m, J, 3), sc (m, J, 3) or None)``, the
    decoded values at ``frames[i0:i1]``.  Sums are accumulated chunk by chunk in a fixed
    order, so the figures depend only on the values (not on how they were computed)."""
    frames = np.asarray(frames, dtype=np.int64)
    n = len(frames)
    if n == 0:
        return {"q_rot_deg": 0.0, "q_rot_deg_max": 0.0, "q_loc": 0.0, "q_loc_max": 0.0,
                "q_loc_rel": 0.0}
    from .kinematics import forward
    sk = src.skeleton
    sa = sd = 0.0
    ma = md = -np.inf
    count = 0
    for i0 in range(0, n, ERROR_CHUNK):
        i1 = min(n, i0 + ERROR_CHUNK)
        fr = frames[i0:i1]
        rot, tr, sc = decoded(i0, i1)
        ang = np.degrees(qm.angle(rot, src.rotations[fr]))
        ps, _, _ = forward(sk.parents, src.rotations[fr], src.translations[fr],
                           None if src.scales is None else src.scales[fr])
        pd, _, _ = forward(sk.parents, rot, tr, sc)
        d = np.linalg.norm(pd - ps, axis=-1)
        sa += float(np.sum(ang))
        sd += float(np.sum(d))
        ma = max(ma, float(ang.max()))
        md = max(md, float(d.max()))
        count += ang.size
    h = sk.height()
    return {"q_rot_deg": sa / count, "q_rot_deg_max": ma, "q_loc": sd / count, "q_loc_max": md,
            "q_loc_rel": sd / count / h}


def clip_errors(src: Clip, dec: Clip, frames=None) -> dict:
    """Mean errors of ``dec`` against ``src`` (same frame grid) over ``frames``.

    Returns ``q_rot_deg`` (mean local geodesic angle over frames and joints,
    degrees), ``q_rot_deg_max``, ``q_loc`` (mean world joint position error,
    file units), ``q_loc_max`` and ``q_loc_rel`` (``q_loc`` / skeleton height).
    With no frames every figure is 0.  Computed :data:`ERROR_CHUNK` frames at a time.
    """
    if frames is None:
        frames = np.arange(src.frames)
    frames = np.asarray(frames, dtype=np.int64)

    def decoded(i0, i1):
        fr = frames[i0:i1]
        return (dec.rotations[fr], dec.translations[fr],
                None if dec.scales is None else dec.scales[fr])
    return _errors_chunked(src, frames, decoded)


def _report_errors(clip: Clip, packed: ct.Contents, samples) -> tuple:
    """``(geodesic, slerp)`` errors at the in-between frames from the fit's samples.

    ``samples`` = ``FitResult.info["samples"]``: the rotations that
    :func:`fit.sample_rotations` gives the decoder at the source rate (same call,
    same arguments), so the figures equal ``clip_errors`` of ``decode_bytes``
    without decoding (twice) again."""
    inb = samples["frames"]
    const = np.asarray(packed.rot_const, dtype=bool)
    c0 = packed.rotations[0, const][None]
    kf = packed.key_frames

    def from_(q):
        def decoded(i0, i1):
            fr = inb[i0:i1].astype(np.float64)
            rot = np.array(q[i0:i1])
            rot[:, const] = c0
            rot = qm.normalize(rot)          # as Clip() does (its sign flips change no figure)
            tr = sample_vectors(kf, packed.translations, fr)
            sc = sample_vectors(kf, packed.scales, fr) if packed.scales is not None else None
            return rot, tr, sc
        return decoded
    return (_errors_chunked(clip, inb, from_(samples["final"])),
            _errors_chunked(clip, inb, from_(samples["slerp"])))


# ---------------------------------------------------------------------------
# encode
# ---------------------------------------------------------------------------

def _contents(clip: Clip, kf, bits, interp, objective) -> ct.Contents:
    J = clip.joints
    rc = constant_tracks(clip.rotations)
    # translations / scales varying less than the relative resolution of a keyed track of
    # tbits bits (docs/format.md, TRAN) of their magnitude (translations: or of the
    # skeleton height) are stored constant (their first value)
    tol = vector_const_tolerance(bits)
    tc = constant_tracks(clip.translations, tol, clip.skeleton.height())
    rot = clip.rotations[kf].copy()
    rot[:, rc] = clip.rotations[0, rc][None]
    tr = clip.translations[kf].copy()
    scales = scale_const = None
    if clip.scales is not None:
        scale_const = constant_tracks(clip.scales, tol)
        scales = clip.scales[kf].copy()
    src = clip.source_format if clip.source_format in ct.SOURCE_CODES else ""
    return ct.Contents(
        fps=float(clip.fps), frames=clip.frames, key_frames=np.asarray(kf, dtype=np.int64),
        skeleton=clip.skeleton, animated_rotation=clip.animated_rotation,
        animated_translation=clip.animated_translation, animated_scale=clip.animated_scale,
        beta=np.ones(J), gamma=np.ones(J), side=np.zeros(J, dtype=np.int8),
        rotations=rot, rot_const=rc, translations=tr, trans_const=tc, scales=scales,
        scale_const=scale_const, bits=int(bits), interp=interp, objective=objective,
        name=clip.name or "", source_format=src, extra=writer_extra(clip))


def vector_const_tolerance(bits) -> float:
    """Relative tolerance under which a translation / scale track is stored constant:
    ``1 / (2 (2^tbits - 1))`` (``tbits`` = 16, or 32 with ``bits = 32``), the worst-case
    error of a keyed track relative to its range: 7.6e-6 at 16 bits, 1.2e-10 at 32."""
    tbits = 32 if int(bits) == 32 else 16
    return 1.0 / (2.0 * (2.0 ** tbits - 1.0))


SOURCE_SAMPLE_KEYS = ("bvh_euler_deg", "gltf_channels", "gltf_time_grid")
"""``Clip.extra`` entries describing the source's own samples (not stored: they do
not apply to a decoded clip, and storing them would defeat the compression)."""


def writer_extra(clip: Clip) -> dict:
    """The part of ``clip.extra`` the container keeps: writer hints such as
    ``bvh_rotation_orders``, ``gltf_time_offset``, ``gltf_animation_index``,
    ``gltf_skin``; without :data:`SOURCE_SAMPLE_KEYS` and without per-frame
    arrays (first axis of length ``clip.frames`` > 1)."""
    out = {}
    for k, v in (clip.extra or {}).items():
        if k in SOURCE_SAMPLE_KEYS or k == "geoanim":
            continue
        if isinstance(v, np.ndarray) and v.ndim >= 1 and clip.frames > 1 and v.shape[0] == clip.frames:
            continue
        out[str(k)] = v
    return out


TRANSLATION_RATE_QUANTUM = 2.0 ** -12
"""Step of the smooth mode's stored translation slope offsets (TRAT) at the mean key
spacing :data:`RATE_SPACING_REFERENCE`, relative to :func:`translation_scale` (rounding
moves an in-between by at most ~0.26 step); it grows with the spacing, see
:func:`rate_quanta`."""

RATE_SPACING_REFERENCE = 4.0
"""Mean key spacing (frames) at which the stored rate steps are ``container.RATE_QUANTUM``
and :data:`TRANSLATION_RATE_QUANTUM`."""


def rate_quanta(kf, clip: Clip, key_t: np.ndarray, keyed: np.ndarray) -> tuple:
    """``(rotation step (rad), translation step (file units))`` of the smooth mode's stored
    rate offsets (VRAT, TRAT) for key frames ``kf``: both proportional to the mean key
    spacing ``s = (kf[-1] - kf[0]) / (K - 1)``, ``RATE_QUANTUM · s / 4`` and
    ``TRANSLATION_RATE_QUANTUM · translation_scale · s / 4`` (clamped to what readers
    accept).  The interpolation error grows with the spacing, so a coarser step costs
    little accuracy there and saves bytes: measured with ``benchmarks/rate_smooth.py``
    against the fixed steps (``--fixed-rate-steps``), the equal-bytes error ratios drop by
    8–17 % (geometric means) at spacing 8 and 12 and are unchanged at 4; clips whose error is
    small lose (``docs/smooth.md``, "Step of the stored rates")."""
    kf = np.asarray(kf, dtype=np.float64)
    s = (kf[-1] - kf[0]) / (len(kf) - 1) if len(kf) > 1 else RATE_SPACING_REFERENCE
    f = max(float(s), 1.0) / RATE_SPACING_REFERENCE
    return (min(ct.RATE_QUANTUM * f, 1.0),
            min(TRANSLATION_RATE_QUANTUM * f * translation_scale(clip, key_t, keyed),
                ct.TRAT_QUANTUM_MAX))


def translation_scale(clip: Clip, kt: np.ndarray, keyed: np.ndarray) -> float:
    """Length that sets the translation-offset step: the skeleton height, or the largest
    range of a keyed translation track when that is larger (1 when both are 0)."""
    h = float(clip.skeleton.height()) if clip.joints else 0.0
    r = float(np.max(np.ptp(kt[:, keyed], axis=0))) if np.any(keyed) else 0.0
    s = max(h, r)
    return s if math.isfinite(s) and s > 0 else 1.0


def _smooth_translations(clip: Clip, kf, dec: ct.Contents, c: ct.Contents, inb) -> np.ndarray:
    """Issue 10: fit, quantize and store (``c.trate``) the translation slope offsets of the
    smooth mode; returns the decoded translations at the in-between frames ``inb``."""
    from .smooth import fitted_vectors
    x = inb.astype(np.float64)
    kfx = np.asarray(kf, dtype=np.float64)
    th = sample_vectors(kf, dec.translations, x)
    keyed = ~np.asarray(c.trans_const, dtype=bool)
    if not np.any(keyed) or len(kf) < 2 or len(inb) == 0:
        return th
    c.trate_quantum = rate_quanta(kf, clip, dec.translations, keyed)[1]
    jj = np.nonzero(keyed)[0]
    codes = np.zeros((len(kf), clip.joints, 3), dtype=np.int64)
    th[:, jj], codes[:, jj] = fitted_vectors(kfx, dec.translations[:, jj], x,
                                             clip.translations[inb][:, jj], quantum=c.trate_quantum)
    c.trate = codes
    return th


def encode_clip(clip: Clip, *, step=None, rate=None, objective="hybrid", bits=DEFAULT_BITS,
                interp=None, progress=None, max_error=None, error_metric="vv", shell=None):
    """Encode ``clip`` into ``.geoanim`` bytes.

    Parameters
    ----------
    clip : the source :class:`~geoanim.clip.Clip`.
    step, rate : keyframe selection (every ``step``-th frame, or the fraction
        ``rate`` in (0, 1] of the frames; the last frame is always a key).
        Default: step :data:`geoanim.interpolation.DEFAULT_STEP` (4).
    objective : fit objective, ``rot``, ``pos`` or ``hybrid`` (default).
    bits : rotation bits per stored smallest-three component, 8..16 or 32.
    interp : interpolation mode: ``smooth`` (default; C¹, fitted key rates, ``docs/smooth.md``)
        or ``geodesic`` (piecewise geodesic; the default with ``max_error``, which needs it).
    progress : optional ``callable(done, total)``.
    max_error, error_metric, shell : issue 9, error-bounded encoding: with
        ``max_error`` (not with ``step``/``rate``) the keys are chosen by
        :func:`geoanim.keyselect.encode_bounded` so that the decoded clip's
        ``error_metric`` error (``vv`` default, ``rot``, ``pos``) stays
        ``<= max_error`` on every frame; the report gains ``max_error``.

    Returns
    -------
    data : bytes of the container.
    report : JSON-ready dict: ``bones``, ``frames``, ``keyframes``, ``bytes``,
        ``raw_bytes`` (frames x joints x 40), ``fps``, ``seconds``,
        ``objective``, ``bits``, ``step``, ``rate``, ``interp``,
        ``compression``, ``geodesic`` (the stored metrics and mode) and
        ``slerp`` (plain SLERP of the same keys), each ``q_rot_deg``,
        ``q_rot_deg_max``, ``q_loc``, ``q_loc_max``, ``q_loc_rel``, measured on
        the decoded container at the source's in-between frames (for a mode
        other than ``geodesic`` also ``<mode>_bi_invariant``: that mode with
        ``beta = gamma = 1``),
        ``translation_error_max`` / ``scale_error_max`` (decoded key values vs
        source, file units), ``fit`` (objective means) and ``metrics`` (list
        of ``{name, beta, gamma, side}``).
    """
    t0 = time.perf_counter()
    if objective not in ("rot", "pos", "hybrid"):
        raise GeoanimError(f"unknown objective {objective!r} (use rot, pos or hybrid)")
    try:
        bits = int(bits)
    except (TypeError, ValueError):
        raise GeoanimError(f"--bits must be an integer, got {bits!r}") from None
    if bits not in ct.ROT_BITS:
        raise GeoanimError(f"--bits must be 8 to 16 or 32, got {bits}")
    if interp is None:
        interp = "geodesic" if max_error is not None else "smooth"
    if interp not in ct.INTERP_CODES or interp not in ip.GEODESIC_MODES:
        raise GeoanimError(f"unknown interpolation mode {interp!r}")
    if clip.joints < 1:
        raise GeoanimError("the clip has no joints")
    if clip.frames < 1:
        raise GeoanimError(f"frame count {clip.frames} must be a positive integer")
    if max_error is not None:     # issue 9: error-bounded key selection (geoanim.keyselect)
        if step is not None or rate is not None:
            raise GeoanimError("give --max-error or --step/--rate, not both")
        from .keyselect import encode_bounded
        return encode_bounded(clip, max_error, metric=error_metric, shell=shell, objective=objective,
                              bits=bits, interp=interp, progress=progress)
    kf = ip.keyframe_indices(clip.frames, step=step, rate=rate)
    c = _contents(clip, kf, bits, interp, objective)
    dec = ct.roundtrip(c)          # exactly the keys every decoder reconstructs
    fit = fit_metrics(clip, kf, dec.rotations, dec.translations, dec.scales, rot_const=c.rot_const,
                      objective=objective, interp=interp, progress=progress,
                      keep_samples=(interp == "geodesic"))
    samples = fit.info.pop("samples", None)
    c.beta, c.gamma, c.side = fit.beta, fit.gamma, fit.side.astype(np.int8)
    inb = np.setdiff1d(np.arange(clip.frames), kf)
    if interp == "smooth":       # issue 10: fitted key rates (geoanim.smooth)
        from .smooth import fit_clip_scale
        c.vrate_quantum = rate_quanta(kf, clip, dec.translations, ~np.asarray(c.trans_const))[0]
        t_hat = _smooth_translations(clip, kf, dec, c, inb)
        sc = fit_clip_scale(clip, kf, dec.rotations, c.beta, c.gamma, c.side, objective=objective,
                            key_t=dec.translations, key_s=dec.scales, rot_const=c.rot_const,
                            quantum=c.vrate_quantum, t_hat=t_hat)
        c.beta, c.gamma, c.side, c.vscale = sc["beta"], sc["gamma"], sc["side"].astype(np.int8), sc["scale"]
        c.vrule = sc["rule"]
        c.vrate = sc["rate_codes"] if np.any(sc["rule"] == 2) else None
        fit.beta, fit.gamma, fit.side = c.beta, c.gamma, c.side
        ref_codes = sc.get("reference_rate_codes")
        del t_hat, sc                  # memory: the report's decodes come next
    data = ct.pack(c)
    # measure on the container itself: its decoded in-betweens at the source rate
    packed = ct.unpack(data)
    if samples is not None and np.array_equal(samples["frames"], inb) \
            and all(np.array_equal(u, v) for u, v in zip(samples["metric"],
                                                         (packed.beta, packed.gamma, packed.side))) \
            and np.array_equal(packed.rotations[:, ~c.rot_const], dec.rotations[:, ~c.rot_const]):
        # the fit's validation already made the decoder's sample_rotations calls
        eg, es = _report_errors(clip, packed, samples)
    else:
        got = decode_contents(packed, max_samples=1 << 62)
        eg = clip_errors(clip, got, inb)
        del got
        sl = decode_contents(packed, metric=(1.0, 1.0, 0), interp="geodesic", max_samples=1 << 62)
        es = clip_errors(clip, sl, inb)
        del sl
    del samples
    extra_rows = {}
    if interp != "geodesic":
        # the mode's own beta = gamma = 1 case: (1, 1, left) with its fitted rates, as the choice
        # was guaranteed not to lose to (without fitted rates: the plain curve)
        ref = copy.copy(packed)
        J_ = clip.joints
        ref.beta, ref.gamma, ref.side = np.ones(J_), np.ones(J_), np.zeros(J_, dtype=np.int8)
        ref.vscale = None
        codes = ref_codes if interp == "smooth" else None
        ref.vrule = None if codes is None else np.full(J_, 2, dtype=np.int64)
        ref.vrate = codes
        bi = decode_contents(ref, max_samples=1 << 62)
        extra_rows[f"{interp}_bi_invariant"] = clip_errors(clip, bi, inb)
    # over every track (near-constant ones stored constant included), at the keys
    terr = float(np.max(np.abs(dec.translations - clip.translations[kf])))
    serr = 0.0
    if clip.scales is not None:
        serr = float(np.max(np.abs(dec.scales - clip.scales[kf])))
    J = clip.joints
    names = clip.skeleton.names
    report = {
        "bones": J, "frames": clip.frames, "keyframes": int(len(kf)), "bytes": len(data),
        "raw_bytes": clip.frames * J * 40, "fps": float(clip.fps),
        "duration_s": float(clip.duration), "objective": objective, "bits": bits,
        "step": None if step is None and rate is not None else
        (int(step) if step is not None else ip.DEFAULT_STEP),
        "rate": None if rate is None else float(rate), "interp": interp,
        "compression": c.stored_compression,
        "geodesic": eg, "slerp": es, **extra_rows,
        "translation_error_max": terr, "scale_error_max": serr,
        "rotation_error_bound_deg": math.degrees(ct.rotation_error_bound(bits)),
        "fit": {"score": float(np.mean(fit.score)), "score_slerp": float(np.mean(fit.score_slerp)),
                "bones_fitted": int(np.sum((fit.beta != 1.0) | (fit.gamma != 1.0))),
                "bones_searched": int(np.sum(fit.searched)), "evaluations": int(fit.evaluations)},
        "metrics": [{"name": names[j], "beta": float(fit.beta[j]), "gamma": float(fit.gamma[j]),
                     "side": _SIDES[int(fit.side[j])]} for j in range(J)],
    }
    report["seconds"] = time.perf_counter() - t0
    return data, report


# ---------------------------------------------------------------------------
# decode
# ---------------------------------------------------------------------------

def _output_positions(frames: int, src_fps: float, fps: float) -> np.ndarray:
    """Output sample positions in source frames: ``k * src_fps / fps`` for every
    ``k`` with ``k / fps <= (frames - 1) / src_fps`` (1e-9 frame tolerance)."""
    r = src_fps / fps
    n = int(math.floor((frames - 1) / r + 1e-9)) + 1
    x = np.arange(n, dtype=np.float64) * r
    return np.minimum(x, frames - 1)


def fill_masked_keys(c: ct.Contents, beta=None, gamma=None, side=None) -> np.ndarray:
    """(K, J, 4) key rotations with the entries a per-bone key mask drops filled in (issue 9).

    ``c.key_mask`` (K, J) bool or None (then ``c.rotations`` is returned as is).  Each joint
    with dropped keys is interpolated between its own kept keys, by its piecewise geodesic
    (``beta``, ``gamma``, ``side``: (J,) metrics, default the stored ones; the decoder's
    :func:`geoanim.fit.sample_rotations` path), at the dropped key times.  Decoding the full
    grid afterwards follows sub-arcs of the same geodesics: the same curve as interpolating
    each joint between its own keys (docs/format.md, KMSK)."""
    m = getattr(c, "key_mask", None)
    if m is None:
        return c.rotations
    m = np.asarray(m, dtype=bool)
    beta = c.beta if beta is None else beta
    gamma = c.gamma if gamma is None else gamma
    side = c.side if side is None else side
    rot = np.array(c.rotations, dtype=np.float64)
    kf = np.asarray(c.key_frames)
    keyed = ~np.asarray(c.rot_const, dtype=bool)
    for j in np.nonzero(keyed & ~m.all(axis=0))[0]:          # per joint: its own key times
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
    krot = fill_masked_keys(c, beta, gamma, side)   # issue 9: per-bone key mask (else c.rotations)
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
            if (interp or c.interp) == "smooth" and (vs is not None or vr is not None) and metric is None:  # issue 10
                from .smooth import smooth_interpolate
                vs = np.ones(c.joints) if vs is None else np.asarray(vs)
                vr = np.zeros(c.joints, dtype=np.int64) if vr is None else np.asarray(vr)
                vt = getattr(c, "vrate", None)
                ro = None
                if vt is not None:        # rule 2: the stored rate offsets (VRAT)
                    from .smooth import dequantize_rate_offsets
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
    if trt is not None and (interp or c.interp) == "smooth" and len(kf) > 1:   # issue 10 (TRAT)
        from .smooth import smooth_vectors, dequantize_rate_offsets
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
    c = ct.unpack(data, path)
    try:
        return decode_contents(c, fps=fps, metric=metric, max_samples=max_samples, force=force)
    except GeoanimError as e:
        raise e.with_path(path) if path else e


def container_info(data: bytes, path=None) -> dict:
    """Summary of a container, JSON-ready (``geoanim info X.geoanim --json``)."""
    c = ct.unpack(data, path)
    J = c.joints
    K = c.keyframes
    km = c.key_mask if c.key_mask is not None else np.ones((K, J), dtype=bool)   # issue 9
    rules = np.zeros(J, dtype=np.int64) if c.vrule is None else np.asarray(c.vrule)
    from .smooth import KEY_RULES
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
        "key_times": "per-bone" if c.key_mask is not None else "per-clip",        # issue 9
        "bones": [{"name": c.skeleton.names[j], "beta": float(c.beta[j]),
                   "gamma": float(c.gamma[j]), "side": _SIDES[int(c.side[j])],
                   "keyframes": 1 if c.rot_const[j] else int(km[:, j].sum())} for j in range(J)],
        **extra,
    }
