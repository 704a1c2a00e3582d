"""Every error measure of a reconstruction against its source clip, once.

- :func:`clip_errors`: mean and largest local rotation angle and world position error (the
  encode report), computed :data:`ERROR_CHUNK` frames at a time;
- :class:`Source` and :func:`row_metrics`: the ``geoanim eval`` metrics (:data:`METRICS`:
  rotation, position, hybrid, virtual vertices, jerk) of one reconstruction;
- :func:`compare_clips`: those metrics for two clips on one frame grid;
- :func:`transform_error` and :func:`clip_transform_error`: the transform error that
  ``--max-error`` bounds (joint origin and three shell points, object space, every frame
  and joint);
- :func:`transform_error_summary`, :func:`frame_errors_of`, :func:`joint_error_summary_of`:
  the same figures as :func:`clip_transform_error`, :func:`frame_errors` and
  :func:`joint_error_summary` of a reconstruction given a range of frames at a time
  (``rows(a, b)``, e.g. a container decoded in pieces: memory).
"""

from __future__ import annotations

import math

import numpy as np

from .clip import Clip
from .core import quaternion as qm
from .core.kinematics import forward, joint_point_errors, points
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
    """World-space data of the source clip.

    :meth:`world`, :meth:`points` and :meth:`positions` give the source's world transforms
    and points at the frames asked.  By default the whole clip's world transforms are
    computed once, on first use, and kept (fast for the many small requests of the key
    selection); after ``keep(False)`` (without scales) nothing of the clip's size is kept:
    forward kinematics (:func:`geoanim.core.kinematics.forward`) runs on the frames asked,
    and for a subset of joints only on those joints and their ancestors, per frame and joint
    the same arithmetic as over the whole clip, so the same values to the last bit (memory).
    ``pos``, ``wrot``, ``lin`` (the whole clip's), ``vv`` and ``jerk`` are computed on first
    use and kept."""

    def __init__(self, clip, shell):
        self.clip = clip
        self.height = float(clip.skeleton.height())
        self.shell = float(shell) if shell is not None else SHELL_FRACTION * self.height
        if not (math.isfinite(self.shell) and self.shell >= 0):
            raise GeoanimError(f"virtual-vertex shell {shell!r} must be a number >= 0")
        self._world = None
        self._keep = True
        self._vv = None
        self._jerk = None
        self._chains = {}

    def keep(self, on=True):
        """Keep the whole clip's world transforms (``on``, computed on the next request) or
        drop them and compute each request's frames on their own (not with scales: there the
        whole clip's are kept)."""
        self._keep = bool(on) or self.clip.scales is not None
        if not self._keep:
            self._world = None

    @property
    def kept(self) -> bool:
        """Whether the whole clip's world transforms are kept (``pos`` / ``wrot`` are then read
        without computing anything of the clip's size anew)."""
        return self._keep or self._world is not None

    def _whole(self):
        if self._world is None:
            c = self.clip
            self._world = forward(c.skeleton.parents, c.rotations, c.translations, c.scales)
        return self._world

    @property
    def pos(self):
        """(F, J, 3) world positions of the whole clip (computed on first use)."""
        return self._whole()[0]

    @property
    def wrot(self):
        """(F, J, 4) world rotations of the whole clip (computed on first use)."""
        return self._whole()[1]

    @property
    def lin(self):
        """(F, J, 3, 3) world linear maps with scales, else None."""
        return self._whole()[2]

    @property
    def jerk(self):
        """Mean jerk of the world positions (None under 4 frames), computed on first use."""
        if self._jerk is None and self.clip.frames >= 4:
            self._jerk = mean_jerk(self.pos)
        return self._jerk

    @property
    def vv(self):
        """(F, J, 3, 3) source virtual vertices (:func:`virtual_vertices`), computed on first use."""
        if self._vv is None:
            self._vv = virtual_vertices(self.pos, self.wrot, self.lin, self.shell)
        return self._vv

    def _chain(self, joints):
        """``(chain, parents, at)``: ``joints`` with their ancestors (sorted: parents first),
        the parents remapped into that list, and where ``joints`` are in it."""
        key = joints.tobytes()
        if key not in self._chains:
            par = self.clip.skeleton.parents
            keep = set()
            for j in joints.tolist():
                while j >= 0 and j not in keep:
                    keep.add(j)
                    j = int(par[j])
            chain = np.array(sorted(keep), dtype=np.int64)
            where = {int(x): i for i, x in enumerate(chain)}
            spar = np.array([where[int(par[x])] if par[x] >= 0 else -1 for x in chain], dtype=np.int64)
            self._chains[key] = (chain, spar, np.searchsorted(chain, joints))
        return self._chains[key]

    def world(self, frames, joints=None):
        """``(positions, rotations, linear or None)`` of the source's world transforms at
        ``frames`` (1-D), all joints or ``joints``: (len(frames), J or len(joints), ...)."""
        frames = np.asarray(frames, dtype=np.int64)
        c = self.clip
        if self._keep or self._world is not None:
            pos, wrot, lin = self._whole()
            ix = frames if joints is None else (frames[:, None], np.asarray(joints, dtype=np.int64))
            return pos[ix], wrot[ix], None if lin is None else lin[ix]
        if joints is None:
            return forward(c.skeleton.parents, c.rotations[frames], c.translations[frames])
        chain, spar, at = self._chain(np.asarray(joints, dtype=np.int64).reshape(-1))
        ix = (frames[:, None], chain)
        pos, wrot, _ = forward(spar, c.rotations[ix], c.translations[ix])
        return pos[:, at], wrot[:, at], None

    def positions(self, frames, joints=None):
        """(len(frames), J or len(joints), 3) source world positions at ``frames``."""
        return self.world(frames, joints)[0]

    def points(self, frames, joints=None):
        """(len(frames), J or len(joints), 4, 3) source :func:`shell_points` at ``frames``
        (of ``joints``), computed on demand (memory: never for the whole clip at once)."""
        pos, wrot, lin = self.world(frames, joints)
        return shell_points(pos, wrot, lin, self.shell)


def virtual_vertices(pos, wrot, lin, shell):
    """(F, J, 3 axes, 3) world points ``p_j + M_j (shell e_k)``; M = rotation (x scale)."""
    m = qm.to_matrix(wrot) if lin is None else lin
    # column k of M is the image of e_k
    return pos[..., None, :] + shell * np.swapaxes(m, -1, -2)


def shell_points(pos, wrot, lin, shell):
    """(..., J, 4, 3) world points of every joint: its origin ``p_j`` (index 0), then
    ``p_j + M_j (D e_k)``, ``k = x, y, z`` (indices 1..3); ``M`` = the world rotation
    (``wrot``) or, with scales, the world linear map ``lin``.  ``shell`` = D: a number or
    (J,) per joint, file units (:func:`geoanim.core.kinematics.points`)."""
    return points(pos, wrot, lin, shell, 4)


def transform_error(parents, src_rot, src_trans, src_scale, dec_rot, dec_trans, dec_scale, shell):
    """(..., J) transform error of a decoded pose sequence against its source.

    For every frame and joint the largest distance between the source and the decoded
    **object-space** (world) images of four points fixed to the joint: its origin and the
    three points at distance ``D = shell`` along its local x, y and z axes::

        e[f, j] = max_{p in {0, D e_x, D e_y, D e_z}} | W_src[f, j](p) - W_dec[f, j](p) |

    with ``W[f, j](p) = pos[f, j] + M[f, j] p`` from :func:`geoanim.core.kinematics.forward`
    (``M`` the world rotation, or the world rotation-times-scale map with scales, so scale
    applies to the shell points).  This is ACL's transform error (``qvvf_transform_error_metric``,
    three shell points) with the joint origin added, so it is never below ACL's value.

    parents:  (J,) parent index, -1 for a root, parents first.
    *_rot:    (..., J, 4) local unit quaternions (w, x, y, z).
    *_trans:  (..., J, 3) local translations.
    *_scale:  (..., J, 3) local scales or None (all ones).  If only one side has scales, the
              other is evaluated with ones (the same linear-map arithmetic on both sides).
    shell:    D, a number or (J,), file units.

    Pure; clip units.
    """
    ps, rs, ls = forward(parents, src_rot, src_trans, src_scale)
    pd, rd, ld = forward(parents, dec_rot, dec_trans, dec_scale)
    if (ls is None) != (ld is None):
        ones = np.ones(np.shape(src_trans))
        ps, rs, ls = forward(parents, src_rot, src_trans, ones if src_scale is None else src_scale)
        pd, rd, ld = forward(parents, dec_rot, dec_trans, ones if dec_scale is None else dec_scale)
    a = shell_points(ps, rs, ls, shell)
    b = shell_points(pd, rd, ld, shell)
    return np.sqrt(np.sum((a - b) ** 2, axis=-1)).max(axis=-1)


def clip_rows(clip):
    """``rows(a, b)`` -> ``(rotations, translations, scales or None)`` of ``clip``'s frames
    ``a .. b - 1`` (the form :func:`transform_error_summary` and :func:`frame_errors_of` read)."""
    def rows(a, b):
        return (clip.rotations[a:b], clip.translations[a:b],
                None if clip.scales is None else clip.scales[a:b])
    return rows


def clip_transform_error(reference, candidate, shell=None) -> dict:
    """Worst and mean :func:`transform_error` of ``candidate`` against ``reference`` (same
    joints and frame count; frame f against frame f), over every frame and joint
    (:func:`transform_error_summary` of the candidate's frames).

    ``shell``: D in file units (default :data:`SHELL_FRACTION` of the reference's height).
    Returns ``{"error_max", "error_frame", "error_joint" (index), "error_mean", "shell"}``;
    ``error_mean`` is the mean over frames and joints of the per-joint error.  Evaluated
    :data:`FRAME_CHUNK` frames x joints at a time (memory does not grow with the clip)."""
    F, J = reference.frames, reference.joints
    if candidate.joints != J or candidate.frames != F:
        raise GeoanimError(f"cannot compare clips of {candidate.frames} frames x {candidate.joints} "
                           f"joints with {F} frames x {J} joints")
    return transform_error_summary(reference, clip_rows(candidate), shell)


def transform_error_summary(reference, rows, shell=None) -> dict:
    """:func:`clip_transform_error` of a candidate given by its frames: ``rows(a, b)`` ->
    ``(rotations (b-a, J, 4), translations (b-a, J, 3), scales or None)`` of frames
    ``a .. b - 1``, asked in order, :data:`FRAME_CHUNK` frames x joints at a time (e.g.
    :class:`geoanim.encoder.rows.ContainerRows`: a container measured without decoding it
    whole)."""
    F, J = reference.frames, reference.joints
    d = SHELL_FRACTION * float(reference.skeleton.height()) if shell is None else float(shell)
    par = reference.skeleton.parents
    worst, wf, wj, total = -1.0, 0, 0, 0.0
    step = max(1, FRAME_CHUNK // max(1, J))
    for a in range(0, F, step):
        b = min(F, a + step)
        sl = slice(a, b)
        rot, tra, sca = rows(a, b)
        e = transform_error(par, reference.rotations[sl], reference.translations[sl],
                            None if reference.scales is None else reference.scales[sl],
                            rot, tra, sca, d)
        i = int(np.argmax(e))
        if e.flat[i] > worst:
            worst = float(e.flat[i])
            wf, wj = a + i // J, i % J
        total += float(np.sum(e))
    if F == 0:
        worst = 0.0
    return {"error_max": max(worst, 0.0), "error_frame": int(wf), "error_joint": int(wj),
            "error_mean": total / max(1, F * J), "shell": d}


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


def frame_max_errors(src: Source, metric, frames, rot_hat, tra_hat, sca_hat, use_c=True):
    """(M,) per-frame maximum error of a reconstruction at source ``frames``.

    ``rot`` the local angle (degrees) over animated rotations (as
    :func:`row_metrics`), ``pos`` world joint positions, ``vv`` the transform error of
    :func:`transform_error` (origin and three shell points, :func:`shell_points`)."""
    clip = src.clip
    if metric == "rot":
        anim = clip.animated_rotation
        if not anim.any():
            return np.zeros(len(frames))
        e = np.degrees(qm.angle(clip.rotations[frames][:, anim], rot_hat[:, anim]))
        return e.max(axis=1)
    return joint_max_errors(src, metric, frames, rot_hat, tra_hat, sca_hat, use_c).max(axis=1)


def joint_max_errors(src: Source, metric, frames, rot_hat, tra_hat, sca_hat, use_c=True):
    """(M, J) error of every joint at source ``frames`` (the arithmetic of :func:`frame_max_errors`
    before its maximum over joints; ``rot``: 0 for joints without an animated rotation).
    ``vv`` / ``pos``: :func:`geoanim.core.kinematics.joint_point_errors` (compiled when built
    and ``use_c``; the NumPy path is the reference)."""
    clip = src.clip
    if metric == "rot":
        e = np.degrees(qm.angle(clip.rotations[frames], rot_hat))
        return np.where(clip.animated_rotation[None, :], e, 0.0)
    ref = src.points(frames) if metric == "vv" else src.positions(frames)[..., None, :]
    return joint_point_errors(clip.skeleton.parents, rot_hat, tra_hat, sca_hat, ref, src.shell, use_c)


def frame_errors(src: Source, decoded, metric) -> np.ndarray:
    """(F,) per-frame maximum ``metric`` error of a decoded clip on the source's frame grid
    (the NumPy reference arithmetic: this is the encoder's check of the file it writes)."""
    if decoded.frames != src.clip.frames or decoded.joints != src.clip.joints:
        raise GeoanimError("the decoded clip does not match the source's frames and joints")
    return frame_errors_of(src, clip_rows(decoded), metric)


def frame_errors_of(src: Source, rows, metric, over=None):
    """:func:`frame_errors` of a reconstruction given by its frames (``rows(a, b)`` as
    :func:`transform_error_summary` reads, asked in order, :data:`FRAME_CHUNK` frames x
    joints at a time).  With ``over`` (a number) also the per-joint errors
    (:func:`joint_max_errors`, compiled kernel when built) of the frames whose error exceeds
    it: returns ``(errors (F,), frames (n,), joint errors (n, J))``."""
    F, J = src.clip.frames, src.clip.joints
    out = np.empty(F)
    bad, ej = [], []
    step = max(1, FRAME_CHUNK // max(1, J))
    for a in range(0, F, step):
        fr = np.arange(a, min(F, a + step))
        rot, tra, sca = rows(a, min(F, a + step))
        if src.clip.scales is not None and sca is None:
            sca = np.ones(tra.shape)
        out[fr] = frame_max_errors(src, metric, fr, rot, tra, sca, use_c=False)
        if over is not None:
            i = np.nonzero(out[fr] > over)[0]
            if len(i):
                bad.append(fr[i])
                ej.append(joint_max_errors(src, metric, fr[i], rot[i], tra[i],
                                           None if sca is None else sca[i]))
    if over is None:
        return out
    return (out, np.concatenate(bad) if bad else np.zeros(0, dtype=np.int64),
            np.concatenate(ej) if ej else np.zeros((0, J)))


def joint_error_summary(src: Source, decoded, metric) -> dict:
    """Worst and mean per-joint ``metric`` error of a decoded clip on the source's frame grid
    (:func:`joint_max_errors` over every frame and joint, :data:`FRAME_CHUNK` frames x joints
    at a time): ``{"error_max", "error_frame", "error_joint" (index), "error_mean"}``.  For
    ``vv`` the figures equal :func:`clip_transform_error`'s."""
    if decoded.frames != src.clip.frames or decoded.joints != src.clip.joints:
        raise GeoanimError("the decoded clip does not match the source's frames and joints")
    return joint_error_summary_of(src, clip_rows(decoded), metric)


def joint_error_summary_of(src: Source, rows, metric) -> dict:
    """:func:`joint_error_summary` of a reconstruction given by its frames (``rows(a, b)`` as
    :func:`transform_error_summary` reads, asked in order)."""
    F, J = src.clip.frames, src.clip.joints
    worst, wf, wj, total = 0.0, 0, 0, 0.0
    step = max(1, FRAME_CHUNK // max(1, J))
    for a in range(0, F, step):
        fr = np.arange(a, min(F, a + step))
        rot, tra, sca = rows(a, min(F, a + step))
        if src.clip.scales is not None and sca is None:
            sca = np.ones(tra.shape)
        e = joint_max_errors(src, metric, fr, rot, tra, sca, use_c=False)
        i = int(np.argmax(e))
        if e.flat[i] > worst:
            worst, wf, wj = float(e.flat[i]), a + i // J, i % J
        total += float(np.sum(e))
    return {"error_max": worst, "error_frame": int(wf), "error_joint": int(wj),
            "error_mean": total / max(1, F * J)}


def achieved_error(clip, decoded, metric, shell=None) -> float:
    """The maximum ``metric`` error over all frames: ``vv`` by :func:`clip_transform_error`,
    ``rot`` / ``pos`` by :func:`compare_clips`."""
    if metric == "vv":
        return clip_transform_error(clip, decoded, shell)["error_max"]
    m = compare_clips(clip, decoded, shell=shell)
    v = m.get(REPORT_KEY[metric])
    return 0.0 if v is None else float(v)
