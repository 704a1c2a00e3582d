"""Encode a clip into a ``.geoanim`` container (:func:`encode_clip`).

Selects uniform keyframes (or, with ``max_error``, hands over to
:func:`geoanim.encoder.keyselect.encode_bounded`), quantizes them, fits a metric per bone on the
*quantized* keys (:mod:`geoanim.encoder.fit`, :mod:`geoanim.encoder.smooth_fit`), packs the
container (:mod:`geoanim.format.container`) and reports the errors of the decoded result
(:mod:`geoanim.metrics`).  Decoding is :mod:`geoanim.decode`.  See ``docs/codec.md``.
"""

from __future__ import annotations

import copy
import time

import numpy as np

from ..clip import Clip
from ..core import quaternion as qm
from ..curves import interpolation as ip
from ..curves.sampling import sample_vectors
from ..curves.smooth_vectors import fitted_vectors
from ..decode import decode_bytes, decode_contents
from ..errors import GeoanimError
from ..format import container as ct
from ..metrics import SHELL_FRACTION, chunked_errors, clip_errors, clip_transform_error
from ..format.quantize import rate_quanta
from .contents import build_contents, encode_report
from .fit import fit_metrics
from .bounded3 import encode_bounded_v3
from .keyselect import encode_bounded, error_report
from .smooth_fit import fit_clip_scale, fit_metrics_smooth
from ..core.indices import others

__all__ = ["encode_clip", "DEFAULT_BITS", "DEFAULT_MAX_ERROR_REL"]

DEFAULT_BITS = 16

DEFAULT_MAX_ERROR_REL = 0.001
"""The default bound of the transform error, as a fraction of the skeleton height (0.1 %;
shell 2 % of the height); ``--step`` / ``--rate`` encodes report whether they exceed it
(``docs/max-error.md``)."""


# ---------------------------------------------------------------------------
# errors
# ---------------------------------------------------------------------------


def _report_errors(clip: Clip, packed: ct.Contents, samples) -> tuple:
    """``(decoded, slerp)`` errors at the in-between frames from the fit's samples.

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
    return (chunked_errors(clip, inb, from_(samples["final"])),
            chunked_errors(clip, inb, from_(samples["slerp"])))


# ---------------------------------------------------------------------------
# encode
# ---------------------------------------------------------------------------


def _smooth_translations(clip: Clip, kf, dec: ct.Contents, c: ct.Contents, inb) -> np.ndarray:
    """Fit, quantize and store (``c.trate``) the translation slope offsets of the
    smooth mode; returns the decoded translations at the in-between frames ``inb``."""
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
                interp=None, progress=None, max_error=None, error_metric="vv", shell=None, version=None):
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
    progress : optional ``callable(done, total)``: the percent of the encode done
        (``total`` 100), by stage.
    max_error, error_metric, shell : error-bounded encoding: with
        ``max_error`` (not with ``step``/``rate``) the keys are chosen by
        :func:`geoanim.keyselect.encode_bounded` so that the decoded clip's
        ``error_metric`` error (``vv`` default, ``rot``, ``pos``) stays
        ``<= max_error`` on every frame; the report gains ``max_error``.  With the ``vv``
        metric and the default ``bits`` the file is a version-3 container
        (:func:`geoanim.encoder.bounded3.encode_bounded_v3`: bits chosen per track by the
        bound, decoding fixed by ``docs/format.md``); else version 1.
    version : ``None`` (the rule above), 1 (always version 1) or 3 (refused where the rule
        gives version 1).

    Returns
    -------
    data : bytes of the container.
    report : JSON-ready dict: ``bones``, ``frames``, ``keyframes``, ``bytes``,
        ``raw_bytes`` (frames x joints x 40), ``fps``, ``seconds``,
        ``objective``, ``bits``, ``step``, ``rate``, ``interp``,
        ``compression``, ``decoded`` (the container as decoded, its stored metrics and mode) and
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
    if max_error is not None:     # error-bounded key selection (geoanim.keyselect)
        if step is not None or rate is not None:
            raise GeoanimError("give --max-error or --step/--rate, not both")
        if error_metric == "vv" and bits == DEFAULT_BITS and interp == "geodesic" and version != 1:
            return encode_bounded_v3(clip, max_error, shell=shell, objective=objective, progress=progress)
        if version == 3:
            raise GeoanimError("a version-3 container bounds the vv error and chooses its bits per track"
                               " (not with --error-metric rot/pos or --bits)")
        return encode_bounded(clip, max_error, metric=error_metric, shell=shell, objective=objective,
                              bits=bits, interp=interp, progress=progress)
    if version == 3:
        raise GeoanimError("a version-3 container is written by the error-bounded encoder: give"
                           " --max-error (not --step/--rate)")
    kf = ip.keyframe_indices(clip.frames, step=step, rate=rate)
    # progress in percent of the whole encode, by the measured share of each stage (01_01,
    # step 8): smooth fit 0-45, key-velocity scales 45-82, container and report 82-100;
    # geodesic fit 0-90, the rest 90-100
    tick = progress or (lambda done, total: None)
    share = 45 if interp == "smooth" else 90
    tick(0, 100)

    def fit_tick(done, total):
        tick((share * done) // max(total, 1), 100)

    c = build_contents(clip, kf, bits, interp, objective)
    dec = ct.roundtrip(c)          # exactly the keys every decoder reconstructs
    if interp == "smooth":
        fit = fit_metrics_smooth(clip, kf, dec.rotations, rot_const=c.rot_const, objective=objective,
                                 progress=fit_tick)
    else:
        fit = fit_metrics(clip, kf, dec.rotations, dec.translations, dec.scales, rot_const=c.rot_const,
                          objective=objective, interp=interp, progress=fit_tick, keep_samples=True)
    samples = fit.info.pop("samples", None)
    c.beta, c.gamma, c.side = fit.beta, fit.gamma, fit.side.astype(np.int8)
    inb = others(clip.frames, kf)
    if interp == "smooth":       # fitted key rates (geoanim.smooth)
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
        tick(82, 100)
    else:
        tick(share, 100)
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
        del bi, ref                    # memory: the worst-error decode comes next
    report = encode_report(
        clip, c, data, kf, bits, interp, objective,
        step=None if step is None and rate is not None else
        (int(step) if step is not None else ip.DEFAULT_STEP),
        rate=None if rate is None else float(rate), decoded=eg, slerp=es,
        key_translations=dec.translations, key_scales=dec.scales,
        beta=fit.beta, gamma=fit.gamma, side=fit.side, extra_rows=extra_rows,
        fit={"score": float(np.mean(fit.score)), "score_slerp": float(np.mean(fit.score_slerp)),
             "bones_fitted": int(np.sum((fit.beta != 1.0) | (fit.gamma != 1.0))),
             "bones_searched": int(np.sum(fit.searched)), "evaluations": int(fit.evaluations)})
    # the worst transform error of the written container, decoded by the real decoder
    shell_d = SHELL_FRACTION * float(clip.skeleton.height())
    summ = clip_transform_error(clip, decode_bytes(data, "<encoded>", max_samples=1 << 62), shell_d)
    report.update(error_report(clip, summ, "vv", None, shell_d))
    report["default_bound"] = DEFAULT_MAX_ERROR_REL * float(clip.skeleton.height())
    report["seconds"] = time.perf_counter() - t0
    tick(100, 100)
    return data, report


# ---------------------------------------------------------------------------
# decode
# ---------------------------------------------------------------------------


