"""Every error measure of a reconstruction against its source clip, once.

- :func:`clip_errors`: mean and largest local rotation angle and world position error (the
  encode report), computed :data:`ERROR_CHUNK` frames at a time;
- :class:`Source` and :func:`row_metrics`: the ``geoanim eval`` metrics (:data:`METRICS`:
  rotation, position, hybrid, virtual vertices, jerk) of one reconstruction;
- :func:`compare_clips`: those metrics for two clips on one frame grid.
"""

from __future__ import annotations

import math

import numpy as np

from .clip import Clip
from .core import quaternion as qm
from .core.kinematics import forward
from .errors import GeoanimError


METRICS = ("q_rot_deg", "max_rot_deg", "q_loc", "max_loc", "q_loc_rel", "q_hyb",
           "vv_max", "vv_max_rel", "jerk_rel")
"""Metric names of a result row, in table order (lower is better; for
``jerk_rel`` closer to 1 is better)."""


SHELL_FRACTION = 0.02
"""Default virtual-vertex distance, as a fraction of the skeleton height."""


def hybrid(rot_rad, loc_rel):
    """Hybrid error ``(rot_rad + loc_rel) / 2`` (radians and skeleton heights).

    The clip-level form of the fit's hybrid objective, ``(rot + pos / height) / 2``
    (:mod:`geoanim.fit`): here ``rot_rad`` is ``q_rot_deg`` in radians and
    ``loc_rel`` is ``q_loc_rel``.
    """
    return 0.5 * (rot_rad + loc_rel)


class Source:
    """World-space data of the source clip, computed once."""

    def __init__(self, clip, shell):
        self.clip = clip
        self.height = float(clip.skeleton.height())
        self.shell = float(shell) if shell is not None else SHELL_FRACTION * self.height
        if not (math.isfinite(self.shell) and self.shell >= 0):
            raise GeoanimError(f"virtual-vertex shell {shell!r} must be a number >= 0")
        self.pos, self.wrot, self.lin = forward(clip.skeleton.parents, clip.rotations,
                                                clip.translations, clip.scales)
        self.vv = virtual_vertices(self.pos, self.wrot, self.lin, self.shell)
        self.jerk = mean_jerk(self.pos)


def virtual_vertices(pos, wrot, lin, shell):
    """(F, J, 3 axes, 3) world points ``p_j + M_j (shell e_k)``; M = rotation (x scale)."""
    m = qm.to_matrix(wrot) if lin is None else lin
    # column k of M is the image of e_k
    return pos[..., None, :] + shell * np.swapaxes(m, -1, -2)


def mean_jerk(pos):
    if pos.shape[0] < 4:
        return None
    d3 = np.diff(pos, n=3, axis=0)
    return float(np.mean(np.linalg.norm(d3, axis=-1)))


def json_float(x):
    """JSON-ready float (None for NaN / missing)."""
    if x is None:
        return None
    x = float(x)
    return x if math.isfinite(x) else None


def row_metrics(src: Source, rot_hat, tra_hat, sca_hat, frames_mask):
    """Metric dict of one reconstruction against the source."""
    clip = src.clip
    rot_err = np.degrees(qm.angle(clip.rotations, rot_hat))             # (F, J)
    pos, wrot, lin = forward(clip.skeleton.parents, rot_hat, tra_hat, sca_hat)
    loc_err = np.linalg.norm(pos - src.pos, axis=-1)                     # (F, J)
    vv = virtual_vertices(pos, wrot, lin, src.shell)
    vv_err = np.linalg.norm(vv - src.vv, axis=-1)                        # (F, J, 3)
    anim = clip.animated_rotation
    fm = np.asarray(frames_mask, dtype=bool)
    out = {}
    r = rot_err[fm][:, anim]
    out["q_rot_deg"] = json_float(r.mean()) if r.size else None
    out["max_rot_deg"] = json_float(r.max()) if r.size else None
    l = loc_err[fm]
    out["q_loc"] = json_float(l.mean()) if l.size else None
    out["max_loc"] = json_float(l.max()) if l.size else None
    out["q_loc_rel"] = json_float(out["q_loc"] / src.height) if out["q_loc"] is not None else None
    if out["q_rot_deg"] is not None and out["q_loc_rel"] is not None:
        out["q_hyb"] = json_float(hybrid(math.radians(out["q_rot_deg"]), out["q_loc_rel"]))
    else:
        out["q_hyb"] = None
    v = vv_err[fm]
    out["vv_max"] = json_float(v.max()) if v.size else None
    out["vv_max_rel"] = json_float(out["vv_max"] / src.height) if out["vv_max"] is not None else None
    j = mean_jerk(pos)
    out["jerk_rel"] = json_float(j / src.jerk) if (j is not None and src.jerk) else None
    # series for plots and per-bone summaries (not JSON: kept on the result object)
    with np.errstate(invalid="ignore"):
        per_frame = rot_err[:, anim].mean(axis=1) if anim.any() else np.zeros(clip.frames)
        per_joint = rot_err[fm].mean(axis=0) if fm.any() else np.zeros(clip.joints)
    return out, per_frame, per_joint


def compare_clips(reference, candidate, *, shell=None, frames=None) -> dict:
    """The metrics of :data:`METRICS` of ``candidate`` against ``reference``.

    Both clips must have the same joints (in the same order: the candidate is
    evaluated with the reference's hierarchy) and the same frame count; frame
    ``f`` of one is compared with frame ``f`` of the other.  ``frames``: a
    (F,) bool mask or frame indices to average over (default: every frame).
    ``shell``: virtual-vertex distance in file units (default 2 % of the
    reference's height).  Returns the same keys as a result row of
    :func:`evaluate_clip` (``q_rot_deg`` over the reference's animated
    rotations, ``q_loc_rel``, ``vv_max``, ...).
    """
    F, J = reference.frames, reference.joints
    if candidate.joints != J or candidate.frames != F:
        raise GeoanimError(f"cannot compare clips of {candidate.frames} frames x {candidate.joints} "
                           f"joints with {F} frames x {J} joints")
    if frames is None:
        mask = np.ones(F, dtype=bool)
    else:
        fr = np.asarray(frames)
        if fr.dtype == bool:
            mask = fr.reshape(F)
        else:
            mask = np.zeros(F, dtype=bool)
            mask[fr.astype(np.int64)] = True
    src = Source(reference, shell)
    sca = candidate.scales
    if reference.scales is not None and sca is None:
        sca = np.ones(candidate.translations.shape)
    m, _, _ = row_metrics(src, candidate.rotations, candidate.translations, sca, mask)
    return m


ERROR_CHUNK = 4096
"""Frames per piece of :func:`clip_errors` (memory does not grow with the clip)."""


def chunked_errors(src: Clip, frames, decoded) -> dict:
    """Errors of decoded frames against ``src`` over ``frames``, ERROR_CHUNK frames at a time.

    ``decoded(i0, i1)`` returns ``(rot (m, J, 4), tr (m, J, 3), sc (m, J, 3) or None)``, the
    decoded values at ``frames[i0:i1]``.  Sums are accumulated chunk by chunk in a fixed
    order, so the figures depend only on the values (not on how they were computed)."""
    frames = np.asarray(frames, dtype=np.int64)
    n = len(frames)
    if n == 0:
        return {"q_rot_deg": 0.0, "q_rot_deg_max": 0.0, "q_loc": 0.0, "q_loc_max": 0.0,
                "q_loc_rel": 0.0}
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
    return chunked_errors(src, frames, decoded)


FRAME_CHUNK = 1 << 17
"""(frames x joints) evaluated per batch by :func:`frame_errors` (memory bound)."""

ERROR_METRICS = ("vv", "rot", "pos")
"""``--error-metric`` names."""


REPORT_KEY = {"vv": "vv_max", "rot": "max_rot_deg", "pos": "max_loc"}
"""The :func:`geoanim.evaluate.compare_clips` field that is each metric's maximum."""


def frame_max_errors(src: Source, metric, frames, rot_hat, tra_hat, sca_hat):
    """(M,) per-frame maximum error of a reconstruction at source ``frames``.

    The same arithmetic as :func:`geoanim.evaluate.row_metrics`: ``rot`` the
    local angle (degrees) over animated rotations, ``pos`` world joint
    positions, ``vv`` the virtual vertices of :func:`evaluate.virtual_vertices`."""
    clip = src.clip
    if metric == "rot":
        anim = clip.animated_rotation
        if not anim.any():
            return np.zeros(len(frames))
        e = np.degrees(qm.angle(clip.rotations[frames][:, anim], rot_hat[:, anim]))
        return e.max(axis=1)
    pos, wrot, lin = forward(clip.skeleton.parents, rot_hat, tra_hat, sca_hat)
    if metric == "pos":
        return np.linalg.norm(pos - src.pos[frames], axis=-1).max(axis=1)
    vv = virtual_vertices(pos, wrot, lin, src.shell)
    return np.linalg.norm(vv - src.vv[frames], axis=-1).max(axis=(1, 2))


def joint_max_errors(src: Source, metric, frames, rot_hat, tra_hat, sca_hat):
    """(M, J) error of every joint at source ``frames`` (the arithmetic of :func:`frame_max_errors`
    before its maximum over joints; ``rot``: 0 for joints without an animated rotation)."""
    clip = src.clip
    if metric == "rot":
        e = np.degrees(qm.angle(clip.rotations[frames], rot_hat))
        return np.where(clip.animated_rotation[None, :], e, 0.0)
    pos, wrot, lin = forward(clip.skeleton.parents, rot_hat, tra_hat, sca_hat)
    if metric == "pos":
        return np.linalg.norm(pos - src.pos[frames], axis=-1)
    vv = virtual_vertices(pos, wrot, lin, src.shell)
    return np.linalg.norm(vv - src.vv[frames], axis=-1).max(axis=2)


def frame_errors(src: Source, decoded, metric) -> np.ndarray:
    """(F,) per-frame maximum ``metric`` error of a decoded clip on the source's frame grid."""
    F = src.clip.frames
    if decoded.frames != F or decoded.joints != src.clip.joints:
        raise GeoanimError("the decoded clip does not match the source's frames and joints")
    sca = decoded.scales
    if src.clip.scales is not None and sca is None:
        sca = np.ones(decoded.translations.shape)
    out = np.empty(F)
    step = max(1, FRAME_CHUNK // max(1, decoded.joints))
    for a in range(0, F, step):
        fr = np.arange(a, min(F, a + step))
        out[fr] = frame_max_errors(src, metric, fr, decoded.rotations[fr], decoded.translations[fr],
                               None if sca is None else sca[fr])
    return out


def achieved_error(clip, decoded, metric, shell=None) -> float:
    """The maximum ``metric`` error over all frames, by :func:`geoanim.evaluate.compare_clips`."""
    m = compare_clips(clip, decoded, shell=shell)
    v = m.get(REPORT_KEY[metric])
    return 0.0 if v is None else float(v)
