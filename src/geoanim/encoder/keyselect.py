"""Error-bounded keyframe selection: ``geoanim encode --max-error E``.

Instead of a sampling step the user states the largest error they accept; the
encoder picks **common key times for all bones** (per clip), then lets each bone
drop common keys of its own (per bone, a KMSK key mask, container version 1.1)
and keeps the smaller file, so that the *decoded* clip stays within the bound on
every source frame and joint.  See
``docs/max-error.md`` for the full description; in short:

Metrics (the evaluator's, :mod:`geoanim.evaluate`, over **all** frames)
    ``vv``   ACL's virtual-vertex error: world displacement of the points at
             ``shell · e_x, e_y, e_z`` of every joint (``shell`` default 2 %
             of :meth:`Skeleton.height`), file units.  The default.
    ``rot``  local geodesic angle of every animated rotation, degrees.
    ``pos``  world joint position error, file units.

Selection (per clip: the error of a frame depends only on the two keys around
it, so segments are independent)
    1. greedy insertion from ``{0, F-1}``: all segments are evaluated at once
       (one batched :func:`geoanim.geodesic.log` per segment and bone, one
       batched ``sample`` per frame, forward kinematics of those frames); every
       segment whose worst frame exceeds the target gets a key at that frame;
       only the split segments are re-evaluated in the next round.
    2. batched removal: keys of alternating parity (never two neighbours) whose
       merged segment stays within the target are dropped, until nothing moves.
    3. greedy farthest reach (each key's candidate successors in one batch), then
       the same removal; the smaller of the two key sets is kept.
    Key values are the smallest-three quantized source rotations (exactly
    what the decoder reads), translations / scales of constant tracks their
    stored value; the quantization of keyed translation tracks is bounded and
    subtracted from the target (:meth:`Problem.target`).

Metrics chosen for the maximum error (:func:`select_metric_aware`)
    SLERP selection -> per-bone metric choice on those keys
    (:func:`choose_metrics`: coordinate descent over the bones, root first,
    among the fit's 49 grid metrics, evaluated in one batch bones x candidates
    x probe segments, the probes being the current segments lengthened by
    :data:`PROBE_EXTEND`; a bone takes the candidate that lets the most probe
    frames be reached within the target while every current segment stays
    within it) -> selection again with those metrics -> repeated while the key
    count drops.  The encoder packs the SLERP and the metric-aware key sets and
    keeps the smaller file.  No candidate key triggers a re-fit.

Per-bone key times (:func:`per_bone_removal`)
    From the common keys each keyed bone, root first, drops keys of its own
    (batched, alternating) while the clip's exact error with every bone
    interpolated between its own keys stays within the same target; stored as a
    mask over the common keys.  Each candidate key set is packed per clip and
    per bone; the smallest file wins (then verified as below).

Guarantee
    The chosen keys are packed, the container is decoded at the source rate
    (the rows of :func:`geoanim.decode.decode_bytes`, a range of frames at a time:
    :class:`~geoanim.encoder.rows.ContainerRows`), and the error of every frame is
    measured with the evaluator's functions; where it exceeds E a key is
    inserted at the worst frame of each violated segment and the loop repeats.
    The encoder never returns a container that violates the bound: if even
    keys on every frame do not reach it (E below the quantization floor), it
    raises :class:`~geoanim.errors.GeoanimError`.  A per-bone container is
    verified the same way by decoding it (:func:`_verify_per_bone`: restoring
    mask bits where a frame exceeds E); if that does not converge, or the result
    is not smaller, the verified per-clip container is written.
"""

from __future__ import annotations

import math
import time

import numpy as np

from ..core import geodesic as gd
from ..core import quaternion as qm
from ..core.kinematics import forward
from ..errors import GeoanimError
from ..format import container as ct
from ..metrics import (ERROR_METRICS, FRAME_CHUNK, REPORT_KEY, SHELL_FRACTION, achieved_error, chunked_errors,
                       frame_errors, frame_errors_of, joint_error_summary_of, shell_points,
                       transform_error_summary)
from .contents import build_contents, encode_report
from .fit import COARSE_GRID, fit_metrics
from .key_problem import SEL_TOL, Problem, metric_arrays, select_keys
from .per_bone import bone_track, key_mask_from, per_bone_removal, subtrees
from .rows import ContainerRows
from ..core.indices import others, union, unique

__all__ = ["error_report", "ERROR_METRICS", "parse_max_error", "parse_shell", "Problem", "select_keys",
           "select_metric_aware", "choose_metrics", "candidate_metrics", "encode_bounded", "select_bounded",
           "frame_errors", "achieved_error", "REPORT_KEY", "per_bone_removal", "key_mask_from",
           "bone_track", "subtrees"]

UNITS = {"vv": "file units", "rot": "degrees", "pos": "file units"}

VERIFY_ROUNDS = 32
PER_BONE = True
"""Try per-bone key times (a KMSK key mask over the common keys, version 1.1) in
:func:`encode_bounded` and keep the smaller verified file (docs/max-error.md)."""
METRIC_CHOICE = False
"""Default of ``encode_bounded(fit=...)``: the metric-aware candidate costs about half of the
encode time and saved 0.1 % of the bytes on the corpus (docs/max-error.md), so it is off."""
PER_BONE_ROUNDS = 24
"""Rounds of the per-bone verification before falling back to the per-clip container."""


# ---------------------------------------------------------------------------
# arguments
# ---------------------------------------------------------------------------

def _number(value, what, height, allow_percent):
    s = str(value).strip() if isinstance(value, str) else value
    pct = False
    if isinstance(s, str) and s.endswith("%"):
        if not allow_percent:
            raise GeoanimError(f"{what} {value!r}: a % value (of the skeleton height) is only "
                               "allowed for the vv and pos metrics")
        pct, s = True, s[:-1].strip()
    try:
        x = float(s)
    except (TypeError, ValueError):
        raise GeoanimError(f"{what} {value!r} is not a number (or a percentage like 2%)") from None
    if not (math.isfinite(x) and x > 0):
        raise GeoanimError(f"{what} {value!r} must be a finite number > 0")
    return x * height / 100.0 if pct else x


def parse_max_error(value, metric="vv", height=1.0) -> float:
    """The bound E from ``--max-error`` (float or string).

    ``vv``, ``pos``: file units, or ``"P%"`` = P percent of ``height``
    (:meth:`Skeleton.height`); ``rot``: degrees (no ``%``).  Must be > 0.
    """
    if metric not in ERROR_METRICS:
        raise GeoanimError(f"unknown error metric {metric!r} (use vv, rot or pos)")
    return _number(value, "--max-error", float(height), metric != "rot")


def parse_shell(value, height) -> float:
    """Virtual-vertex distance: ``None`` -> 2 % of ``height``; a number (file
    units) or ``"P%"`` (percent of ``height``)."""
    if value is None:
        return SHELL_FRACTION * float(height)
    return _number(value, "--shell", float(height), True)


# ---------------------------------------------------------------------------
# per-frame errors (the evaluator's metric functions)
# ---------------------------------------------------------------------------


# ---------------------------------------------------------------------------
# the selection problem
# ---------------------------------------------------------------------------


# ---------------------------------------------------------------------------
# metric choice aimed at the bound (the selection's use of the metric freedom)
# ---------------------------------------------------------------------------

METRIC_ROUNDS = 3
"""Rounds of (choose metrics on the current keys -> select again with them)."""
METRIC_SWEEPS = 2
"""Coordinate-descent sweeps over the bones per metric choice."""
PROBE_EXTEND = (0.0, 0.1, 0.2, 0.35)
"""Probe segments: each current segment ``[k_i, k_{i+1}]`` lengthened by these fractions (>= 1
frame; 0 = the segment itself, which must stay within the target)."""
PROBE_SEGMENTS = 48
"""At most this many probe segments (evenly spread, deterministic) per metric choice."""
_PROBE_ELEMENTS = 1 << 21    # probe frames x keyed bones x candidates in one candidate table (memory)
_PTS_ELEMENTS = 1 << 20      # frames x candidates x subtree points per block of the candidate errors


def candidate_metrics(symmetric=False):
    """The metric candidates of the choice: ``(beta (C,), gamma (C,), side (C,))``.

    The fit's coarse grid (:data:`geoanim.fit.COARSE_GRID` squared, both sides): 49 distinct
    metrics, candidate 0 is ``(1, 1, left)`` = SLERP.  ``symmetric``: only the symmetric tops
    of the grid (``beta == gamma``, ``beta == 1`` or ``gamma == 1``; 25 metrics), the metrics a
    version-3 container stores."""
    c = [(1.0, 1.0, 0)]
    for sd in (0, 1):
        for b in COARSE_GRID:
            for g in COARSE_GRID:
                if symmetric and not (b == g or b == 1.0 or g == 1.0):
                    continue
                if not (b == 1.0 and g == 1.0):
                    c.append((b, g, sd))
    c = np.array(c)
    return c[:, 0].copy(), c[:, 1].copy(), c[:, 2].astype(np.int8)


class _CandidateTable:
    """The interpolated rotation of every keyed bone under every candidate metric on a set
    of segments ``(a[i], b[i])`` (frames strictly inside, possibly a stride of them).

    ``R`` (N, T, C, 4): N in-between frames, T keyed bones (``prob.keyed``), C candidates,
    computed with one batched :func:`geodesic.log` per (segment, bone, candidate) and one
    batched :func:`geodesic.sample`; a failed log falls back to SLERP as the decoder does."""

    def __init__(self, prob, a, b, cands, stride=1):
        self.prob = prob
        cb, cg, cs = cands
        a = np.asarray(a, dtype=np.int64)
        b = np.asarray(b, dtype=np.int64)
        rel = [np.arange(1, max(int(y - x), 1), stride) for x, y in zip(a, b)]
        n = np.array([len(r) for r in rel], dtype=np.int64)
        S = len(a)
        seg = np.repeat(np.arange(S), n)
        off = np.concatenate(rel) if S else np.zeros(0, dtype=np.int64)
        f = a[seg] + off
        u = off / (b - a)[seg]
        self.S, self.n, self.seg, self.f, self.N = S, n, seg, f, len(f)
        T = len(prob.keyed)
        cb, cg, cs = (np.broadcast_to(np.asarray(x), (T, np.shape(x)[-1])) for x in (cb, cg, cs))
        C = cb.shape[1]
        prob.evaluations += self.N * C
        p, q = prob.qk[a], prob.qk[b]
        q = np.where((np.sum(p * q, axis=-1) < 0)[..., None], -q, q)
        sl = qm.slerp(p[seg], q[seg], u[:, None])                       # (N, T, 4)
        R = np.broadcast_to(sl[:, :, None], (self.N, T, C, 4)).copy()
        geo = (cb != 1.0) | (cg != 1.0)                                 # (T, C); SLERP: the decoder's
        ti, ci = np.nonzero(geo)
        if len(ti):
            B, G, D = (np.broadcast_to(x[ti, ci], (S, len(ti))) for x in (cb, cg, cs))
            P, Q = p[:, ti], q[:, ti]
            v, ok = gd.log_or_zero(P, Q, B, G, D, tol=SEL_TOL)
            with np.errstate(all="ignore"):
                r = gd.sample(P[seg], v[seg], B[seg], G[seg], D[seg],
                              np.broadcast_to(u[:, None], (self.N, len(ti))))
            R[:, ti, ci] = np.where(ok[seg][..., None], r, sl[:, ti])
        self.R = R
        w = u[:, None, None]
        tr = prob.tra
        self.tra = tr[a][seg] + w * (tr[b][seg] - tr[a][seg])
        self.sca = None
        if prob.sca is not None:
            sc = prob.sca
            self.sca = sc[a][seg] + w * (sc[b][seg] - sc[a][seg])

    def seg_max(self, e):
        """(N, ...) per-frame values -> (S, ...) maximum per segment (0 for empty segments)."""
        out = np.zeros((self.S,) + e.shape[1:])
        nz = self.n > 0
        if nz.any():
            out[nz] = np.maximum.reduceat(e, (np.cumsum(self.n) - self.n)[nz], axis=0)
        return out

    def state(self, choice):
        """Forward kinematics of the reconstruction with keyed bone ``t`` on candidate
        ``choice[t]``: local and world rotations, positions, the metric's points and their
        per-joint error (N, J)."""
        prob = self.prob
        rot = np.broadcast_to(prob.clip.rotations[0], (self.N, prob.J, 4)).copy()
        ch = np.broadcast_to(np.asarray(choice)[None, :, None, None], (self.N, len(prob.keyed), 1, 4))
        rot[:, prob.keyed] = np.take_along_axis(self.R, ch, axis=2)[:, :, 0]
        pos, wrot, lin = forward(prob.clip.skeleton.parents, rot, self.tra, self.sca)
        st = {"rot": rot, "pos": pos, "wrot": wrot, "lin": lin}
        if prob.metric == "rot":
            e = np.degrees(qm.angle(prob.clip.rotations[self.f], rot))
            st["ej"] = np.where(prob.clip.animated_rotation[None], e, 0.0)
            return st
        if prob.metric == "vv":
            pts, ref = shell_points(pos, wrot, lin, prob.src.shell), prob.src.points(self.f)
        else:
            pts, ref = pos[:, :, None, :].copy(), prob.src.positions(self.f)[:, :, None, :]
        st.update(pts=pts, ref=ref)
        st["ej"] = np.linalg.norm(pts - ref, axis=-1).max(axis=-1)          # (N, J)
        return st

    def joint_errors(self, st, t, subtrees):
        """Per-segment, per-candidate error of the joints whose error depends on keyed bone
        ``t``, every other bone as in ``st``: ``(err (S, C, n), joints (n,), A)``.

        vv / pos: the points of ``t``'s subtree move rigidly about the joint,
        ``x_c = p_j + A_c (x - p_j)`` with ``A_c = L_par Rot(R_c R^-1) L_par^-1``
        (``L_par`` the parent's world linear map; ``A`` (N, C, 3, 3) is returned for
        :meth:`apply`), exact; rot: the bone's own angle (``A`` None)."""
        prob = self.prob
        j = int(prob.keyed[t])
        Rc = self.R[:, t]                                            # (N, C, 4)
        C = Rc.shape[1]
        if prob.metric == "rot":
            if not prob.clip.animated_rotation[j]:
                return np.zeros((self.S, C, 0)), np.zeros(0, dtype=np.int64), None
            e = np.degrees(qm.angle(prob.clip.rotations[self.f, j][:, None], Rc))
            return self.seg_max(e[..., None]), np.array([j]), None
        s = subtrees[j]
        if prob.metric == "pos":
            s = s[s != j]
        if len(s) == 0:
            return np.zeros((self.S, C, 0)), s, None
        par = int(prob.clip.skeleton.parents[j])
        D = qm.mul(Rc, qm.conj(st["rot"][:, j])[:, None])              # local change (N, C, 4)
        pj = st["pos"][:, j]
        lin = st["lin"]
        if lin is None:
            Q = D if par < 0 else qm.mul(qm.mul(st["wrot"][:, par][:, None], D),
                                        qm.conj(st["wrot"][:, par])[:, None])
            A = qm.to_matrix(Q)
        else:
            A = qm.to_matrix(D)
            if par >= 0:
                Lp = lin[:, par]
                with np.errstate(all="ignore"):
                    Li = np.linalg.pinv(Lp)
                A = Lp[:, None] @ A @ Li[:, None]
        k = st["pts"].shape[2]
        n_pts = len(s) * k
        e = np.empty((self.N, C, n_pts))
        step = max(1, _PTS_ELEMENTS // max(1, C * n_pts))
        for i0 in range(0, self.N, step):
            sl = slice(i0, i0 + step)
            m = len(range(*sl.indices(self.N)))
            rel = (st["pts"][sl][:, s] - pj[sl][:, None, None]).reshape(m, n_pts, 3)
            dd = (st["ref"][sl][:, s] - pj[sl][:, None, None]).reshape(m, n_pts, 3)
            if lin is None:
                # |A r - d|^2 = |r|^2 + |d|^2 - 2 <A, d r^T> (A a rotation): one matmul
                outer = (dd[:, :, :, None] * rel[:, :, None, :]).reshape(m, n_pts, 9)
                dot = A[sl].reshape(m, C, 9) @ np.swapaxes(outer, 1, 2)          # (m, C, n_pts)
                base = np.sum(rel * rel, axis=-1) + np.sum(dd * dd, axis=-1)      # (m, n_pts)
                d2 = np.maximum(base[:, None, :] - 2.0 * dot, 0.0)
            else:
                mv = A[sl] @ np.swapaxes(rel, 1, 2)[:, None]                      # (m, C, 3, n_pts)
                d2 = np.sum((mv - np.swapaxes(dd, 1, 2)[:, None]) ** 2, axis=2)
            e[sl] = np.sqrt(np.where(np.isfinite(d2), d2, np.inf))
        e = e.reshape(self.N, C, len(s), k).max(axis=-1)
        return self.seg_max(e), s, A

    def apply(self, st, t, c, A, subtrees):
        """Update ``st`` in place for keyed bone ``t`` switched to candidate ``c`` (``A`` from
        :meth:`joint_errors`): the subtree moves rigidly about the joint (exact, no new
        forward kinematics)."""
        prob = self.prob
        j = int(prob.keyed[t])
        st["rot"][:, j] = self.R[:, t, c]
        if prob.metric == "rot":            # the bone's own angle; world quantities unused
            e = np.degrees(qm.angle(prob.clip.rotations[self.f, j], st["rot"][:, j]))
            st["ej"][:, j] = e if prob.clip.animated_rotation[j] else 0.0
            return
        if A is None:                       # pos, a leaf: only its own world rotation changes
            par = int(prob.clip.skeleton.parents[j])
            st["wrot"][:, j] = st["rot"][:, j] if par < 0 else qm.mul(st["wrot"][:, par], st["rot"][:, j])
            if st["lin"] is not None:
                sc = self.sca[:, j][:, None, :] if self.sca is not None else 1.0
                loc = qm.to_matrix(st["rot"][:, j]) * sc
                st["lin"][:, j] = loc if par < 0 else st["lin"][:, par] @ loc
            return
        s = subtrees[j]
        Ac = A[:, c]                                                     # (N, 3, 3)
        pj = st["pos"][:, j][:, None]
        st["pos"][:, s] = pj + np.einsum("nab,nsb->nsa", Ac, st["pos"][:, s] - pj)
        if st["lin"] is None:
            par = int(prob.clip.skeleton.parents[j])
            wq = st["rot"][:, j] if par < 0 else qm.mul(st["wrot"][:, par], st["rot"][:, j])
            # the world rotations below j: Q W with Q = W_j,new W_j,old^-1
            Q = qm.mul(wq, qm.conj(st["wrot"][:, j]))
            st["wrot"][:, s] = qm.mul(Q[:, None], st["wrot"][:, s])
        else:                   # world rotations are not used with linear maps
            st["lin"][:, s] = Ac[:, None] @ st["lin"][:, s]
        pts = st["pts"][:, s]
        st["pts"][:, s] = pj[:, :, None] + np.einsum("nab,nskb->nska", Ac, pts - pj[:, :, None])
        st["ej"][:, s] = np.linalg.norm(st["pts"][:, s] - st["ref"][:, s], axis=-1).max(axis=-1)


def _probe_segments(prob, keys, ncand):
    """Probe segments for the metric choice: from every current key ``k_i`` (at most
    :data:`PROBE_SEGMENTS` of them, evenly spread) to ``k_{i+1} + x L_i`` for each
    ``x`` in :data:`PROBE_EXTEND` (``L_i = k_{i+1} - k_i``; at least one frame apart),
    and the frame stride that keeps the candidate table within its memory budget.

    Returns ``(a (P*X,), b (P*X,), length L (P,), stride)``, probe ``k*P + i`` = start i, extent k."""
    keys = np.asarray(keys, dtype=np.int64)
    a = keys[:-1]
    L = np.diff(keys)
    if len(a) > PROBE_SEGMENTS:
        pick = unique(np.rint(np.linspace(0, len(a) - 1, PROBE_SEGMENTS)).astype(np.int64))
        a, L = a[pick], L[pick]
    bs = []
    for x in PROBE_EXTEND:
        d = np.rint(x * L).astype(np.int64)
        d = np.maximum(d, 1) if x > 0 else (np.minimum(d, -1) if x < 0 else d)
        bs.append(np.clip(a + L + d, a + 1, prob.F - 1))
    b = np.concatenate(bs)
    aa = np.tile(a, len(PROBE_EXTEND))
    frames = int(np.sum(np.maximum(b - aa - 1, 0)))
    per = _PROBE_ELEMENTS // max(1, len(prob.keyed) * ncand)
    stride = max(1, -(-frames // max(1, per)))
    return aa, b, L, stride


def choose_metrics(prob, keys, target, cands=None, init=None):
    """Per-bone metrics aimed at the **maximum** error, for the key set ``keys``.

    keys:   current key frames (within ``target`` under candidate ``init`` of every bone).
    cands:  ``(beta, gamma, side)``, each (C,) shared by all keyed bones or (T, C) per keyed
            bone (default :func:`candidate_metrics`).
    init:   (T,) starting candidate per keyed bone (default 0).

    Probe segments (:func:`_probe_segments`): from each key to the next one lengthened by
    each fraction of :data:`PROBE_EXTEND` (0: the segment itself).  Coordinate descent over
    the keyed bones, root first, for :data:`METRIC_SWEEPS` sweeps; bone ``t``'s candidates
    are all evaluated at once with every other bone at its current choice (ancestors as
    decoded, exact forward kinematics; :meth:`_CandidateTable.joint_errors`).  A probe is
    *within* when every joint's worst error over its frames is ``<= target``.  Bone ``t``
    takes the candidate that

    1. keeps within every current segment (extent 0) that is within now (hard constraint),
    2. maximises the probe frames reached, ``Σ_i L_i · max{x : probe (i, x) within}``,
    3. then minimises ``Σ_probes Σ_joints log(max(e, target) / target)`` (relative excess,
       0 when within: rewards a bone for bringing any joint closer to the bound, which
       matters where several bones of a chain must change together);

    ties keep the current candidate.
    Returns ``choice (T,)``: candidate index per keyed bone."""
    cands = candidate_metrics() if cands is None else cands
    T = len(prob.keyed)
    choice = np.zeros(T, dtype=np.int64) if init is None else np.array(init, dtype=np.int64)
    if T == 0 or len(keys) < 2:
        return choice
    a, b, L, stride = _probe_segments(prob, keys, int(np.shape(cands[0])[-1]))
    P, X = len(L), len(PROBE_EXTEND)
    ext = np.asarray(PROBE_EXTEND, dtype=np.float64)
    # short segments give the same probe for several extents: evaluate each pair once
    uniq, inv = np.unique(a * prob.F + b, return_inverse=True)
    tab = _CandidateTable(prob, uniq // prob.F, uniq % prob.F, cands, stride)
    sub = subtrees(prob.clip.skeleton.parents)
    st = tab.state(choice)
    J = prob.J
    keep = int(np.nonzero(ext == 0.0)[0][0]) if np.any(ext == 0.0) else None
    for _ in range(METRIC_SWEEPS):
        moved = False
        for t in range(T):                      # keyed bones in index order: parents first
            es, s, A = tab.joint_errors(st, t, sub)
            if len(s) == 0:
                continue
            es = es[inv]                                                      # (P*X, C, n)
            out = np.ones(J, dtype=bool)
            out[s] = False
            eo = tab.seg_max(st["ej"][:, out]).max(axis=1)[inv] if out.any() else np.zeros(len(inv))
            feas = (eo[:, None] <= target) & (es.max(axis=2) <= target)      # (P*X, C)
            feas = feas.reshape(X, P, -1)
            reach = np.where(feas, ext[:, None, None], -np.inf).max(axis=0)    # (P, C)
            reach = np.where(np.isfinite(reach), reach, ext.min() - 0.1)
            gain = (L[:, None] * reach).sum(axis=0)                            # frames reached
            if keep is not None:        # the current segments that are within target stay so
                now = feas[keep, :, choice[t]]
                gain = np.where(np.all(feas[keep] | ~now[:, None], axis=0), gain, -np.inf)
            with np.errstate(divide="ignore", invalid="ignore"):
                cost = np.log(np.maximum(es, target) / target).sum(axis=(0, 2))
            cost = np.where(np.isfinite(cost), cost, np.inf)
            order = np.lexsort((cost, -gain))          # most frames reached, then least excess
            c, cur = int(order[0]), int(choice[t])
            if gain[c] > gain[cur] + 1e-9 or (gain[c] >= gain[cur] - 1e-9 and
                                                cost[c] < cost[cur] - 1e-12 * max(1.0, abs(cost[cur]))):
                choice[t] = c
                moved = True
                tab.apply(st, t, c, A, sub)
        if not moved:
            break
    return choice


def _choice_metrics(prob, choice, cands):
    """(J,) beta, gamma, side of candidate ``choice[t]`` for keyed bone ``t`` (others SLERP);
    ``cands`` (C,) shared or (T, C) per keyed bone."""
    b, g, s = metric_arrays(prob.J)
    T = len(prob.keyed)
    cb, cg, cs = (np.broadcast_to(np.asarray(x), (T, np.shape(x)[-1])) for x in cands)
    t = np.arange(T)
    b[prob.keyed], g[prob.keyed], s[prob.keyed] = cb[t, choice], cg[t, choice], cs[t, choice]
    return b, g, s


def _with_current(prob, m, grid):
    """(T, 1 + C) per keyed bone: its current metric ``m`` (candidate 0), then the grid."""
    T = len(prob.keyed)
    return tuple(np.concatenate([x[prob.keyed][:, None], np.broadcast_to(gx, (T, len(gx)))], axis=1)
                 for x, gx in zip(m, grid))


def select_metric_aware(prob, target, keys=None, progress=None, symmetric=False):
    """Keys and per-bone metrics chosen together (the bound is on the maximum error).

    From ``keys`` (default: the SLERP selection) and SLERP, up to :data:`METRIC_ROUNDS`
    rounds of: :func:`choose_metrics` on the current keys over :func:`candidate_metrics`
    (the current metric first); :func:`select_keys` with the chosen metrics.  A round is kept
    when it needs fewer keys (the next round starts from its keys and metrics); the loop
    stops at the first round that does not.

    Returns ``(keys, (beta, gamma, side) (J,), info)``; the metrics are SLERP if no round
    gained.  ``info["rounds"]``: the key count each round's selection reached.
    ``progress(done, total)``: called after each half round, ``total = 2 * METRIC_ROUNDS``."""
    tick = progress or (lambda done, total: None)
    grid = candidate_metrics(symmetric)
    if keys is None:
        keys, _ = select_keys(prob, target)
    best_k = np.asarray(keys, dtype=np.int64)
    best_m = metric_arrays(prob.J)
    T = len(prob.keyed)
    rounds = []
    for r in range(METRIC_ROUNDS):
        if len(best_k) <= 2 or T == 0:
            break
        zero = np.zeros(T, dtype=np.int64)
        cands = _with_current(prob, best_m, grid)
        m = _choice_metrics(prob, choose_metrics(prob, best_k, target, cands, zero), cands)
        tick(2 * r + 1, 2 * METRIC_ROUNDS)
        if all(np.array_equal(x, y) for x, y in zip(m, best_m)):
            break
        k, _ = select_keys(prob, target, *m)
        tick(2 * r + 2, 2 * METRIC_ROUNDS)
        rounds.append(int(len(k)))
        if len(k) >= len(best_k):
            break
        best_k, best_m = k, m
    info = {"rounds": rounds, "bones_non_slerp": int(np.sum((best_m[0] != 1.0) | (best_m[1] != 1.0)))}
    return best_k, best_m, info


# ---------------------------------------------------------------------------
# encoding
# ---------------------------------------------------------------------------

def _fit(clip, kf, bits, interp, objective, progress=None):
    c = build_contents(clip, kf, bits, interp, objective)
    dec = ct.roundtrip(c)
    return fit_metrics(clip, kf, dec.rotations, dec.translations, dec.scales, rot_const=c.rot_const,
                       objective=objective, interp=interp, progress=progress)


class PackCache(dict):
    """The bytes of the containers one encode packed (see :func:`_packed`), and the
    compression they use (``auto``: the smallest of none, zlib and xz; ``zlib`` is faster
    where the bytes only rank candidates)."""

    def __init__(self, compression="auto"):
        super().__init__()
        self.compression = compression


def _packed(clip, kf, bits, interp, objective, b, g, s, mask=None, cache=None) -> bytes:
    """The bytes of :func:`_pack`.  ``cache``: a :class:`PackCache` of the same encode's
    earlier results (the key is every input that varies; only the bytes are kept, memory), so
    that the candidate comparison and the verification pack (and compress) each distinct
    container once."""
    if cache is None:
        return _pack(clip, kf, bits, interp, objective, b, g, s, mask)[1]
    key = (np.asarray(kf, dtype=np.int64).tobytes(), np.asarray(b, dtype=np.float64).tobytes(),
           np.asarray(g, dtype=np.float64).tobytes(), np.asarray(s).astype(np.int8).tobytes(),
           None if mask is None else np.packbits(np.asarray(mask, dtype=bool)).tobytes() +
           str(np.shape(mask)).encode())
    if key not in cache:
        cache[key] = _pack(clip, kf, bits, interp, objective, b, g, s, mask,
                           compression=cache.compression)[1]
    return cache[key]


def _pack(clip, kf, bits, interp, objective, b, g, s, mask=None, compression="auto"):
    """``(contents, bytes)`` of the geodesic container with keys ``kf``, metrics ``(b, g, s)``
    and per-bone ``mask``."""
    c = build_contents(clip, kf, bits, interp, objective)
    c.beta, c.gamma, c.side = np.asarray(b, dtype=np.float64), np.asarray(g, dtype=np.float64), \
        np.asarray(s).astype(np.int8)
    c.key_mask = mask
    c.compression = compression
    return c, ct.pack(c)


def _per_bone_mask(prob, kf, target, b, g, s):
    """The per-bone key mask over ``kf`` of :func:`per_bone_removal`, run with the source's
    whole world transforms kept (:meth:`geoanim.metrics.Source.keep`), dropped afterwards."""
    prob.src.keep(True)
    try:
        own = per_bone_removal(prob, kf, target, b, g, s)[1]
    finally:
        prob.src.keep(False)
    return key_mask_from(prob, kf, own)


def _chains(parents, metric) -> np.ndarray:
    """(J, J) bool: ``[x, a]`` = bone a's rotation moves joint x's error (a on x's chain,
    x included; ``rot``: only x itself)."""
    J = len(parents)
    out = np.eye(J, dtype=bool)
    if metric != "rot":
        for x in range(J):
            if parents[x] >= 0:
                out[x] |= out[parents[x]]
    return out


def _verify_per_bone(prob, clip, kf, mask, E, bits, interp, objective, b, g, s, cache=None):
    """The per-bone container's guarantee: pack with ``mask``, decode the real container,
    measure every frame; in every common segment with a frame over E, take its worst frame
    and joint x: of the bones on x's chain (the bones whose rotation moves x's error) missing
    one of the segment's two keys, the one with the longest own segment there gets both back
    (once every bone of the chain has both, x's error on that segment is the per-clip
    container's, which the per-clip verification measured within E); repeat.
    The container is decoded (:func:`decoded_rows`) and measured a piece of frames at a time
    (:func:`geoanim.metrics.frame_errors_of`).
    Returns ``(mask, data, errors, rounds, decoded)`` (``decoded``: the :class:`ContainerRows`
    of ``data`` measured) or None when :data:`PER_BONE_ROUNDS` rounds did not reach E (the caller
    keeps the per-clip container)."""
    K = len(kf)
    chains = _chains(clip.skeleton.parents, prob.metric)
    for rnd in range(PER_BONE_ROUNDS):
        data = _packed(clip, kf, bits, interp, objective, b, g, s, mask, cache)
        dec = decoded_rows(data)
        e, bad, ej = frame_errors_of(prob.src, dec, prob.metric, E)
        if not len(bad):
            return mask, data, e, rnd, dec
        seg = np.clip(np.searchsorted(kf, bad, side="right") - 1, 0, K - 2)
        new = mask.copy()
        # per violated common segment: its worst frame and joint; of the bones on that joint's
        # chain missing one of the segment's two keys, the one with the longest own segment
        # around the frame gets both back
        for i in unique(seg):
            rows = np.nonzero(seg == i)[0]
            r, x = np.unravel_index(int(np.argmax(ej[rows])), (len(rows), ej.shape[1]))
            cand = np.nonzero(chains[x] & ~(mask[i] & mask[i + 1]))[0]
            if not len(cand):
                continue
            span = []
            for a in cand:
                lo = i - int(np.argmax(mask[i::-1, a]))                    # own key at or before i
                hi = i + 1 + int(np.argmax(mask[i + 1:, a]))               # own key at or after i+1
                span.append(int(kf[hi] - kf[lo]))
            a = cand[int(np.argmax(span))]
            new[i, a] = new[i + 1, a] = True
        if np.array_equal(new, mask):
            return None
        mask = new
    return None


def decoded_rows(data, metric=None, interp=None) -> ContainerRows:
    """The frames of the version-1 container ``data`` as :func:`geoanim.decode.decode_bytes`
    decodes them at the source rate, a range at a time (:class:`ContainerRows`)."""
    return ContainerRows(ct.unpack(data, "<encoded>"), metric=metric, interp=interp, own=True)


def _verify(prob, clip, kf, E, bits, interp, objective, b, g, s, cache=None):
    """Pack, decode (:func:`decoded_rows`), measure (a piece of frames at a time,
    :func:`geoanim.metrics.frame_errors_of`); insert keys until every frame is within E.

    Returns ``(keys, data, per-frame errors, rounds, decoded)`` (``decoded``: the
    :class:`ContainerRows` of ``data`` measured)."""
    F = clip.frames
    for rnd in range(VERIFY_ROUNDS):
        data = _packed(clip, kf, bits, interp, objective, b, g, s, cache=cache)
        dec = decoded_rows(data)
        e = frame_errors_of(prob.src, dec, prob.metric)
        bad = e > E
        if not bad.any():
            return kf, data, e, rnd, dec
        keyset = np.zeros(F, dtype=bool)
        keyset[kf] = True
        if np.any(bad & keyset) or len(kf) == F:
            worst = float(e[keyset].max())
            raise GeoanimError(
                f"--max-error {E:.6g} ({prob.metric}) cannot be reached with {bits}-bit keys: the "
                f"quantized keys alone err by {worst:.6g}; raise --bits or the bound")
        seg = np.searchsorted(kf, np.nonzero(bad)[0], side="right") - 1
        fr = np.nonzero(bad)[0]
        # worst violated frame of each violated segment
        order = np.lexsort((-e[fr], seg))
        first = np.ones(len(order), dtype=bool)
        first[1:] = seg[order][1:] != seg[order][:-1]
        kf = union(kf, fr[order][first])
    raise GeoanimError(f"--max-error: the verification did not converge in {VERIFY_ROUNDS} rounds")


def encode_bounded(clip, max_error, **options):
    """Encode ``clip`` with the fewest common keys found whose decoded error stays ≤ E:
    ``(data, report)`` of :func:`select_bounded` (the same arguments)."""
    return select_bounded(clip, max_error, **options)[:2]


def select_bounded(clip, max_error, *, metric="vv", shell=None, objective="hybrid", bits=16,
                   interp="geodesic", progress=None, mean_fit=False, fit=None, metrics=None,
                   per_bone=None, symmetric=False, compression="auto", measure=True):
    """Encode ``clip`` with the fewest common keys found whose decoded error stays ≤ E.

    Parameters
    ----------
    clip : the source :class:`~geoanim.clip.Clip`.
    max_error : E, a float or a string (``"2%"`` = 2 % of the skeleton height
        for ``vv``/``pos``); ``vv``/``pos`` in file units, ``rot`` in degrees.
    metric : ``vv`` (default), ``rot`` or ``pos`` (see the module docstring).
    shell : virtual-vertex distance for ``vv``, file units or ``"P%"``
        (default 2 % of the height).
    objective, bits, interp, progress : as :func:`geoanim.codec.encode_clip`
        (``interp`` must be ``geodesic``: the bound is checked segment by segment).
    mean_fit : also select with the metrics of :func:`geoanim.fit.fit_metrics` (the
        mean-error fit) on the SLERP keys as one more candidate (one fit; it never won
        on the corpus, see ``docs/max-error.md``).
    fit : True = also the metric-aware key set (:func:`select_metric_aware`) as a candidate;
        False = plain SLERP selection and metrics; None = :data:`METRIC_CHOICE`.
    per_bone : try per-bone key times (default :data:`PER_BONE`): from the verified common
        keys, :func:`per_bone_removal` drops keys per bone; the container with the key mask
        (section KMSK, version 1.1) is verified by decoding it and kept if smaller.
    metrics : optional ``(beta (J,), gamma (J,), side (J,))`` to select with instead of
        fitting (e.g. the metrics an earlier encode of the same clip fitted).
    symmetric : choose among symmetric-top metrics only (:func:`candidate_metrics`), as a
        version-3 container needs.
    compression : of the containers packed (``auto`` as :func:`geoanim.format.container.pack`;
        ``zlib`` when they only rank key sets, as for version 3).
    measure : measure the written container again over every frame (the report's error
        fields and ``decoded``); False when the caller writes another container from these keys
        and measures that one (version 3): the report then has ``decoded`` None, no error
        fields, and ``achieved`` is the verification loop's own measure.

    Returns
    -------
    data : the container bytes.
    report : :func:`geoanim.codec.encode_clip`'s report (``keyframes``,
        ``bytes``, ``geodesic``, ``slerp``, ``metrics``, ...) plus
        ``max_error``: ``{metric, bound, bound_rel, shell, achieved,
        achieved_rel, within_bound, selection and key_times ("per-clip" or
        "per-bone"), key_tracks ({per-clip, per-bone}), per_bone, bytes_per_clip,
        keyframes_slerp, keyframes_before_verify, metrics_from, verify_rounds,
        frames_evaluated, candidates}`` (``candidates``: the key sets compared
        before verification, ``{metrics_from, keyframes, bytes}``; the fewest bytes
        wins).  ``achieved`` is the evaluator's maximum
        (:func:`geoanim.evaluate.compare_clips`) over all frames of the decoded
        container at the source rate.
    contents : the container as its verification unpacked it
        (:func:`geoanim.format.container.unpack` of ``data``; the rotations a per-bone key mask
        drops are filled in, :func:`geoanim.decode.fill_masked_keys`).
    """
    t0 = time.perf_counter()
    fit = METRIC_CHOICE if fit is None else bool(fit)
    if metric not in ERROR_METRICS:
        raise GeoanimError(f"unknown error metric {metric!r} (use vv, rot or pos)")
    if interp != "geodesic":
        raise GeoanimError(f"--max-error needs --interp geodesic (got {interp!r}): the bound is"
                           " checked segment by segment")
    if objective not in ("rot", "pos", "hybrid"):
        raise GeoanimError(f"unknown objective {objective!r} (use rot, pos or hybrid)")
    if clip.joints < 1:
        raise GeoanimError("the clip has no joints")
    h = clip.skeleton.height()
    E = parse_max_error(max_error, metric, h)
    d = parse_shell(shell, h)
    prob = Problem(clip, metric, d, bits)
    J, F = clip.joints, clip.frames
    target = prob.target(E)
    tick = progress or (lambda done, total: None)
    # progress in percent, weighted by the measured share of each stage (walk.bvh, 1 %):
    # SLERP selection 0-8, metric-aware rounds 8-80, candidate sizes and verification 80-100
    tick(0, 100)
    # 1. SLERP selection (also the baseline)
    kf_s, info_s = select_keys(prob, target)
    tick(8, 100)
    b1, g1, s1 = metric_arrays(J)
    cands = [(len(kf_s), 0, kf_s, b1, g1, s1, "slerp")]
    minfo = None
    if metrics is not None and F > 2 and len(kf_s) < F:
        mb, mg, msd = metric_arrays(J, *metrics)
        kf_m, _ = select_keys(prob, target, mb, mg, msd)
        cands.append((len(kf_m), 1, kf_m, mb, mg, msd, "given metrics"))
    elif fit and F > 2 and len(kf_s) < F:
        # 2.-3. metrics aimed at the maximum error, chosen with the keys (select_metric_aware)
        kf_1, m1, minfo = select_metric_aware(
            prob, target, kf_s, progress=lambda d, t: tick(8 + (72 * d) // t, 100), symmetric=symmetric)
        if minfo["bones_non_slerp"]:
            cands.append((len(kf_1), 1, kf_1, *m1, "max-error choice"))
        tick(80, 100)
        # 4. optional: the mean-error fit (fit.fit_metrics) on the SLERP keys, select with it
        if mean_fit:
            fit1 = _fit(clip, kf_s, bits, interp, objective)
            kf_2, _ = select_keys(prob, target, fit1.beta, fit1.gamma, fit1.side)
            cands.append((len(kf_2), 2, kf_2, fit1.beta, fit1.gamma, fit1.side, "fit on slerp keys"))
    tick(80, 100)
    # from here on the source's world transforms are computed for the frames each measure
    # asks (memory), except during the per-bone removal (_per_bone_mask: many small requests)
    prob.src.keep(False)
    # the candidate giving the fewest bytes (then fewest keys, then SLERP first); with
    # per-bone key times each candidate is also packed with its per-bone key mask
    T = len(prob.keyed)
    use_pb = bool(PER_BONE if per_bone is None else per_bone) and T > 0 and clip.frames > 2
    sized, masks, packs = [], [], PackCache(compression)
    for x in cands:
        n_clip = len(_packed(clip, x[2], bits, interp, objective, x[3], x[4], x[5], cache=packs))
        n_pb, m = None, None
        if use_pb and len(x[2]) > 2:
            m = _per_bone_mask(prob, x[2], target, *x[3:6])
            n_pb = len(_packed(clip, x[2], bits, interp, objective, x[3], x[4], x[5], m, packs))
        sized.append((n_clip if n_pb is None else min(n_clip, n_pb),) + x + (n_clip, n_pb))
        masks.append(m)
    best = min(range(len(sized)), key=lambda i: (sized[i][0], sized[i][1], sized[i][2]))
    _, _, _, kf0, b, g, s, origin, _, n_pb = sized[best]
    k_before = len(kf0)
    tick(85, 100)
    # 5. the guarantee: decode and measure, insert keys where the bound is violated
    kf, data, e, vrounds, rows = _verify(prob, clip, kf0, E, bits, interp, objective, b, g, s, packs)
    # 6. per-bone key times (KMSK), when the candidate's per-bone file was the smaller: from
    # the verified common keys, decode-and-verify the real per-bone container; kept if smaller
    key_times, pb, bytes_per_clip = "per-clip", None, len(data)
    kt_clip = int(len(kf) * T)
    if n_pb is not None and n_pb < sized[best][-2] and len(kf) > 2:
        mask = masks[best]
        if not np.array_equal(kf, kf0):        # the verification added common keys
            mask = _per_bone_mask(prob, kf, target, b, g, s)
        pb = {"key_tracks_before_verify": int(mask[:, prob.keyed].sum()),
              "verify_rounds": None, "key_tracks": None, "bytes": None}
        rows = None                    # memory: the per-bone container is decoded next
        r = _verify_per_bone(prob, clip, kf, mask, E, bits, interp, objective, b, g, s, packs)
        if r is not None:
            pb.update(verify_rounds=int(r[3]), key_tracks=int(r[0][:, prob.keyed].sum()),
                      bytes=len(r[1]))
            if len(r[1]) < len(data):
                _, data, e, _, rows = r
                key_times = "per-bone"
    del packs
    if rows is None:                   # the per-clip container kept after the per-bone one's decode
        rows = decoded_rows(data)
    # the written container, decoded by the decoder's functions (a range of frames at a time),
    # measured again over every frame and joint by the metric's own function (independent of
    # the loop's frame_errors)
    if measure:
        summ = transform_error_summary(clip, rows, d) if metric == "vv" else \
            joint_error_summary_of(prob.src, rows, metric)
        achieved = summ["error_max"]
    else:
        summ, achieved = None, float(np.max(e))
    if achieved > E:            # cannot happen: frame_errors is the same arithmetic
        raise GeoanimError(f"internal error: achieved {metric} error {achieved:.6g} > {E:.6g}")
    tick(100, 100)
    evaluations = int(prob.evaluations)
    rep = _report(clip, data, kf, bits, interp, objective, b, g, s, decoded=measure, rows=rows)
    if summ is not None:
        rep.update(error_report(clip, summ, metric, E, d))
    rep["bounded"] = {
        "metric": metric, "units": UNITS[metric], "bound": E,
        "bound_rel": E / h if metric != "rot" else None,
        "shell": d if metric == "vv" else None,
        "achieved": achieved, "achieved_rel": achieved / h if metric != "rot" else None,
        "within_bound": bool(achieved <= E), "selection": key_times, "key_times": key_times,
        "key_tracks": {"per-clip": kt_clip, "per-bone": None if pb is None else pb["key_tracks"]},
        "per_bone": pb, "bytes_per_clip": int(bytes_per_clip),
        "keyframes": int(len(kf)), "keyframes_slerp": int(len(kf_s)),
        "keyframes_before_verify": int(k_before), "metrics_from": origin,
        "verify_rounds": int(vrounds), "frames_evaluated": evaluations,
        "target": float(target), "metric_rounds": None if minfo is None else minfo["rounds"],
        "candidates": [{"metrics_from": x[7], "keyframes": int(x[1]), "bytes": int(x[8]),
                        "bytes_per_bone": None if x[9] is None else int(x[9])} for x in sized],
    }
    rep["seconds"] = time.perf_counter() - t0
    return data, rep, rows.c


def error_report(clip, summ, metric, bound, shell) -> dict:
    """The report's worst-case error fields: ``error_metric``, ``error_units``, ``max_error``
    (the bound E, or None), ``error_max`` (achieved, the same measure) with ``error_frame`` and
    ``error_joint`` (name) where it occurs, ``error_mean``, ``error_max_rel`` (of the skeleton
    height; None for ``rot``) and ``shell`` (``vv``)."""
    h = float(clip.skeleton.height())
    rel = metric != "rot" and h > 0
    return {"error_metric": metric, "error_units": UNITS[metric],
            "max_error": None if bound is None else float(bound),
            "error_max": float(summ["error_max"]), "error_frame": int(summ["error_frame"]),
            "error_joint": clip.skeleton.names[int(summ["error_joint"])],
            "error_mean": float(summ["error_mean"]),
            "error_max_rel": float(summ["error_max"]) / h if rel else None,
            "shell": float(shell) if metric == "vv" else None}


def _report(clip, data, kf, bits, interp, objective, b, g, s, decoded=True, rows=None):
    """The report of :func:`geoanim.encoder.encode.encode_clip` for these keys (the decoded
    container, unless not ``decoded``, and SLERP of its keys measured a range of frames at a
    time).  ``rows``: the verification's :class:`ContainerRows` of ``data`` (its own metrics),
    which gives the decoded frames again, and SLERP's too when every stored metric is SLERP
    (the same keys and geodesics: the same rows)."""
    packed = ct.unpack(data) if rows is None else rows.c
    inb = others(clip.frames, kf)
    dec = ContainerRows(packed) if rows is None else rows
    slerp_stored = bool(np.all(packed.beta == 1.0) and np.all(packed.gamma == 1.0) and np.all(packed.side == 0))
    # (SLERP's own rows fill the masked keys in a copy when ``rows`` reads ``packed``'s)
    sl = rows if rows is not None and slerp_stored else \
        ContainerRows(packed, (1.0, 1.0, 0), "geodesic", own=rows is None)
    return encode_report(clip, packed, data, kf, bits, interp, objective, step=None, rate=None,
                         decoded=_rows_errors(clip, dec, inb) if decoded else None,
                         slerp=_rows_errors(clip, sl, inb),
                         key_translations=packed.translations, key_scales=packed.scales,
                         beta=b, gamma=g, side=s,
                         fit={"bones_fitted": int(np.sum((b != 1.0) | (g != 1.0)))})


def _rows_errors(clip, rows, frames):
    """:func:`geoanim.metrics.clip_errors` of the decoded frames ``rows`` (a
    :class:`ContainerRows`) over the sorted ``frames``: every frame decoded in order, in
    ranges of at most :data:`geoanim.metrics.FRAME_CHUNK` frames x joints, and the asked
    frames taken."""
    at = [0]
    step = max(1, FRAME_CHUNK // max(1, clip.joints))

    def decoded(i0, i1):
        fr = frames[i0:i1]
        parts = []
        for a in range(at[0], int(fr[-1]) + 1, step):
            b = min(int(fr[-1]) + 1, a + step)
            rot, tr, sc = rows(a, b)
            i = fr[(fr >= a) & (fr < b)] - a
            parts.append((rot[i], tr[i], None if sc is None else sc[i]))
        at[0] = int(fr[-1]) + 1
        return (np.concatenate([p[0] for p in parts]), np.concatenate([p[1] for p in parts]),
                None if parts[0][2] is None else np.concatenate([p[2] for p in parts]))
    return chunked_errors(clip, frames, decoded)
