"""Per-bone key times under an error bound: from the common keys, each keyed bone drops keys
of its own while the clip's exact error stays within the target (:func:`per_bone_removal`),
stored as a mask over the common keys (:func:`key_mask_from`, section KMSK).  Used by
:func:`geoanim.encoder.keyselect.encode_bounded`; see ``docs/max-error.md``."""

from __future__ import annotations

import numpy as np

from ..core import geodesic as gd
from ..core import quaternion as qm
from ..core.kinematics import (has_subtree_kernel, has_sweep_kernel, joint_point_errors, subtree_point_errors,
                               subtree_sweep)
from ..metrics import frame_max_errors
from .key_problem import CHUNK, REMOVAL_SWEEPS, SEL_TOL, metric_arrays
from ..core.indices import union

__all__ = ["bone_track", "key_mask_from", "per_bone_removal", "subtrees", "SlerpLogs", "LOG_GAP", "LOG_TABLE"]

LOG_GAP = 8
"""Widest merged segment, in common keys, whose SLERP logarithms :class:`SlerpLogs` computes
ahead (most of the removal passes merge segments at most this wide)."""

LOG_TABLE = 1 << 17
"""Most (segment, bone) logarithms :class:`SlerpLogs` computes ahead (memory)."""


def subtrees(parents):
    """(J,) sorted joint indices of each joint's subtree (itself included)."""
    J = len(parents)
    sub = [[j] for j in range(J)]
    for j in range(J - 1, -1, -1):
        if parents[j] >= 0:
            sub[parents[j]] = sub[parents[j]] + sub[j]
    return [np.array(sorted(s), dtype=np.int64) for s in sub]


def key_mask_from(prob, kf, own):
    """(K, J) bool per-bone key mask over the common keys ``kf`` from ``{joint: keys}``
    (:func:`per_bone_removal`); joints not in ``own`` (constant tracks) keep every key."""
    kf = np.asarray(kf, dtype=np.int64)
    m = np.ones((len(kf), prob.J), dtype=bool)
    for j, kt in own.items():
        m[:, int(j)] = np.isin(kf, kt)
    return m


def bone_track(prob, t, keys, b, g, s, frames):
    """(len(frames), 4) rotation of keyed bone ``t`` interpolated between its own ``keys``
    (quantized values; SLERP or the geodesic of ``(b, g, s)``, the decoder's SLERP fallback)."""
    frames = np.asarray(frames, dtype=np.int64)
    i = np.minimum(np.maximum(np.searchsorted(keys, frames, side="right") - 1, 0), len(keys) - 2)
    ka, kb = keys[i], keys[i + 1]
    u = (frames - ka) / (kb - ka)
    # the key values of the segments used, dequantized once (prob.qk)
    seg, inv = np.unique(i, return_inverse=True)
    kk = union(seg, seg + 1)
    qv = prob.qk[keys[kk], t]
    if b == 1.0 and g == 1.0:
        # qm.slerp(p0, p1, u) with the logarithm taken once per segment (the same values)
        pa = qv[np.searchsorted(kk, seg)]
        v = qm.shortest_log(pa, qv[np.searchsorted(kk, seg + 1)])
        out = qm.mul(pa[inv], qm.from_rotvec(u[:, None] * v[inv]))
    else:
        p0, p1 = qv[np.searchsorted(kk, i)], qv[np.searchsorted(kk, i + 1)]
        p1 = np.where((np.sum(p0 * p1, axis=-1) < 0)[:, None], -p1, p1)
        pa, pb = qv[np.searchsorted(kk, seg)], qv[np.searchsorted(kk, seg + 1)]
        pb = np.where((np.sum(pa * pb, axis=-1) < 0)[:, None], -pb, pb)
        n = len(seg)
        v, ok = gd.log_or_zero(pa, pb, np.full(n, b), np.full(n, g), np.full(n, s), tol=SEL_TOL)
        with np.errstate(all="ignore"):
            out = gd.sample(pa[inv], v[inv], np.full(len(frames), b), np.full(len(frames), g),
                            np.full(len(frames), s), u)
        bad = ~ok[inv]
        if bad.any():
            out[bad] = qm.slerp(p0[bad], p1[bad], u[bad])
    at = frames == ka
    out[at] = qv[np.searchsorted(kk, i[at])]
    return out


def per_bone_removal(prob, keys, target, beta=None, gamma=None, side=None, subtree=True):
    """``(counts (J,), {joint: keys})`` of a **realizable** per-bone selection: from the common ``keys``, each
    keyed bone (root first) drops keys of its own while the clip's error with **every** bone
    interpolated between its own current keys stays within ``target`` (batched removal of
    alternating keys of one bone, whose merged segments are then independent; at most
    :data:`REMOVAL_SWEEPS` sweeps per bone).  Translations keep the common keys.  The result
    satisfies the bound as the per-clip selection does (same target).  Constant tracks count 1.  Used by
    :func:`encode_bounded` for per-bone key times (:func:`key_mask_from`, section KMSK).
    ``subtree``: for ``vv`` / ``pos`` without scales evaluate only the tried bone's subtree
    (:func:`_subtree_removal`, the same decisions); False = every joint (the reference)."""
    b, g, s = metric_arrays(prob.J, beta, gamma, side)
    F = prob.F
    keys = np.asarray(keys, dtype=np.int64)
    allf = np.arange(F)
    rot = np.broadcast_to(prob.clip.rotations[0], (F, prob.J, 4)).copy()
    own = []
    for t, j in enumerate(prob.keyed):
        rot[:, j] = bone_track(prob, t, keys, b[j], g[j], s[j], allf)
        own.append(keys.copy())
    tra = KeyedVectors(prob.tra, keys)
    sca = None if prob.sca is None else KeyedVectors(prob.sca, keys)
    out = np.ones(prob.J, dtype=np.int64)
    if subtree and prob.metric != "rot" and sca is None:
        # world-space metrics without scales: only bone j's subtree is evaluated (ancestors fixed)
        _subtree_removal(prob, own, rot, tra, target, b, g, s)
        for t, j in enumerate(prob.keyed):
            out[j] = len(own[t])
        return out, dict(zip(prob.keyed.tolist(), own))
    for t, j in enumerate(prob.keyed):
        kt = own[t]
        for _ in range(REMOVAL_SWEEPS):
            moved = False
            for parity in (1, 2):
                if len(kt) <= 2:
                    break
                idx = np.arange(parity, len(kt) - 1, 2)
                if len(idx) == 0:
                    continue
                a, c = kt[idx - 1], kt[idx + 1]
                n = c - a - 1
                seg = np.repeat(np.arange(len(idx)), n)
                f = a[seg] + (np.arange(int(n.sum())) - (np.cumsum(n) - n)[seg]) + 1
                merged = np.delete(kt, idx)
                cand = rot[f].copy()
                cand[:, j] = bone_track(prob, t, merged, b[j], g[j], s[j], f)
                e = frame_max_errors(prob.src, prob.metric, f, cand, tra[f], None if sca is None else sca[f])
                prob.evaluations += len(f)
                emax = np.full(len(idx), -np.inf)
                np.maximum.at(emax, seg, e)
                drop = emax <= target
                if drop.any():
                    kt = np.delete(kt, idx[drop])
                    fr = f[drop[seg]]
                    rot[fr, j] = bone_track(prob, t, kt, b[j], g[j], s[j], fr)
                    moved = True
            if not moved:
                break
        own[t] = kt
        out[j] = len(kt)
    return out, dict(zip(prob.keyed.tolist(), own))


class SlerpLogs:
    """The first key ``pa`` and SLERP logarithm ``shortest_log(pa, pc)`` of the merged segments
    the removal passes try, per keyed bone ``t``: :meth:`get` ``(t, a, c) -> (pa (S, 4), lv
    (S, 3))`` for key frames ``a < c`` (common keys, ``prob.qk`` values).  Segments at most
    :data:`LOG_GAP` common keys wide are computed ahead for every bone in one pass (when
    there are at most :data:`LOG_TABLE` of them); the wider segments of a pass are computed
    for its bone alone, or for every bone and kept when each was asked before (bones that keep
    few keys ask the same wide segments); without the table each pass's segments are computed
    for its bone alone.  The values are
    the same (the logarithm works quaternion by quaternion)."""

    def __init__(self, prob, keys):
        self.prob, self.keys = prob, np.asarray(keys, dtype=np.int64)
        K, T = len(self.keys), len(prob.keyed)
        self.row = None
        self.wide = {}                # (a, c) -> row of wpa (n, T, 4) / wlv (n, T, 3), with the table
        self.wpa = self.wlv = None
        self.seen = set()             # the wide segments asked once
        if K > 2 and T and K * (LOG_GAP - 1) * T <= LOG_TABLE:
            ia = np.repeat(np.arange(K), LOG_GAP - 1)
            ic = ia + np.tile(np.arange(2, LOG_GAP + 1), K)
            ok = ic < K
            ia, ic = ia[ok], ic[ok]
            self.row = np.full((K, LOG_GAP + 1), -1, dtype=np.int64)   # [first key, width]
            self.row[ia, ic - ia] = np.arange(len(ia))
            self.pa = prob.qk[self.keys[ia]]                         # (n, T, 4)
            self.lv = qm.shortest_log(self.pa, prob.qk[self.keys[ic]])

    def get(self, t, a, c):
        if self.row is not None:
            ia, ic = np.searchsorted(self.keys, a), np.searchsorted(self.keys, c)
            w = ic - ia
            if w.max() <= LOG_GAP:
                r = self.row[ia, w]
                return self.pa[r, t], self.lv[r, t]
            pairs = list(zip(a.tolist(), c.tolist()))
            new = [x for x in dict.fromkeys(pairs) if x not in self.wide]
            again = [x for x in new if x in self.seen]        # asked before (by another bone)
            self.seen.update(new)
            if len(again) < len(new):                         # not all for every bone yet
                new = []
            if new:
                na, nc = np.array(new).T
                pa = self.prob.qk[na]
                lv = qm.shortest_log(pa, self.prob.qk[nc])
                n0 = len(self.wide)
                self.wide.update((x, n0 + i) for i, x in enumerate(new))
                self.wpa = pa if self.wpa is None else np.concatenate([self.wpa, pa])
                self.wlv = lv if self.wlv is None else np.concatenate([self.wlv, lv])
            if all(x in self.wide for x in pairs):
                r = np.array([self.wide[x] for x in pairs])
                return self.wpa[r, t], self.wlv[r, t]
        pa = self.prob.qk[a, t]
        return pa, qm.shortest_log(pa, self.prob.qk[c, t])


class KeyedVectors:
    """Translations (or scales) interpolated linearly between the common ``keys``, computed
    for the frames asked (``[frames]``, a 1-D int array; memory: never the whole clip): row
    ``f`` is ``v[k_i] + w (v[k_{i+1}] - v[k_i])``, ``w = (f - k_i) / (k_{i+1} - k_i)``, the
    source values ``v[f]`` with fewer than two keys."""

    def __init__(self, values, keys):
        self.values, self.keys = values, np.asarray(keys, dtype=np.int64)

    def __getitem__(self, frames):
        return self.rows(frames)

    def rows(self, frames, joints=None):
        """(len(frames), J or len(joints), 3) values at ``frames`` (of ``joints``)."""
        f = np.asarray(frames, dtype=np.int64)
        keys, v = self.keys, self.values
        jj = slice(None) if joints is None else np.asarray(joints, dtype=np.int64)
        if len(keys) < 2:
            return v[f] if joints is None else v[f[:, None], jj]
        i = np.minimum(np.maximum(np.searchsorted(keys, f, side="right") - 1, 0), len(keys) - 2)
        w = ((f - keys[i]) / (keys[i + 1] - keys[i]))[:, None, None]
        if joints is None:
            a, c = v[keys[i]], v[keys[i + 1]]
        else:
            a, c = v[keys[i][:, None], jj], v[keys[i + 1][:, None], jj]
        return a + w * (c - a)


def _subtree_removal(prob, own, rot, tra, target, b, g, s):
    """:func:`per_bone_removal` for ``vv`` / ``pos`` without scales, the same decisions with
    less work: while bone ``j``'s keys are tried, the joints outside its subtree keep their
    current errors (kept per frame and joint) and its parent's world transform is fixed, so
    only the subtree is evaluated, with the parent's world transform as the root of a
    sub-skeleton (:func:`geoanim.core.kinematics.joint_point_errors`, compiled when built).
    ``own`` (per keyed bone) and ``rot`` (the current reconstruction) are updated in place;
    ``tra`` (:class:`KeyedVectors`) gives the translations of the frames asked.  The parent's
    world transforms are computed once, when its first keyed child is tried (its ancestors'
    keys are final then: bones go root first), and kept while a keyed joint below it is left
    (memory: the transforms of one chain of joints, not of the skeleton)."""
    F, J = prob.F, prob.J
    par = np.asarray(prob.clip.skeleton.parents, dtype=np.int64)
    allf = np.arange(F)
    k = 4 if prob.metric == "vv" else 1
    shell = prob.src.shell
    step = max(1, CHUNK // max(1, J))

    def ref_at(fr, joints):
        if k == 4:
            return prob.src.points(fr, joints)
        return prob.src.positions(fr, joints)[:, :, None, :]

    # the compiled subtree pass reads the source's kept world transforms and the common keys'
    # linear translations (per_bone.KeyedVectors over key_problem.HeldVectors)
    compiled = (prob.use_c and prob.src.kept and has_subtree_kernel()
                and isinstance(tra, KeyedVectors) and hasattr(tra.values, "held"))
    ecur = np.empty((F, J))                                            # current error per joint
    for i0 in range(0, F, step):
        fr = allf[i0:i0 + step]
        ecur[fr] = joint_point_errors(par, rot[fr], tra[fr], None, ref_at(fr, np.arange(J)), shell)
    subs = subtrees(par)
    # every bone starts from the common keys (own[0]): the segments its passes merge are theirs
    logs = SlerpLogs(prob, own[0]) if compiled and has_sweep_kernel() and len(own) else None
    # the last keyed bone below each joint (its world transforms are dropped after that one)
    last_below = np.full(J, -1, dtype=np.int64)
    for t, j in enumerate(prob.keyed):
        x = int(par[j])
        while x >= 0:
            last_below[x] = t
            x = int(par[x])
    world = {}                       # joint -> (positions (F, 3), rotations (F, 4)), see world_of

    def world_of(x):
        """World position and rotation of joint ``x`` over every frame, with the current
        ``rot`` (final for ``x`` and its ancestors when asked): the formulas of
        :func:`geoanim.core.kinematics.forward`, from the parent's kept transforms."""
        if x not in world:
            q = int(par[x])
            wp, wr = np.empty((F, 3)), np.empty((F, 4))
            if q >= 0:
                qp, qr = world_of(q)
            for i0 in range(0, F, step):
                fr = allf[i0:i0 + step]
                tx = tra.rows(fr, [x])[:, 0]
                if q < 0:
                    wp[fr], wr[fr] = tx, rot[fr, x]
                else:
                    wp[fr] = qp[fr] + qm.rotate(qr[fr], tx)
                    wr[fr] = qm.mul(qr[fr], rot[fr, x])
            world[x] = (wp, wr)
        return world[x]

    for t, j in enumerate(prob.keyed):
        j = int(j)
        sub = subs[j]
        p = int(par[j])
        wpos_p, wrot_p = world_of(p) if p >= 0 else (None, None)
        # sub-skeleton: [pseudo-root = parent's world transform] + subtree (remapped parents)
        where = {int(x): i + 1 for i, x in enumerate(sub)}
        spar = np.array([-1] + [where.get(int(par[x]), 0) for x in sub], dtype=np.int64)
        if p < 0:
            spar[1] = -1
        out_mask = np.ones(J, dtype=bool)
        out_mask[sub] = False
        eout = ecur[:, out_mask].max(axis=1) if out_mask.any() else np.zeros(F)

        def sub_state(fr, rj=None):
            rs = np.empty((len(fr), len(sub) + 1, 4))
            ts = np.empty((len(fr), len(sub) + 1, 3))
            if p >= 0:
                rs[:, 0], ts[:, 0] = wrot_p[fr], wpos_p[fr]
            else:
                rs[:, 0], ts[:, 0] = (1.0, 0.0, 0.0, 0.0), 0.0
            rs[:, 1:], ts[:, 1:] = rot[fr[:, None], sub], tra.rows(fr, sub)
            if rj is not None:
                rs[:, 1] = rj
            return rs, ts

        kt = own[t]
        sweep = compiled and b[j] == 1.0 and g[j] == 1.0 and has_sweep_kernel()
        # merged segments (a, c) found over the target: asked again, the answer is the same
        # (during bone j's sweeps what they read does not change: the other joints' rotations,
        # the parent's world transforms and eout), so they are not evaluated again
        over = set()
        for _ in range(REMOVAL_SWEEPS):
            moved = False
            for parity in (1, 2):
                if len(kt) <= 2:
                    break
                idx = np.arange(parity, len(kt) - 1, 2)
                if len(idx) == 0:
                    continue
                a, c = kt[idx - 1], kt[idx + 1]
                if sweep:                                      # the whole pass in one C call
                    ask = np.array([x not in over for x in zip(a.tolist(), c.tolist())], dtype=bool)
                    if not ask.any():
                        continue
                    aa, cc = a[ask], c[ask]
                    pa, lv = logs.get(t, aa, cc)
                    dropped, nev = subtree_sweep(sub, spar, wpos_p, wrot_p, rot, aa, cc, pa, lv, eout, ecur,
                                                 tra.values.values, tra.values.held, tra.keys, prob.src.pos,
                                                 prob.src.wrot, shell, k, target)
                    prob.evaluations += nev
                    over.update(zip(aa[~dropped].tolist(), cc[~dropped].tolist()))
                    drop = np.zeros(len(a), dtype=bool)
                    drop[ask] = dropped
                    if drop.any():
                        kt = np.delete(kt, idx[drop])
                        moved = True
                    continue
                n = c - a - 1
                seg = np.repeat(np.arange(len(idx)), n)
                f = a[seg] + (np.arange(int(n.sum())) - (np.cumsum(n) - n)[seg]) + 1
                merged = np.delete(kt, idx)
                rj = bone_track(prob, t, merged, b[j], g[j], s[j], f)
                if compiled:                                   # one C pass over the frames
                    es = subtree_point_errors(sub, spar, wpos_p, wrot_p, rot, rj, f, tra.values.values,
                                              tra.values.held, tra.keys, prob.src.pos, prob.src.wrot, shell, k)
                else:
                    es = np.empty((len(f), len(sub)))
                    per = max(1, CHUNK // (len(sub) + 1))     # memory: frames x joints per batch
                    for i0 in range(0, len(f), per):
                        fc = f[i0:i0 + per]
                        rs, ts = sub_state(fc, rj[i0:i0 + per])
                        ref = np.empty((len(fc), len(sub) + 1, k, 3))
                        ref[:, 0] = 0.0
                        ref[:, 1:] = ref_at(fc, sub)
                        es[i0:i0 + per] = joint_point_errors(spar, rs, ts, None, ref, shell)[:, 1:]
                prob.evaluations += len(f)
                e = np.maximum(eout[f], es.max(axis=1))
                emax = np.full(len(idx), -np.inf)
                np.maximum.at(emax, seg, e)
                drop = emax <= target
                if drop.any():
                    kt = np.delete(kt, idx[drop])
                    keep = drop[seg]
                    fr = f[keep]
                    rot[fr, j] = rj[keep]
                    ecur[np.ix_(fr, sub)] = es[keep]
                    moved = True
            if not moved:
                break
        own[t] = kt
        for x in [x for x in world if last_below[x] <= t]:       # no keyed bone left below x
            del world[x]
