"""Version-3 tracks under a worst-case error bound: per-track quantization chosen by the bound.

Given the key frames of every track (from the key selection) and the per-bone symmetric-top
metrics, :func:`write_bounded` stores each keyed rotation as its first key and one velocity per
segment, **closed loop**: each velocity is the metric logarithm from the *decoded* previous key
to the source key, quantized, and the next decoded key is the metric exponential of the decoder
(``core.top``), so quantization errors do not accumulate along a track.  Quantization steps are
set per track from an error budget:

1. ``B_d = E - e_d``: what the bound leaves for quantization at joint ``d`` (``e_d`` the
   worst error of joint ``d`` with near-exact keys, measured).
2. Every keyed track on the chain from the root to ``d`` gets an equal share ``B_d / n_d``
   (``n_d`` keyed tracks on that chain), the smallest over its subtree.  A rotation share
   ``c`` becomes an angle ``c / r`` (``r``: the farthest any point of its subtree gets from
   the joint, plus the shell), and a velocity step ``2 / sqrt(3)`` times that angle.  A
   translation or scale share becomes a step the same way.
3. The shares are scaled by the largest factor (searched on a ladder) for which the decoded
   file stays within E on every frame and joint.  The file is decoded with the real decoder
   (:mod:`geoanim.sampler`) and measured with :func:`geoanim.metrics.transform_error`.

Tracks whose every frame lies within their share of a single value are stored constant.
"""

from __future__ import annotations

import math

import numpy as np

from ..core import geodesic as gd
from ..core import quaternion as qm
from ..core.kinematics import forward, joint_point_errors, points
from ..core.top import closed_loop_codes, top_exp
from ..format import v3
from ..format.quantize import dequantize_quaternions, quantize_quaternions, rotation_error_bound, unsigned_bits
from ..metrics import FRAME_CHUNK, transform_error
from ..sampler import Animation
from .contents import writer_extra
from .per_bone import subtrees
from ..core.indices import unique

LADDER = (1.0, 1.5, 2.25, 3.4, 5.0, 7.5, 11.0, 16.0)
"""Factors tried on the budget shares (largest passing wins; below 1 the shares are halved)."""

MIN_FACTOR = 1e-3
"""Smallest share factor tried before giving up."""

BISECT = 2
"""Geometric bisections between the largest passing and the smallest failing factor."""

NEAR_EXACT = 1e-4
"""Share factor of the near-exact reference encode that measures the interpolation error."""

REF_KEEP = 1 << 18
"""Frames x joints up to which a writer keeps the source's shell points (24 MB)."""

MAX_CODE = 2 ** 30 - 1
"""Largest velocity code magnitude: a code fits the 31-bit signed field of the widest block."""


def _f32(x) -> float:
    return float(np.float32(x))


def _f32_down(x) -> np.ndarray:
    """float32 values <= x (elementwise)."""
    f = np.asarray(x, dtype=np.float32)
    return np.where(f.astype(np.float64) > x, np.nextafter(f, np.float32(-np.inf)), f).astype(np.float64)


def levers(clip, shell: float) -> tuple:
    """``(r (J,), lin (J,))``: the farthest any joint of each subtree gets from the joint over
    the clip, plus the shell distance ``shell`` (times the world scale); and the largest world
    scale of each joint's parent (1 at roots)."""
    par = np.asarray(clip.skeleton.parents)
    J, F = clip.joints, clip.frames
    r = np.zeros(J)
    lin_par = np.ones(J)
    # every pair (joint j, joint x of j's subtree), by j: the distances of all pairs at once
    subs = subtrees(par)
    pj = np.repeat(np.arange(J), [len(s) for s in subs])
    px = np.concatenate(subs)
    first = np.searchsorted(pj, np.arange(J))
    has_par = par >= 0
    step = max(1, 200000 // max(1, len(px)))
    for a in range(0, F, step):
        sl = slice(a, min(F, a + step))
        pos, _, lin = forward(par, clip.rotations[sl], clip.translations[sl],
                              None if clip.scales is None else clip.scales[sl])
        sc = np.ones(pos.shape[:2]) if lin is None else np.linalg.norm(lin, ord=2, axis=(-2, -1))
        d = np.linalg.norm(pos[:, px] - pos[:, pj], axis=-1) + shell * sc[:, px]
        r = np.maximum(r, np.maximum.reduceat(d.max(axis=0), first))
        lin_par[has_par] = np.maximum(lin_par[has_par], sc[:, par[has_par]].max(axis=0))
    return np.maximum(r, 1e-12), lin_par


def shares(parents, budget, keyed_rot, keyed_tra, keyed_scl) -> tuple:
    """Per-track budget shares ``(rot (J,), tra (J,), scl (J,))`` of step 2 (file units)."""
    par = np.asarray(parents)
    J = len(par)
    items = keyed_rot.astype(int) + keyed_tra.astype(int) + keyed_scl.astype(int)
    n = np.zeros(J, dtype=int)
    for j in range(J):
        n[j] = items[j] + (n[par[j]] if par[j] >= 0 else 0)
    per = np.where(n > 0, budget / np.maximum(n, 1), np.inf)
    best = per.copy()
    for j in range(J - 1, -1, -1):           # the smallest share over the subtree
        if par[j] >= 0:
            best[par[j]] = min(best[par[j]], best[j])
    return (np.where(keyed_rot, best, np.inf), np.where(keyed_tra, best, np.inf),
            np.where(keyed_scl, best, np.inf))


_QBOUND = np.array([rotation_error_bound(b) for b in range(4, 32)])


def quaternion_bits(angle) -> np.ndarray:
    """(n,) int64: for each allowed rotation error ``angle`` (radians), the fewest smallest-three
    bits from 4 to 31 whose :func:`~geoanim.format.quantize.rotation_error_bound` is within it
    (31 when none is)."""
    a = np.asarray(angle, dtype=np.float64).reshape(-1)
    ok = _QBOUND[None, :] <= a[:, None]                  # the bound falls as the bits grow
    return np.where(ok.any(axis=1), 4 + np.argmax(ok, axis=1), 31).astype(np.int64)


def rotation_tracks(rot, key_frames: dict, list_of: dict, beta, gamma, side, angle) -> dict:
    """Closed-loop :class:`~geoanim.format.v3.RotTrack` of every keyed joint.

    ``rot (F, J, 4)`` source rotations, ``key_frames {j: frames}``, ``angle (J,)`` the allowed
    rotation error per track (radians)."""
    js = sorted(key_frames)
    out = {}
    if not js:
        return out
    ns = np.array([len(key_frames[j]) - 1 for j in js])
    T, nmax = len(js), int(ns.max())
    tgt = np.zeros((T, nmax + 1, 4))
    tgt[..., 0] = 1.0
    tgt[np.repeat(np.arange(T), ns + 1), np.concatenate([np.arange(n + 1) for n in ns])] = \
        rot[np.concatenate([key_frames[j] for j in js]), np.repeat(js, ns + 1)]
    ang = np.asarray(angle, dtype=np.float64)[js]
    qbits = quaternion_bits(ang)
    vstep = np.maximum(2.0 * ang / math.sqrt(3.0), 1e-9).astype(np.float32).astype(np.float64)
    idx, codes = quantize_quaternions(tgt[:, 0], qbits)          # the first keys, each its bits
    q = dequantize_quaternions(idx, codes, qbits)
    b, g, s = beta[js], gamma[js], side[js]
    S = _loop_codes(q, tgt, ns, b, g, s, vstep)
    # a step so fine that a code reached the widest field (a tolerance near 1e-9 rad): coarser
    # steps for those tracks until none does
    wide = np.abs(S).max(axis=(1, 2), initial=0) >= MAX_CODE
    while wide.any():
        vstep[wide] = (4.0 * vstep[wide]).astype(np.float32).astype(np.float64)
        S[wide] = _loop_codes(q[wide], tgt[wide], ns[wide], b[wide], g[wide], s[wide], vstep[wide])
        wide &= np.abs(S).max(axis=(1, 2), initial=0) >= MAX_CODE
    for i, j in enumerate(js):
        sj = S[i, :ns[i]]
        out[j] = v3.RotTrack(key_list=list_of[j], qbits=int(qbits[i]), q_index=int(idx[i]), q_codes=codes[i],
                             vstep=float(vstep[i]), s=sj)
    return out


def _loop_codes(q, tgt, ns, b, g, s, vstep) -> np.ndarray:
    """Closed-loop codes (T, nmax): the compiled pass, NumPy's where the metric log did not
    converge or the kernel is not built."""
    r = closed_loop_codes(q, tgt, ns, b, g, s, vstep)
    if r is None:
        return closed_loop_np(q, tgt, ns, b, g, s, vstep)
    S, fail = r
    if fail.any():
        S[fail] = closed_loop_np(q[fail], tgt[fail], ns[fail], b[fail], g[fail], s[fail], vstep[fail])
    return S


def closed_loop_np(q, tgt, ns, b, g, s, vstep) -> np.ndarray:
    """Velocity codes ``(T, K - 1, 3)`` of ``T`` rotation tracks, closed loop: from the decoded
    first keys ``q (T, 4)``, code ``k`` of track ``t`` is ``rint(v / vstep[t])`` (clipped to
    ±(2^30 - 1)) of the metric log ``v`` from the decoded key ``k`` to the source key ``tgt[t, k + 1]``
    (on its hemisphere), and the decoded key ``k + 1`` is ``EXP`` of the decoded key ``k`` by
    ``vstep · code``, normalized; for the first ``ns[t]`` segments (zero past them).  The
    reference of :func:`geoanim.core.top.closed_loop_codes` (the same arithmetic); where the
    metric log does not converge, the bi-invariant log."""
    T, K = tgt.shape[:2]
    nmax = K - 1
    S = np.zeros((T, nmax, 3), dtype=np.int64)
    for k in range(nmax):
        act = ns > k
        tk = tgt[:, k + 1]
        tk = np.where((np.sum(tk * q, axis=-1) < 0)[:, None], -tk, tk)
        v, ok = gd.log(q, tk, b, g, s)
        if not np.all(ok):
            v = np.where(ok[:, None], v, _bi_log(q, tk, s))
        sk = np.clip(np.rint(v / vstep[:, None]), -MAX_CODE, MAX_CODE).astype(np.int64)
        sk[~act] = 0
        S[:, k] = sk
        e = top_exp(q, vstep[:, None] * sk, b, g, s)
        e = e / np.linalg.norm(e, axis=-1, keepdims=True)
        q = np.where(act[:, None], e, q)
    return S


def _bi_log(p, q, side):
    """The bi-invariant logarithm (fallback where the metric's log does not converge)."""
    rel = np.where(np.asarray(side, bool)[:, None], qm.mul(q, qm.conj(p)), qm.mul(qm.conj(p), q))
    return qm.to_rotvec(rel)


def vector_tracks(values, key_frames, list_index: int, joints, step_of) -> dict:
    """:class:`~geoanim.format.v3.VecTrack` of each joint in ``joints``: its values at
    ``key_frames`` with step ``step_of[j]`` (float32) above a float32 base, or the smallest step
    whose codes fit the format's 32 bits where the range is too wide for it (a tolerance of a
    millionth of the range or finer; the file written is measured all the same)."""
    out = {}
    for j in joints:
        v = values[key_frames, j]
        base = _f32_down(v.min(axis=0))
        span = float((v - base[None]).max())
        st = _f32(max(step_of[j], 1e-30, span / (2.0 ** 32 - 2.0)))
        while np.rint(span / st) >= 2.0 ** 32 - 1.0:         # float32 rounding of the step
            st = float(np.nextafter(np.float32(st), np.float32(np.inf)))
        u = np.rint((v - base[None]) / st)
        if u.max() >= 2.0 ** 32:
            raise ValueError("range too large for the step")
        u = u.astype(np.uint64)
        bits = np.array([unsigned_bits(u[:, c].astype(np.int64)) for c in range(3)], dtype=np.int64)
        out[j] = v3.VecTrack(key_list=list_index, bits=bits, step=st, base=base, u=u)
    return out


def continuous(q):
    """``make_continuous(q, axis=0)``: ``q`` itself when no two consecutive quaternions have
    a negative dot product (a clip's rotations are kept so; the same values, no copy),
    checked :data:`~geoanim.metrics.FRAME_CHUNK` samples at a time."""
    F = len(q)
    step = max(1, FRAME_CHUNK // max(1, int(np.prod(q.shape[1:-1]))))
    for a in range(0, max(F - 1, 0), step):
        b = min(F, a + step + 1)
        if np.any(np.sum(q[a + 1:b] * q[a:b - 1], axis=-1) < 0):
            return qm.make_continuous(q, axis=0)
    return q


def rotation_spans(rot, rest_q) -> tuple:
    """``(dev (J,), far (J,), exact (J,))`` of (F, J, 4) rotations: the largest angle of each
    joint's rotation from its first frame and from ``rest_q`` (J, 4), and whether it equals
    the rest rotation (or its negative) on every frame; :data:`~geoanim.metrics.FRAME_CHUNK`
    samples at a time (minima and all-reductions: the values of the whole-clip arithmetic)."""
    F, J = rot.shape[:2]
    dmin = np.full(J, np.inf)
    rmin = np.full(J, np.inf)
    pos = np.ones(J, bool)
    neg = np.ones(J, bool)
    step = max(1, FRAME_CHUNK // max(1, J))
    for a in range(0, F, step):
        r = rot[a:a + step]
        dmin = np.minimum(dmin, np.abs(np.sum(r * rot[0][None], axis=-1)).min(axis=0))
        rmin = np.minimum(rmin, np.abs(np.sum(r * rest_q[None], axis=-1)).min(axis=0))
        pos &= np.all(r == rest_q[None], axis=(0, 2))
        neg &= np.all(r == -rest_q[None], axis=(0, 2))
    dev = np.array([2.0 * math.acos(min(1.0, float(x))) for x in dmin])
    far = 2.0 * np.arccos(np.minimum(1.0, rmin))
    return dev, far, pos | neg


def rest_distances(values, rest) -> np.ndarray:
    """(J,) the largest distance of each track of (F, J, 3) ``values`` from its rest value
    ``rest`` (J, 3) over the frames, :data:`~geoanim.metrics.FRAME_CHUNK` samples at a time."""
    F, J = values.shape[:2]
    out = np.zeros(J)
    step = max(1, FRAME_CHUNK // max(1, J))
    for a in range(0, F, step):
        d = np.linalg.norm(values[a:a + step] - rest[None], axis=-1).max(axis=0)
        out = np.maximum(out, d)
    return out


def value_ranges(values) -> tuple:
    """``(lo (J, 3), hi (J, 3))``: per track and component, the smallest and largest of
    (F, J, 3) ``values`` over the frames."""
    return values.min(axis=0), values.max(axis=0)


class BoundedWriter:
    """Builds version-3 tracks of ``clip`` for one set of keys and metrics, at any share factor."""

    def __init__(self, clip, rot_keys: dict, vec_keys, beta, gamma, side, E, shell, rot_const, trans_const,
                 scale_const):
        self.clip, self.E, self.shell = clip, float(E), float(shell)
        self.beta, self.gamma = np.asarray(beta, float), np.asarray(gamma, float)
        self.side = np.asarray(side, np.int8)
        self.rot_keys = {int(j): np.asarray(f, np.int64) for j, f in rot_keys.items()}
        self.vec_keys = np.asarray(vec_keys, np.int64)
        self.rot_const = np.asarray(rot_const, bool)
        self.trans_const = np.asarray(trans_const, bool)
        self.scale_const = None if clip.scales is None else np.asarray(scale_const, bool)
        self.r, self.lin_par = levers(clip, self.shell)
        self.rot = continuous(clip.rotations)
        # what tracks() reads of the whole clip, independent of the shares: each rotation's
        # largest deviation from its first frame and from the rest pose, whether it equals
        # the rest pose exactly, and each vector track's range (FRAME_CHUNK samples at a time)
        self.dev, self.far, self.exact = rotation_spans(self.rot, np.asarray(clip.skeleton.rest_rotations, float))
        self.trans_range = value_ranges(clip.translations)
        self.scale_range = None if clip.scales is None else value_ranges(clip.scales)
        self.trans_rest = np.asarray(clip.skeleton.offsets, float)
        self.trans_rest_dist = rest_distances(clip.translations, self.trans_rest)
        self.scale_rest = np.asarray(clip.skeleton.rest_scales, float)
        self.scale_rest_dist = None if clip.scales is None else rest_distances(clip.scales, self.scale_rest)
        self.hot = None               # the frames of each joint's worst error in the last whole measure
        self._first = None            # the first candidate as unpacked (read_back)
        self._ref = None              # the source's shell points (_measure), when kept

    def tracks(self, rot_share, tra_share, scl_share) -> v3.Tracks:
        c, J, F = self.clip, self.clip.joints, self.clip.frames
        angle = rot_share / self.r
        rc = self.rot_const.copy()
        rv = np.zeros((J, 4))
        rv[:, 0] = 1.0
        rv[rc] = self.rot[0, rc]
        qb = np.full(J, 31, dtype=np.int64)       # exact constants: 31-bit smallest-three
        near = ~rc & ((F == 1) | (self.dev <= 0.5 * angle))      # constant within its share
        rc[near], rv[near] = True, self.rot[0, near]
        qb[near] = quaternion_bits(angle[near] - self.dev[near])
        if F == 1:
            rc[:] = True
            rv = self.rot[0].copy()
        # stored as the rest rotation (no bytes): exact constants equal to it, and tracks
        # within half their share of it on every frame
        rest_q = np.asarray(c.skeleton.rest_rotations, float)
        rr = rc & np.where(self.rot_const, self.exact, self.far <= 0.5 * np.where(np.isfinite(angle), angle, 0.0))
        rv[rr] = rest_q[rr]
        lists, index = [], {}

        def list_id(fr):
            key = fr.tobytes()
            if key not in index:
                index[key] = len(lists)
                lists.append(fr)
            return index[key]

        rk = {j: self.rot_keys[j] for j in np.nonzero(~rc)[0]}
        lid = {j: list_id(f) for j, f in rk.items()}
        rt = rotation_tracks(self.rot, rk, lid, self.beta, self.gamma, self.side, angle)
        tc, tv, tt = self._vectors(c.translations, self.trans_range, self.trans_rest,
                                     self.trans_rest_dist, self.trans_const, tra_share / self.lin_par,
                                   list_id)
        out = v3.Tracks(fps=c.fps, frames=F, skeleton=c.skeleton,
                        animated_rotation=np.asarray(c.animated_rotation if c.animated_rotation is not None
                                                     else np.ones(J, bool)),
                        animated_translation=np.asarray(c.animated_translation if c.animated_translation is not None
                                                        else np.zeros(J, bool)),
                        animated_scale=np.asarray(c.animated_scale if c.animated_scale is not None
                                                  else np.zeros(J, bool)),
                        beta=self.beta, gamma=self.gamma, side=self.side, key_lists=lists,
                        rot_const=rc, rot_values=rv, rot_tracks=rt, trans_const=tc, trans_values=tv,
                        trans_tracks=tt, rot_rest=rr, rot_qbits=qb,
                        trans_rest=tc & np.all(tv == np.asarray(c.skeleton.offsets, float), axis=1), name=c.name, source_format=c.source_format, extra=writer_extra(c))
        if c.scales is not None:
            out.scale_const, out.scale_values, out.scale_tracks = self._vectors(
                c.scales, self.scale_range, self.scale_rest, self.scale_rest_dist, self.scale_const, scl_share / self.r, list_id)
            out.scale_rest = out.scale_const & np.all(out.scale_values == np.asarray(c.skeleton.rest_scales, float),
                                                      axis=1)
        return out

    def _vectors(self, values, ranges, rest, rest_dist, const, tol, list_id):
        J, F = self.clip.joints, self.clip.frames
        vals = np.zeros((J, 3))
        # within its share of the rest value on every frame: stored as the rest (no bytes);
        # an exact constant has a share only when write_bounded gave it one
        at_rest = (F > 1) & np.isfinite(tol) & (rest_dist <= tol)
        vals[at_rest] = rest[at_rest]
        # a keyed track within its share of its range's middle: that constant
        mid = np.zeros(J, bool)
        for j in np.nonzero(~at_rest & ~const)[0] if F > 1 else ():
            lo, hi = ranges[0][j], ranges[1][j]
            if np.linalg.norm(hi - lo) / 2.0 <= tol[j]:
                mid[j] = True
                vals[j] = (lo + hi) / 2.0
        first = ~at_rest & ~mid & (const | (F == 1))      # the first frame's value
        vals[first] = values[0, first]
        const = const | at_rest | mid | first
        keyed = np.nonzero(~const)[0]
        if not len(keyed):
            return const, vals, {}
        li = list_id(self.vec_keys)
        step = {j: 2.0 * tol[j] / math.sqrt(3.0) for j in keyed}
        return const, vals, vector_tracks(values, self.vec_keys, li, keyed, step)

    def read_back(self, tracks: v3.Tracks) -> v3.Tracks:
        """What a reader gets from the file of ``tracks``: the first call packs and unpacks it,
        the next ones take :func:`geoanim.format.v3.as_read` of ``tracks`` against that first
        file (the values of ``unpack(pack(tracks))`` without the bytes: these tracks are this
        writer's own; the skeleton and header are the same for every candidate of the clip)."""
        if self._first is None:
            self._first = v3.unpack(_measured_pack(tracks))
            return self._first
        return v3.as_read(tracks, self._first)

    def errors(self, decoded: v3.Tracks, limit=None) -> np.ndarray:
        """(J,) worst transform error of each joint of the ``decoded`` file (what
        :func:`geoanim.format.v3.unpack` returns) over every frame, sampled and measured
        :data:`~geoanim.metrics.FRAME_CHUNK` frames x joints at a time.

        With ``limit``, the frames where the last whole measurement found each joint's worst
        error are measured first, and when one of them exceeds ``limit`` the result is only
        those frames' errors (their maximum is the answer to "is the file within ``limit``";
        every frame's error depends on that frame alone)."""
        anim = Animation(decoded)
        c = self.clip
        F, J = c.frames, c.joints
        if limit is not None and self.hot is not None:
            e = self._measure(anim, self.hot)
            if e.max() > limit:
                return e.max(axis=0)
        worst = np.zeros(J)
        at = np.zeros(J, dtype=np.int64)
        step = max(1, FRAME_CHUNK // max(1, J))
        for a in range(0, F, step):
            b = min(F, a + step)
            e = self._measure(anim, np.arange(a, b))
            i = np.argmax(e, axis=0)
            m = e[i, np.arange(J)]
            at = np.where(~(m <= worst), a + i, at)          # NaN counts as larger
            worst = np.maximum(worst, m)
        self.hot = unique(at)
        return worst

    def _measure(self, anim, frames) -> np.ndarray:
        """(len(frames), J) transform error of ``anim`` at the source ``frames``
        (:func:`geoanim.metrics.transform_error`).  Without scales, up to :data:`REF_KEEP`
        frames x joints, the source's points are computed once and kept, and the decoded side
        runs :func:`geoanim.core.kinematics.joint_point_errors` against them (the same
        arithmetic: the same values)."""
        c = self.clip
        rot, tra, scl = anim.sample_positions(frames.astype(np.float64))
        if c.scales is None and c.frames * c.joints <= REF_KEEP:
            if self._ref is None:
                pos, wrot, _ = forward(c.skeleton.parents, c.rotations, c.translations)
                self._ref = points(pos, wrot, None, self.shell, 4)
            return joint_point_errors(c.skeleton.parents, rot, tra, None, self._ref[frames], self.shell)
        return transform_error(c.skeleton.parents, c.rotations[frames], c.translations[frames],
                               None if c.scales is None else c.scales[frames], rot, tra,
                               None if c.scales is None else scl, self.shell)


def write_bounded(writer: BoundedWriter, progress=None):
    """The smallest version-3 container of ``writer`` found within E: ``(data, info)``, or
    ``(None, info)`` when even near-exact quantization exceeds E somewhere."""
    c = writer.clip
    J = c.joints
    kr = ~writer.rot_const
    kt = ~writer.trans_const
    ks = np.zeros(J, bool) if writer.scale_const is None else ~writer.scale_const
    # exact constants off their rest value (float noise of an exporter) get a share too; those
    # farther from the rest than their share lose it again (shares computed once more)
    ct_ = writer.trans_const & (writer.trans_rest_dist > 0)
    cs_ = np.zeros(J, bool) if writer.scale_const is None else writer.scale_const & (writer.scale_rest_dist > 0)
    one = shares(c.skeleton.parents, np.full(J, writer.E), kr, kt | ct_, ks | cs_)
    e_ref = writer.errors(writer.read_back(writer.tracks(*(x * NEAR_EXACT for x in one))))
    info = {"interp_error_max": float(e_ref.max()), "factor": None, "tries": 1}
    if np.any(e_ref > writer.E):
        return None, info
    budget = np.maximum(writer.E * (1.0 - 1e-9) - e_ref, 1e-3 * writer.E)
    base = shares(c.skeleton.parents, budget, kr, kt | ct_, ks | cs_)
    if ct_.any() or cs_.any():
        ct_ &= writer.trans_rest_dist <= base[1] / writer.lin_par
        if writer.scale_const is not None:
            cs_ &= writer.scale_rest_dist <= base[2] / writer.r
        base = shares(c.skeleton.parents, budget, kr, kt | ct_, ks | cs_)
    cache = {}                        # factor -> within E
    held = [None]                     # (tracks, factor) of the last passing attempt: the best so far

    def attempt(f):
        if f not in cache:
            tr = writer.tracks(*(x * f for x in base))
            info["tries"] += 1
            cache[f] = bool(writer.errors(writer.read_back(tr), writer.E).max() <= writer.E)
            if cache[f]:
                held[0] = (tr, f)
        return cache[f]

    best, fail = None, None           # the largest passing factor; the smallest failing one
    f = LADDER[0]
    while f >= MIN_FACTOR:            # below the ladder: halve until one passes
        if attempt(f):
            best = f
            break
        fail, f = f, f * 0.5
    if best is not None and fail is None:
        for f in LADDER[1:]:          # up the ladder until one fails
            if not attempt(f):
                fail = f
                break
            best = f
    for _ in range(BISECT if best is not None and fail is not None else 0):
        f = math.sqrt(best * fail)
        if not attempt(f):
            fail = f
        else:
            best = f
    if best is None:
        return None, info
    tr, f = held[0]
    info["factor"] = best
    return v3.pack(tr), info


def _measured_pack(tracks) -> bytes:
    """``tracks`` packed without compression, for measuring: the decoded values do not depend
    on the compression, which the file written keeps (``tracks.compression`` is restored)."""
    comp = tracks.compression
    tracks.compression = "none"
    try:
        return v3.pack(tracks)
    finally:
        tracks.compression = comp
