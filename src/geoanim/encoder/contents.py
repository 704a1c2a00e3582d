"""The container contents an encoder starts from: the clip's keys with near-constant tracks
stored constant, the writer hints it keeps, and the steps of the smooth mode's stored rates."""

from __future__ import annotations

import math

import numpy as np

from ..clip import Clip
from ..curves.sampling import constant_tracks
from ..format import container as ct


def build_contents(clip: Clip, kf, bits, interp, objective) -> ct.Contents:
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


SOURCE_SAMPLE_KEYS = ("bvh_euler_deg", "gltf_channels")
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
