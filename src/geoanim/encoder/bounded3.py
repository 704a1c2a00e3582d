"""The error-bounded encoder's version-3 output: keys chosen within a fraction of E, then
per-track quantization within the rest (:mod:`geoanim.encoder.v3write`).

:func:`encode_bounded_v3` runs :func:`geoanim.encoder.keyselect.select_bounded` with the bound
``SELECT_FRACTION · E`` and symmetric-top metrics, takes its verified key frames (per bone when
it chose per-bone keys) and metrics, and writes them as a version-3 container whose decoded
error stays within E.  The report is the key selection's, with the bytes, the error fields
and the version of the file written, and ``v3`` (the interpolation error, the share factor
chosen, the number of encodes tried and the selection's own version-1 bytes).
"""

from __future__ import annotations

import time

import numpy as np

from ..errors import GeoanimError
from ..format import v3
from ..metrics import chunked_errors, transform_error_summary
from ..sampler import Animation
from .keyselect import error_report, parse_max_error, parse_shell, select_bounded
from .v3write import BoundedWriter, write_bounded
from ..core.indices import unique

SELECT_FRACTION = 0.85
"""Share of the bound E the key selection may use; the quantization gets the rest."""


def encode_bounded_v3(clip, max_error, *, shell=None, objective="hybrid", progress=None,
                      select_fraction=None, per_bone=None, fit=None):
    """Encode ``clip`` as a version-3 container whose transform error is ``<= E`` on every
    frame and joint.  ``max_error``/``shell`` as :func:`encode_bounded` (``vv`` metric).
    Returns ``(data, report)``."""
    t0 = time.perf_counter()
    h = clip.skeleton.height()
    E = parse_max_error(max_error, "vv", h)
    d = parse_shell(shell, h)
    frac = SELECT_FRACTION if select_fraction is None else float(select_fraction)
    tick = progress or (lambda done, total: None)
    for f in (frac, 0.5 * frac, 0.25 * frac):     # a tighter selection when no quantization fits
        # c: the selection's container (data1) as its verification unpacked it
        data1, rep, c = select_bounded(clip, f * E, shell=d, objective=objective, bits=32,
                                       progress=lambda a, b: tick((80 * a) // max(b, 1), 100),
                                       per_bone=per_bone, fit=fit, symmetric=True, compression="zlib",
                                       measure=False)
        kf = np.asarray(c.key_frames, dtype=np.int64)
        km = getattr(c, "key_mask", None)
        keyed = ~np.asarray(c.rot_const, bool)
        rot_keys = {int(j): kf if km is None else kf[np.asarray(km, bool)[:, j]] for j in np.nonzero(keyed)[0]}
        sc = None if clip.scales is None else (np.asarray(c.scale_const, bool) if c.scale_const is not None
                                               else np.ones(clip.joints, bool))
        w = BoundedWriter(clip, rot_keys, kf, c.beta, c.gamma, c.side, E, d, c.rot_const, c.trans_const, sc)
        del c, km                        # the selection's keys (memory)
        data, info = write_bounded(w)
        del w
        if data is not None:
            frac = f
            break
    tick(98, 100)
    if data is None:
        raise GeoanimError(f"no version-3 container within the bound {E:.6g} was found "
                           f"(the keys' own error reaches {info['interp_error_max']:.6g})")
    t = v3.unpack(data)
    frames = DecodedFrames(t)
    summ = transform_error_summary(clip, frames, d)
    if summ["error_max"] > E:          # cannot happen: write_bounded measured the same file
        raise GeoanimError(f"internal error: achieved error {summ['error_max']:.6g} > {E:.6g}")
    rep.update(error_report(clip, summ, "vv", E, d))
    rep["decoded"] = chunked_errors(clip, np.arange(clip.frames), lambda i0, i1: frames(i0, i1))
    rep["keyframes"] = int(len(unique(np.concatenate(t.key_lists)))) if t.key_lists else 1
    rep["bytes"] = len(data)
    rep["version"] = "3.0"
    rep["compression"] = t.stored_compression
    rep["bits"] = None
    rep["bounded"].update(bound=E, bound_rel=E / h, achieved=summ["error_max"],
                          achieved_rel=summ["error_max"] / h, within_bound=True)
    rep["v3"] = {"select_fraction": frac, "interp_error_max": info["interp_error_max"],
                 "share_factor": info["factor"], "encodes": info["tries"], "bytes_v1": len(data1),
                 "rotation_tracks": len(t.rot_tracks), "translation_tracks": len(t.trans_tracks),
                 "key_lists": len(t.key_lists)}
    rep["seconds"] = time.perf_counter() - t0
    tick(100, 100)
    return data, rep


class DecodedFrames:
    """``frames(a, b)`` -> ``(rotations, translations, scales or None)`` of frames ``a .. b - 1``
    of the version-3 ``tracks`` as ``Animation(tracks).to_clip()`` decodes them (sampled at the
    source frames, normalized by ``to_clip`` and again by the clip), up to the sign of each
    quaternion (which no error measure sees), without decoding the whole clip (memory)."""

    def __init__(self, tracks):
        self.anim = Animation(tracks)
        self.scales = tracks.scale_const is not None

    def __call__(self, a, b):
        an = self.anim
        x = np.minimum(np.arange(a, b) / an.fps * an.fps, an.frames - 1.0)      # to_clip's positions
        rot, tra, scl = an.sample_positions(x)
        rot = rot / np.linalg.norm(rot, axis=-1, keepdims=True)
        rot /= np.linalg.norm(rot, axis=-1, keepdims=True)
        return rot, tra, scl if self.scales else None
