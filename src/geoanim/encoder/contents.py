"""The container contents an encoder starts from: the clip's keys with near-constant tracks
stored constant, the writer hints it keeps, and the steps of the smooth mode's stored rates."""

from __future__ import annotations

import math

import numpy as np

from ..clip import Clip
from ..curves.keys import SIDES
from ..curves.sampling import constant_tracks
from ..format import container as ct


def build_contents(clip: Clip, kf, bits, interp, objective) -> ct.Contents:
    J = clip.joints
    rc = constant_tracks(clip.rotations)
    # translations / scales varying less than the relative resolution of a keyed track of
    # tbits bits (docs/format-v1.md, TRAN) of their magnitude (translations: or of the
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


SOURCE_SAMPLE_KEYS = ("bvh_euler_deg", "bvh_rotation_orders", "gltf_channels", "gltf_time_grid")
"""``Clip.extra`` entries describing the source's own samples (not stored: they do
not apply to a decoded clip, and storing them would defeat the compression).
``bvh_rotation_orders`` names the order of ``bvh_euler_deg``'s angles; the BVH writer
takes a joint's order from its channels, which the skeleton keeps."""


def writer_extra(clip: Clip) -> dict:
    """The part of ``clip.extra`` the container keeps: writer hints such as
    ``gltf_time_offset``, ``gltf_animation_index``, ``gltf_skin``; without
    :data:`SOURCE_SAMPLE_KEYS` and without per-frame arrays (first axis of length
    ``clip.frames`` > 1)."""
    out = {}
    for k, v in (clip.extra or {}).items():
        if k in SOURCE_SAMPLE_KEYS or k == "geoanim":
            continue
        if isinstance(v, np.ndarray) and v.ndim >= 1 and clip.frames > 1 and v.shape[0] == clip.frames:
            continue
        out[str(k)] = v
    return out




def encode_report(clip: Clip, c, data: bytes, kf, bits, interp, objective, *, step, rate,
                  decoded, slerp, key_translations, key_scales, beta, gamma, side, fit,
                  extra_rows=None) -> dict:
    """The fields every encode report shares (uniform keys and ``--max-error`` alike).

    ``c``: the contents written (its ``stored_compression``); ``decoded`` / ``slerp``: the
    error blocks of the decoded container and of SLERP of its keys (``metrics.clip_errors``);
    ``key_translations`` / ``key_scales``: the stored values at the key frames ``kf``, whose
    largest difference from the source's is ``translation_error_max`` / ``scale_error_max``
    (over every track, near-constant ones stored constant included); ``fit``: the metric
    fit's summary; ``extra_rows``: further error blocks (the mode's beta = gamma = 1 case)."""
    J = clip.joints
    names = clip.skeleton.names
    terr = float(np.max(np.abs(key_translations - clip.translations[kf])))
    serr = 0.0
    if clip.scales is not None:
        serr = float(np.max(np.abs(key_scales - clip.scales[kf])))
    return {
        "bones": J, "frames": clip.frames, "keyframes": int(len(kf)), "bytes": len(data),
        "raw_bytes": clip.frames * J * 40, "fps": float(clip.fps),
        "duration_s": float(clip.duration), "objective": objective, "bits": int(bits),
        "step": step, "rate": rate, "interp": interp, "compression": c.stored_compression,
        "decoded": decoded, "slerp": slerp, **(extra_rows or {}),
        "translation_error_max": terr, "scale_error_max": serr,
        "rotation_error_bound_deg": math.degrees(ct.rotation_error_bound(int(bits))),
        "fit": fit,
        "metrics": [{"name": names[j], "beta": float(beta[j]), "gamma": float(gamma[j]),
                     "side": SIDES[int(side[j])]} for j in range(J)],
    }
