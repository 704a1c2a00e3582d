"""Per-bone metric fit: choose (beta, gamma, side) for every bone of a clip.

For every bone ``j`` the fit picks the invariant metric ``Z = diag(1, beta,
gamma)`` (left- or right-invariant) whose keyframe-to-keyframe interpolation
minimises an objective over the clip's *in-between* frames (the frames that
are not keys).  See ``docs/codec.md`` for the full description; in short:

Objectives (per bone ``j``, means over the in-between frames ``f``)
    ``rot``     mean local geodesic angle ``angle(q̂_j(f), q_j(f))`` (radians).
    ``pos``     mean world-space position error of the points carried by the
                bone: every joint of ``j``'s subtree below ``j`` and every End
                Site in it.  Bones interact, so the fit goes **from the root
                down**: bone ``j``'s error is computed with its ancestors at
                their already fitted (decoded) interpolation, ``j`` at the
                candidate, and everything below ``j`` at the source pose.
                Decoded translations and scales are used for ``j`` and its
                ancestors.  A bone carrying no point has ``pos = 0``.
    ``hybrid``  ``(rot + pos / height) / 2`` with ``height`` =
                :meth:`Skeleton.height` (unit-free).  The default.

Search
    1. coarse: all bones at once, a log-spaced grid ``{1/20, 1/sqrt(20), 1,
       sqrt(20), 20}²`` on both sides (49 distinct candidates, the first being
       ``beta = gamma = 1`` = SLERP), evaluated on a deterministic subset of
       the in-between frames (at most :data:`COARSE_SEGMENTS` segments, at
       most 3 in-betweens each); winners picked root-down.
    2. refinement: a pattern search in ``(ln beta, ln gamma)`` on the winning
       side (8 neighbours: axes and diagonals), batched over all bones (Jacobi
       style: each bone's context is its ancestors' current choice), the step
       halving after a failed iteration from half the grid spacing, at most
       :data:`REFINE_ITERATIONS` iterations, clamped to ``[1/20, 20]``.
    3. validation on *all* in-between frames with the interpolation the
       decoder uses, root-down: a bone keeps its metric only if its objective
       is strictly below SLERP's (relative margin 1e-9); otherwise it gets
       ``(1, 1, left)``.  Hence, bone by bone, the fitted objective is never
       worse than SLERP's, and ties go to SLERP.

The interpolator is pluggable: ``interp`` names a mode of
:data:`geoanim.interpolation.GEODESIC_MODES` (``"geodesic"``: piecewise
geodesic; ``"smooth"``: the C¹ mode).  :data:`SEGMENT_SAMPLERS` may hold a
fast sampler for the search stages; modes without one are evaluated through
:func:`geoanim.interpolation.interpolate`.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass, field

import numpy as np

from ..core import quaternion as qm
from ..core.kinematics import depths, forward
from ..curves import interpolation as ip
from ..curves.sampling import constant_tracks, sample_rotations, sample_vectors
from ..errors import GeoanimError
from ..core.indices import others, unique

__all__ = ["FitResult", "fit_clip", "fit_on_own_keys", "decoded_key_defaults", "fit_metrics", "bone_objectives", "sample_rotations",
           "sample_vectors", "constant_tracks", "OBJECTIVES", "SEGMENT_SAMPLERS", "BOUNDS",
           "COARSE_GRID"]

OBJECTIVES = ("rot", "pos", "hybrid")
BOUNDS = (1.0 / 20.0, 20.0)
COARSE_GRID = (1.0 / 20.0, 1.0 / math.sqrt(20.0), 1.0, math.sqrt(20.0), 20.0)
"""Coarse values of beta and gamma (log-uniform over :data:`BOUNDS`)."""
COARSE_SEGMENTS = 32
COARSE_PER_SEGMENT = 3
REFINE_ITERATIONS = 6
REFINE_MIN_STEP = 0.04
REFINE_EXPAND = 1.0        # step factor after a successful move (1: keep the step)
MARGIN = 1e-9
VALIDATION_CHUNK = 4096    # in-between frames per objective evaluation in the validation (memory)
FK_CACHE_BYTES = 1 << 27   # validation: source forward kinematics kept between levels (speed)
SEARCH_TOL = 1e-8          # log tolerance (radians) of the search stages
_CHUNK = 1 << 16            # elements per geodesic call (bounds the memory of temporaries)


# ---------------------------------------------------------------------------
# sampling (shared with the decoder)
# ---------------------------------------------------------------------------


def _geodesic_segments(key_frames, key_q, beta, gamma, side, x):
    """Fast piecewise-geodesic sampler for the search: one log per used segment.

    key_q (K, N, 4) hemisphere-aligned; beta, gamma, side (N,); x (M,)
    positions strictly inside segments.  Returns ``(q (M, N, 4), ok (N,))``.
    """
    from ..core import geodesic as gd
    seg, u = ip.segments(np.asarray(key_frames, dtype=np.float64), x)
    useg, inv = np.unique(seg, return_inverse=True)
    K, N = key_q.shape[:2]
    M, S = len(x), len(useg)
    out = np.empty((M, N, 4))
    ok = np.ones(N, dtype=bool)
    step = max(1, _CHUNK // max(M, S, 1))
    for a in range(0, N, step):
        b = min(N, a + step)
        n = b - a
        p = key_q[useg, a:b]
        q = key_q[useg + 1, a:b]
        B = np.broadcast_to(beta[a:b], (S, n))
        G = np.broadcast_to(gamma[a:b], (S, n))
        D = np.broadcast_to(side[a:b], (S, n))
        v, okk = gd.log_or_zero(p, q, B, G, D, tol=SEARCH_TOL)
        ok[a:b] = np.all(okk, axis=0)
        with np.errstate(all="ignore"):
            uu = np.broadcast_to(u[:, None], (M, n))
            out[:, a:b] = gd.sample(p[inv], v[inv], B[inv], G[inv], D[inv], uu)
    return out, ok


SEARCH_THREADS = 2
"""Threads of the search's generic sampler (its column chunks are independent and the C
kernel releases the GIL; the chunks are the same for any thread count, so the values are)."""


def _generic_segments(interp):
    def sampler(key_frames, key_q, beta, gamma, side, x):
        N = key_q.shape[1]
        out = np.empty((len(x), N, 4))
        step = max(1, _CHUNK // max(len(x), key_q.shape[0], 1))

        def one(a):
            b = min(N, a + step)
            out[:, a:b] = sample_rotations(interp, key_frames, key_q[:, a:b], x,
                                           beta[a:b], gamma[a:b], side[a:b])

        starts = list(range(0, N, step))
        nt = min(SEARCH_THREADS, len(starts), os.cpu_count() or 1)
        if nt > 1:
            from concurrent.futures import ThreadPoolExecutor
            with ThreadPoolExecutor(max_workers=nt) as ex:
                for f in [ex.submit(one, a) for a in starts]:
                    f.result()
        else:
            for a in starts:
                one(a)
        return out, np.ones(N, dtype=bool)
    return sampler


SEGMENT_SAMPLERS = {"geodesic": _geodesic_segments}
"""Mode name -> fast sampler ``fn(key_frames, key_q (K, N, 4), beta, gamma, side, x) -> (q (M, N, 4), ok (N,))``
used by the search stages (modes without an entry use :func:`sample_rotations`)."""


def _sampler(interp):
    return SEGMENT_SAMPLERS.get(interp) or _generic_segments(interp)


# ---------------------------------------------------------------------------
# the objective
# ---------------------------------------------------------------------------


def _mat(q):
    return qm.to_matrix(q)


def _source_fk(clip, frames):
    """Source world positions (M, J, 3), world linear maps and local linear maps (M, J, 3, 3)."""
    rot = clip.rotations[frames]
    sc = clip.scales[frames] if clip.scales is not None else None
    pos, wrot, lin = forward(clip.skeleton.parents, rot, clip.translations[frames], sc)
    if lin is None:
        lin = _mat(wrot)
    loc = _mat(rot)
    if sc is not None:
        loc = loc * sc[..., None, :]
    return pos, lin, loc


class Evaluator:
    """Per-bone objective on a fixed set of in-between frames.

    clip:       the source clip.
    frames:     (M,) frame indices (in-between frames).
    t_hat:      (M, J, 3) decoded translations at those frames.
    s_hat:      (M, J, 3) decoded scales, or None.
    kind:       objective name.
    bones:      score only these bones (default all): the subtree data of the
                others is not built (saves memory for long clips).
    """

    def __init__(self, clip, frames, t_hat, s_hat, kind, bones=None, fk=None):
        sk = clip.skeleton
        self.kind = kind
        self.parents = np.asarray(sk.parents)
        self.J = sk.joints
        self.M = len(frames)
        self.q_src = clip.rotations[frames]
        self.height = sk.height()
        self.use_pos = kind in ("pos", "hybrid")
        if not self.use_pos:
            return
        self.t_hat = t_hat
        self.s_hat = s_hat if s_hat is not None else np.ones((self.M, self.J, 3))
        tr = clip.translations[frames]
        pos, lin, loc = fk if fk is not None else _source_fk(clip, frames)
        scored = np.ones(self.J, dtype=bool) if bones is None else np.isin(np.arange(self.J), bones)
        # relative positions z[(a, point)] in a's (post-scale) frame, per joint d:
        # Z[d] (M, n_anc(d), 3), L[d] (M, n_anc(d), 3, 3), over the scored ancestors a
        # of d, parent first
        Z, L, anc = {}, {}, {}
        for d in range(self.J):
            p = self.parents[d]
            if p < 0:
                anc[d] = []
                continue
            zs, ls = [], []
            if scored[p]:
                zs.append(tr[:, d][:, None, :])
                ls.append(loc[:, d][:, None])
            if anc[p]:
                zs.append(Z[p] + np.einsum("mkab,mb->mka", L[p], tr[:, d]))
                ls.append(np.einsum("mkab,mbc->mkac", L[p], loc[:, d]))
            anc[d] = ([p] if scored[p] else []) + anc[p]
            if anc[d]:
                Z[d] = np.concatenate(zs, axis=1)
                L[d] = np.concatenate(ls, axis=1)
        pb, zz, tg = [], [], []
        for d in range(self.J):                      # joints as points
            if anc[d]:
                pb.extend(anc[d])
                zz.append(Z[d])
                tg.append(np.repeat(pos[:, d][:, None], len(anc[d]), axis=1))
        for k, e in enumerate(sk.end_sites):          # End Sites as points
            if e is None:
                continue
            e = np.asarray(e, dtype=np.float64)
            tgt = pos[:, k] + np.einsum("mab,b->ma", lin[:, k], e)
            if scored[k]:
                pb.append(k)
                zz.append(np.broadcast_to(e, (self.M, 1, 3)))
                tg.append(tgt[:, None])
            if anc[k]:
                pb.extend(anc[k])
                zz.append(Z[k] + np.einsum("mkab,b->mka", L[k], e))
                tg.append(np.repeat(tgt[:, None], len(anc[k]), axis=1))
        self.pair_bone = np.asarray(pb, dtype=np.int64)
        P = len(pb)
        self.z = np.concatenate(zz, axis=1) if P else np.zeros((self.M, 0, 3))
        self.target = np.concatenate(tg, axis=1) if P else np.zeros((self.M, 0, 3))
        self.points = np.bincount(self.pair_bone, minlength=self.J)
        order = np.argsort(self.pair_bone, kind="stable")
        self.pair_bone = self.pair_bone[order]
        self.z = np.ascontiguousarray(self.z[:, order])
        self.target = np.ascontiguousarray(self.target[:, order])
        starts = np.searchsorted(self.pair_bone, np.arange(self.J + 1))
        self.pair_slices = [(int(starts[j]), int(starts[j + 1])) for j in range(self.J)]
        # reconstructed context (filled by update_context)
        self.G = np.empty((self.M, self.J, 3, 3))     # parent world linear map
        self.P = np.empty((self.M, self.J, 3))        # joint world position
        self.Lh = np.empty((self.M, self.J, 3, 3))    # joint world linear map

    def _place(self, j):
        """Decoded parent linear map and position of joint ``j`` (parent's must be current)."""
        p = self.parents[j]
        if p < 0:
            self.G[:, j] = np.eye(3)
            self.P[:, j] = self.t_hat[:, j]
        else:
            self.G[:, j] = self.Lh[:, p]
            self.P[:, j] = self.P[:, p] + np.einsum("mab,mb->ma", self.Lh[:, p], self.t_hat[:, j])

    def update_context(self, joints, q_hat):
        """Recompute the decoded world transforms of ``joints`` (ascending order,
        parents first) from their decoded rotations ``q_hat`` (M, J, 4)."""
        if not self.use_pos:
            return
        for j in joints:
            self._place(j)
            self.Lh[:, j] = np.einsum("mab,mbc->mac", self.G[:, j], _mat(q_hat[:, j])) \
                * self.s_hat[:, j][:, None, :]

    def score(self, bones, cand):
        """Objective of candidates ``cand`` (M, len(bones), C, 4) for ``bones``.

        Context (ancestors) must be current.  Returns ``(score, rot, pos)``,
        each (len(bones), C).
        """
        bones = np.asarray(bones, dtype=np.int64)
        nb, C = len(bones), cand.shape[2]
        rot = np.mean(qm.angle(self.q_src[:, bones][:, :, None, :], cand), axis=0) if self.M else \
            np.zeros((nb, C))
        pos = np.zeros((nb, C))
        if self.use_pos and self.M:
            for i, j in enumerate(bones):
                a, b = self.pair_slices[j]
                if b == a:
                    continue
                self._place(j)
                n = b - a
                v = self.z[:, a:b] * self.s_hat[:, j][:, None, :]              # (M, n, 3)
                cstep = max(1, (1 << 18) // (self.M * n))
                for c0 in range(0, C, cstep):
                    c1 = min(C, c0 + cstep)
                    qc = cand[:, i, c0:c1]                                     # (M, c, 4)
                    r = qm.rotate(qc[:, None, :, :], v[:, :, None, :])         # (M, n, c, 3)
                    w = np.einsum("mab,mncb->mnca", self.G[:, j], r) + self.P[:, j][:, None, None, :]
                    e = np.linalg.norm(w - self.target[:, a:b][:, :, None, :], axis=-1)
                    pos[i, c0:c1] = e.mean(axis=(0, 1))
        if self.kind == "rot":
            s = rot
        elif self.kind == "pos":
            s = pos
        else:
            s = 0.5 * (rot + pos / self.height)
        return s, rot, pos


def bone_objectives(clip, key_frames, q_self, q_context, t_hat=None, s_hat=None, *,
                    objective="hybrid"):
    """Per-bone objective of a decoded clip, as the fit defines it (for checks).

    clip:       the source clip.
    key_frames: (K,) key frame indices; the objective averages over the other frames.
    q_self:     (F, J, 4) decoded rotations whose bone-``j`` column is scored.
    q_context:  (F, J, 4) decoded rotations used for ``j``'s ancestors.
    t_hat, s_hat: (F, J, 3) decoded translations / scales (default: the source's).

    Returns ``(score, rot, pos)``, each (J,): bone ``j``'s objective with its
    ancestors from ``q_context``, itself from ``q_self`` and its subtree at
    the source pose.
    """
    if objective not in OBJECTIVES:
        raise GeoanimError(f"unknown objective {objective!r}")
    F, J = clip.frames, clip.joints
    inb = others(F, key_frames)
    th = (clip.translations if t_hat is None else t_hat)[inb]
    sh = None
    if clip.scales is not None or s_hat is not None:
        sh = (clip.scales_or_ones() if s_hat is None else s_hat)[inb]
    qs = np.asarray(q_self)[inb]
    qc = np.asarray(q_context)[inb]
    n = len(inb)
    acc = np.zeros((3, J))
    for c0 in range(0, n, VALIDATION_CHUNK):
        ci = np.arange(c0, min(n, c0 + VALIDATION_CHUNK))
        ev = Evaluator(clip, inb[ci], th[ci], None if sh is None else sh[ci], objective)
        ev.update_context(range(J), qc[ci])
        out = ev.score(np.arange(J), qs[ci][:, :, None, :])
        for k in range(3):
            acc[k] += out[k][:, 0] * len(ci)
    if n:
        acc /= n
    return acc[0], acc[1], acc[2]


# ---------------------------------------------------------------------------
# the fit
# ---------------------------------------------------------------------------

@dataclass
class FitResult:
    """Result of :func:`fit_metrics` / :func:`fit_clip`.

    beta, gamma:  (J,) float64 fitted ratios (1 where SLERP was kept).
    side:         (J,) int8, 0 left, 1 right.
    objective:    the objective name.
    searched:     (J,) bool, bones the search ran on (animated between keys).
    score, score_slerp: (J,) final objective of the fitted metric and of SLERP,
                  on all in-between frames with the decoder's interpolation and
                  the final (fitted) ancestors; ``score <= score_slerp``.
    rot, rot_slerp: (J,) the ``rot`` parts (radians); pos, pos_slerp: (J,)
                  the ``pos`` parts (file units; 0 for ``rot``).
    evaluations:  number of (bone, candidate) evaluations of the search.
    """

    beta: np.ndarray
    gamma: np.ndarray
    side: np.ndarray
    objective: str = "hybrid"
    searched: np.ndarray = None
    score: np.ndarray = None
    score_slerp: np.ndarray = None
    rot: np.ndarray = None
    rot_slerp: np.ndarray = None
    pos: np.ndarray = None
    pos_slerp: np.ndarray = None
    evaluations: int = 0
    info: dict = field(default_factory=dict)


def _snap(logv):
    """exp(logv), with values within 1e-12 of a grid value set to that value exactly."""
    v = np.exp(logv)
    for g in COARSE_GRID:
        v = np.where(np.abs(logv - math.log(g)) < 1e-12, g, v)
    return v


def candidates():
    c = [(1.0, 1.0, 0)]
    for s in (0, 1):
        for b in COARSE_GRID:
            for g in COARSE_GRID:
                if b == 1.0 and g == 1.0:
                    continue
                c.append((b, g, s))
    return np.array([x[0] for x in c]), np.array([x[1] for x in c]), np.array([x[2] for x in c])


def search_frames(key_frames, inb):
    """A deterministic subset of the in-between frames for the search stages."""
    kf = np.asarray(key_frames)
    seg = np.searchsorted(kf, inb, side="right") - 1
    useg = unique(seg)
    if len(useg) > COARSE_SEGMENTS:
        pick = np.floor(np.arange(COARSE_SEGMENTS) * (len(useg) / COARSE_SEGMENTS) + 0.5)
        useg = useg[unique(pick.astype(np.int64).clip(0, len(useg) - 1))]
    out = []
    for s in useg:
        fr = inb[seg == s]
        if len(fr) > COARSE_PER_SEGMENT:
            u = (fr - kf[s]) / (kf[s + 1] - kf[s])
            want = np.arange(1, COARSE_PER_SEGMENT + 1) / (COARSE_PER_SEGMENT + 1)
            fr = unique(fr[np.argmin(np.abs(u[None, :] - want[:, None]), axis=1)])
        out.append(fr)
    return np.concatenate(out) if out else np.zeros(0, dtype=np.int64)


def fit_clip(clip, key_indices, *, objective="hybrid", interp="geodesic", progress=None) -> FitResult:
    """The per-bone fit that ``geoanim encode`` performs, on unquantized keys.

    clip:         the source :class:`~geoanim.clip.Clip`.
    key_indices:  (K,) key frame indices (e.g. from
                  :func:`geoanim.interpolation.keyframe_indices`), strictly
                  increasing, first 0, last F - 1.
    objective:    ``rot``, ``pos`` or ``hybrid``.
    interp:       piecewise interpolation mode (``geodesic``; the smooth mode's fit is
                  :func:`geoanim.encoder.smooth_fit.fit_clip_smooth`).
    progress:     optional ``callable(done, total)``.

    The keys are the clip's own values at ``key_indices`` (encode fits on the
    quantized keys instead).  Returns a :class:`FitResult`; decode the keys
    with ``sample_rotations(interp, key_indices, clip.rotations[key_indices],
    x, r.beta, r.gamma, r.side)``.
    """
    return fit_on_own_keys(fit_metrics, clip, key_indices, objective=objective, interp=interp,
                           progress=progress)


def fit_on_own_keys(metric_fit, clip, key_indices, **options) -> FitResult:
    """``metric_fit(clip, key_frames, key_q, rot_const=, **options)`` (:func:`fit_metrics`
    or :func:`geoanim.encoder.smooth_fit.fit_metrics_smooth`) on the clip's own values at
    ``key_indices``, the exactly constant source tracks held constant."""
    kf = np.asarray(key_indices, dtype=np.int64)
    return metric_fit(clip, kf, clip.rotations[kf], rot_const=constant_tracks(clip.rotations), **options)


def fit_metrics(clip, key_frames, key_q, key_t=None, key_s=None, *, rot_const=None,
                objective="hybrid", interp="geodesic", progress=None,
                keep_samples=False) -> FitResult:
    """Fit (beta, gamma, side) per bone for keys ``key_q`` of ``clip``.

    clip:        source clip (its frames are the targets).
    key_frames:  (K,) key frame indices.
    key_q:       (K, J, 4) key rotations as the decoder will see them.
    key_t, key_s: (K, J, 3) decoded key translations / scales (default: the
                 source values at the keys; ``key_s`` None without scales).
    rot_const:   (J,) bool, joints the decoder treats as constant (not
                 interpolated); default: exactly constant source tracks.
    objective, interp, progress: see :func:`fit_clip`.
    keep_samples: also return, in ``info["samples"]``, the validation's
                 decoded rotations at the in-between frames (what
                 :func:`sample_rotations` gives the decoder at the source
                 rate): ``frames`` (N,), ``final`` (N, J, 4) with the returned
                 metrics and ``slerp`` (N, J, 4) with ``(1, 1, left)``; keyed
                 joints interpolated, the others at their first key.  Lets
                 ``encode`` report errors without decoding again.

    Returns a :class:`FitResult`.  Deterministic.
    """
    prob = FitProblem.of(clip, key_frames, key_q, key_t, key_s, rot_const, objective, interp)
    J = clip.joints
    ticks = _Ticks(progress, 2 + REFINE_ITERATIONS)
    beta = np.ones(J)
    gamma = np.ones(J)
    side = np.zeros(J, dtype=np.int8)
    info = {"coarse_frames": 0, "refine_iterations": 0}
    evaluations = 0
    mv = np.nonzero(prob.moving)[0]
    if len(mv):
        search = _coarse_search(prob, mv, info)
        ticks.step()
        _refine(prob, search, info, ticks)
        evaluations = search.evaluations
        lb, lg, sd = search.lb, search.lg, search.sd
        beta[mv] = _snap(lb)
        gamma[mv] = _snap(lg)
        side[mv] = sd
        # exact 1 for SLERP choices (log/exp round trip)
        slerp_like = (np.abs(lb) < 1e-15) & (np.abs(lg) < 1e-15)
        beta[mv[slerp_like]] = 1.0
        gamma[mv[slerp_like]] = 1.0
        side[mv[slerp_like]] = 0
    ticks.set(ticks.total - 1)
    res = FitResult(beta=beta, gamma=gamma, side=side, objective=objective, searched=prob.moving.copy(),
                    score=np.zeros(J), score_slerp=np.zeros(J), rot=np.zeros(J),
                    rot_slerp=np.zeros(J), pos=np.zeros(J), pos_slerp=np.zeros(J),
                    evaluations=evaluations, info=info)
    if len(prob.inb) and len(prob.kf) >= 2:
        _validate(prob, res, keep_samples)
    ticks.set(ticks.total)
    return res


class _Ticks:
    """Progress of :func:`fit_metrics`: ``progress(done, total)`` after every stage."""

    def __init__(self, progress, total):
        self.progress, self.total, self.done = progress, total, 0

    def step(self):
        self.set(self.done + 1)

    def set(self, done):
        self.done = done
        if self.progress:
            self.progress(self.done, self.total)


def decoded_key_defaults(clip, kf, key_t=None, key_s=None, rot_const=None):
    """``(key_t, key_s, rot_const)`` as the decoder sees them, defaults filled in: the source
    translations / scales at the key frames ``kf`` (``key_s`` None without scales) and the
    exactly constant source tracks (a (J,) bool array)."""
    if key_t is None:
        key_t = clip.translations[kf]
    if key_s is None and clip.scales is not None:
        key_s = clip.scales[kf]
    if rot_const is None:
        rot_const = constant_tracks(clip.rotations)
    return key_t, key_s, np.asarray(rot_const, dtype=bool)


@dataclass
class FitProblem:
    """The inputs of :func:`fit_metrics`, checked and with their defaults filled in.

    ``aligned`` (K, J, 4): the keys normalized and hemisphere-continuous; ``keyed``: the joints
    the decoder interpolates; ``moving`` (J,): keyed joints whose keys change (none when there
    is nothing to fit); ``inb``: the in-between frames; ``levels``: the joints of each tree
    depth; ``sampler``: the search's sampler of the piecewise mode.
    """

    clip: object
    kf: np.ndarray
    key_q: np.ndarray
    key_t: np.ndarray
    key_s: np.ndarray | None
    aligned: np.ndarray
    keyed: np.ndarray
    moving: np.ndarray
    inb: np.ndarray
    lev: np.ndarray
    levels: list
    objective: str
    interp: str
    sampler: object

    @classmethod
    def of(cls, clip, key_frames, key_q, key_t, key_s, rot_const, objective, interp) -> "FitProblem":
        if objective not in OBJECTIVES:
            raise GeoanimError(f"unknown objective {objective!r} (use rot, pos or hybrid)")
        if interp not in ip.GEODESIC_MODES:
            raise GeoanimError(f"unknown interpolation mode {interp!r}")
        if interp == "smooth":
            raise GeoanimError("the smooth mode's metrics are fitted by encoder.smooth_fit.fit_metrics_smooth")
        F, J = clip.frames, clip.joints
        kf = np.asarray(key_frames, dtype=np.int64)
        key_q = np.asarray(key_q, dtype=np.float64)
        key_t, key_s, rot_const = decoded_key_defaults(clip, kf, key_t, key_s, rot_const)
        keyed = np.nonzero(~rot_const)[0]
        inb = others(F, kf)
        aligned = qm.make_continuous(qm.normalize(key_q), axis=0)
        moving = ~rot_const & ~np.all(np.abs(aligned - aligned[:1]) == 0, axis=(0, 2))
        if len(kf) < 2 or len(inb) == 0:
            moving[:] = False
        lev = depths(clip.skeleton.parents)
        levels = [np.nonzero(lev == L)[0] for L in range(int(lev.max()) + 1)] if J else []
        return cls(clip, kf, key_q, key_t, key_s, aligned, keyed, moving, inb, lev, levels,
                   objective, interp, _sampler(interp))


@dataclass
class _Search:
    """State of the search over the moving bones ``mv``: the search frames ``xs``, their
    :class:`Evaluator`, the keys the sampler needs (``skf``, ``sal``), the current decoded
    rotations ``cur`` (M, J, 4), the current metrics (``lb``, ``lg`` log beta / gamma, ``sd``
    side) and every curve sampled so far (``seen``)."""

    mv: np.ndarray
    xs: np.ndarray
    ev: Evaluator
    skf: np.ndarray
    sal: np.ndarray
    cur: np.ndarray
    lb: np.ndarray
    lg: np.ndarray
    sd: np.ndarray
    seen: dict
    evaluations: int


def _coarse_search(prob: FitProblem, mv, info) -> _Search:
    """Every bone of ``mv`` on the coarse grid, all bones at once, root-down: each level
    with its ancestors at their choice (ties and near-ties go to SLERP)."""
    clip, kf, aligned = prob.clip, prob.kf, prob.aligned
    J = clip.joints
    xs = search_frames(kf, prob.inb)
    info["coarse_frames"] = int(len(xs))
    M = len(xs)
    th = sample_vectors(kf, prob.key_t, xs)
    sh = sample_vectors(kf, prob.key_s, xs) if prob.key_s is not None else None
    ev = Evaluator(clip, xs, th, sh, prob.objective)
    cb, cg, cs = candidates()
    C = len(cb)
    nm = len(mv)
    # memory: the piecewise sampler needs only the keys around the search frames
    # (same segments, same arithmetic); the candidates' copies are of those keys only
    skf, sal = kf, aligned
    if prob.sampler is _geodesic_segments:
        sx = np.searchsorted(kf, xs, side="right") - 1
        ku = unique(np.concatenate([sx, sx + 1]))
        skf, sal = kf[ku], aligned[ku]
    Ks = len(skf)
    kq = sal[:, mv][:, :, None, :].repeat(C, axis=2).reshape(Ks, nm * C, 4)
    q, ok = prob.sampler(skf, kq, np.tile(cb, nm), np.tile(cg, nm), np.tile(cs, nm), xs)
    q = q.reshape(M, nm, C, 4)
    ok = ok.reshape(nm, C)
    pos_in_mv = -np.ones(J, dtype=np.int64)
    pos_in_mv[mv] = np.arange(nm)
    cur = aligned[0][None].repeat(M, axis=0)                 # (M, J, 4) constant tracks
    choice = np.zeros(nm, dtype=np.int64)
    for L in prob.levels:
        bl = L[prob.moving[L]]
        if len(bl):
            ii = pos_in_mv[bl]
            s, _, _ = ev.score(bl, q[:, ii])
            s = np.where(ok[ii], s, np.inf)
            s[:, 0] = np.where(np.isfinite(s[:, 0]), s[:, 0], np.inf)
            c = np.argmin(s, axis=1)
            # ties and near-ties go to SLERP (index 0)
            c = np.where(s[np.arange(len(bl)), c] < s[:, 0] * (1.0 - MARGIN), c, 0)
            choice[ii] = c
            cur[:, bl] = q[:, ii, c]
        ev.update_context(L, cur)
    # every sampled curve, by (bone, side, log beta, log gamma): the refinement revisits
    # points (its neighbours after a move, the coarse grid); a curve depends only on its
    # bone's keys and its metric, so a revisited point is not sampled again
    seen = {}
    lcb, lcg = np.round(np.log(cb), 9), np.round(np.log(cg), 9)
    for i in range(nm):
        for c in range(C):
            seen[(int(mv[i]), int(cs[c]), float(lcb[c]), float(lcg[c]))] = (q[:, i, c], bool(ok[i, c]))
    return _Search(mv=mv, xs=xs, ev=ev, skf=skf, sal=sal, cur=cur, lb=np.log(cb[choice]),
                   lg=np.log(cg[choice]), sd=cs[choice].astype(np.int8), seen=seen,
                   evaluations=nm * C)


REFINE_DIRECTIONS = np.array([[1, 0], [-1, 0], [0, 1], [0, -1], [1, 1], [-1, -1], [1, -1], [-1, 1]],
                             dtype=np.float64)
"""Steps (log beta, log gamma) of the refinement's pattern search."""


def _refine(prob: FitProblem, search: _Search, info, ticks):
    """Pattern search in (log beta, log gamma) from the coarse choice, all bones at once: each
    bone moves to its best neighbour when that is lower by the margin, else halves its step."""
    J = prob.clip.joints
    mv, ev, cur, seen = search.mv, search.ev, search.cur, search.seen
    lb, lg, sd = search.lb, search.lg, search.sd
    M = len(search.xs)
    lo, hi = math.log(BOUNDS[0]), math.log(BOUNDS[1])
    h0 = (hi - lo) / (len(COARSE_GRID) - 1) / 2.0
    h = np.full(len(mv), h0)
    dirs = REFINE_DIRECTIONS
    nd = len(dirs)
    for it in range(REFINE_ITERATIONS):
        act = np.nonzero(h >= REFINE_MIN_STEP)[0]
        if len(act) == 0:
            break
        info["refine_iterations"] = it + 1
        ev.update_context(range(J), cur)
        nb_ = np.clip(lb[act, None] + h[act, None] * dirs[None, :, 0], lo, hi)   # (na, nd)
        ng_ = np.clip(lg[act, None] + h[act, None] * dirs[None, :, 1], lo, hi)
        na = len(act)
        keys = [(int(mv[act[i]]), int(sd[act[i]]), float(np.round(nb_[i, k], 9)),
                 float(np.round(ng_[i, k], 9))) for i in range(na) for k in range(nd)]
        new = [t for t, key in enumerate(keys) if key not in seen]
        qn = np.empty((M, na * nd, 4))
        okn = np.empty(na * nd, dtype=bool)
        if new:
            nw = np.asarray(new, dtype=np.int64)
            kq = search.sal[:, mv[act[nw // nd]]]
            qs_, oks_ = prob.sampler(search.skf, kq, np.exp(nb_.reshape(-1)[nw]),
                                     np.exp(ng_.reshape(-1)[nw]), sd[act[nw // nd]], search.xs)
            for t, col in enumerate(new):
                seen[keys[col]] = (qs_[:, t], bool(oks_[t]))
        for t, key in enumerate(keys):
            qn[:, t], okn[t] = seen[key]
        qn = qn.reshape(M, na, nd, 4)
        search.evaluations += na * nd
        cand = np.concatenate([cur[:, mv[act]][:, :, None, :], qn], axis=2)
        s, _, _ = ev.score(mv[act], cand)
        s[:, 1:] = np.where(okn.reshape(na, nd), s[:, 1:], np.inf)
        best = np.argmin(s, axis=1)
        improved = (best > 0) & (s[np.arange(na), best] < s[:, 0] * (1.0 - MARGIN))
        for i in np.nonzero(improved)[0]:
            k = best[i] - 1
            j = act[i]
            lb[j] = nb_[i, k]
            lg[j] = ng_[i, k]
            cur[:, mv[j]] = qn[:, i, k]
        h[act[~improved]] *= 0.5
        h[act[improved]] = np.minimum(h[act[improved]] * REFINE_EXPAND, h0)
        ticks.step()


def _validate(prob: FitProblem, res: FitResult, keep_samples):
    """Validation with the decoder's interpolation, root-down: a bone keeps its fitted metric
    only when it beats ``(1, 1, left)`` by the margin on every in-between frame, its ancestors
    at their final decision; fills the scores of ``res`` (and ``info["samples"]``)."""
    clip, kf, key_q, key_t, key_s = prob.clip, prob.kf, prob.key_q, prob.key_t, prob.key_s
    keyed, inb, interp, objective = prob.keyed, prob.inb, prob.interp, prob.objective
    beta, gamma, side = res.beta, res.gamma, res.side
    J = clip.joints
    # exactly the decoder's call at the source rate: keyed joints, in-between frames
    # memory: only qf and qs span all in-between frames; translations and scales are
    # interpolated chunk by chunk (element-wise the same values)
    xin = inb.astype(np.float64)
    one = np.ones(len(keyed))
    zero = np.zeros(len(keyed), dtype=np.int8)

    def _sampled(b_, g_, s_):
        if len(keyed) == J:
            return sample_rotations(interp, kf, key_q, xin, b_, g_, s_)
        out = prob.aligned[0][None].repeat(len(inb), axis=0)
        if len(keyed):
            out[:, keyed] = sample_rotations(interp, kf, key_q[:, keyed], xin, b_, g_, s_)
        return out

    used = (beta.copy(), gamma.copy(), side.copy())
    qf = _sampled(beta[keyed], gamma[keyed], side[keyed])
    qs = _sampled(one, one, zero)
    n = len(inb)
    chunks = [np.arange(c0, min(n, c0 + VALIDATION_CHUNK)) for c0 in range(0, n, VALIDATION_CHUNK)]
    # the source's forward kinematics of a chunk is the same for every level: kept for
    # as many chunks as FK_CACHE_BYTES allows, recomputed for the others
    fk_cache, budget = {}, FK_CACHE_BYTES
    for Lv, L in enumerate(prob.levels):
        above = np.nonzero(prob.lev < Lv)[0]
        acc = np.zeros((3, len(L), 2))
        for ic, ci in enumerate(chunks):
            # each level's bones with their ancestors' final decisions, frame chunk by chunk
            # (qf holds the final decisions of the levels above: reverted bones are set to qs)
            fr = inb[ci]
            fk = fk_cache.get(ic)
            if fk is None and objective != "rot":
                fk = _source_fk(clip, fr)
                size = sum(a.nbytes for a in fk)
                if size <= budget:
                    fk_cache[ic] = fk
                    budget -= size
            th = sample_vectors(kf, key_t, fr)
            sh = sample_vectors(kf, key_s, fr) if key_s is not None else None
            ev = Evaluator(clip, fr, th, sh, objective, bones=L, fk=fk)
            ev.update_context(above, qf[ci])
            out = ev.score(L, np.stack([qs[ci][:, L], qf[ci][:, L]], axis=2))
            for k in range(3):
                acc[k] += out[k] * len(ci)
        s, r, p = acc / n
        keep = prob.moving[L] & (s[:, 1] < s[:, 0] * (1.0 - MARGIN))
        revert = L[~keep]
        beta[revert] = 1.0
        gamma[revert] = 1.0
        side[revert] = 0
        pick = keep.astype(np.int64)
        idx = np.arange(len(L))
        res.score[L] = s[idx, pick]
        res.rot[L] = r[idx, pick]
        res.pos[L] = p[idx, pick]
        res.score_slerp[L] = s[:, 0]
        res.rot_slerp[L] = r[:, 0]
        res.pos_slerp[L] = p[:, 0]
        qf[:, L[~keep]] = qs[:, L[~keep]]
    if keep_samples:
        # the decoder's rotations at the in-between frames: final metrics, and SLERP.
        # The log solver's iterations depend on the batch, so a bone reverted to SLERP
        # in a batch of fitted bones may differ from qs in the last bits: the decoder's
        # exact call is repeated then (one more pass; none when no fitted bone reverted)
        if not all(np.array_equal(u, v) for u, v in zip(used, (beta, gamma, side))):
            del qf
            qf = _sampled(beta[keyed], gamma[keyed], side[keyed])
        res.info["samples"] = {"frames": inb, "final": qf, "slerp": qs,
                               "metric": (beta.copy(), gamma.copy(), side.copy())}
