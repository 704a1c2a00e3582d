"""The key-selection problem under an error bound: the source, the target error and the
per-frame errors of candidate key sets (:class:`Problem`), and the greedy insertion and
removal of keys (:func:`select_keys`) that :mod:`geoanim.encoder.keyselect` builds on."""

from __future__ import annotations

import math

import numpy as np

from ..core import geodesic as gd
from ..core import kinematics as kin
from ..core import quaternion as qm
from ..curves.sampling import constant_tracks
from ..errors import GeoanimError
from ..format import container as ct
from ..metrics import ERROR_METRICS, Source, frame_max_errors
from .contents import vector_const_tolerance
from ..core.indices import union


SELECTION_MARGIN = 1.0
"""Factor on the selection's target (:meth:`Problem.target`; > 1 only to exercise the verification)."""


SCALES_MARGIN = 0.97
"""With scale tracks the target is this fraction of E (room for translation / scale quantization)."""


REMOVAL_SWEEPS = 4


SEL_TOL = 1e-10              # geodesic.log tolerance during selection (radians)


CHUNK = 1 << 17             # (frames x joints) evaluated per batch (memory bound)


SEGMENT_BLOCK = 4096        # segments per call of the compiled segment kernel (memory bound)


class QuantizedKeys:
    """(F, T, 4) key values of the keyed rotations ``rotations[:, keyed]``: their smallest-three
    round trip at ``bits`` (what the decoder reads), stored as the codes (index and three
    components per quaternion, 13 or 7 bytes instead of 32) and dequantized per request:
    ``[frames]``, ``[frames, t]`` or ``[:, t]`` (the values of the whole-array round trip:
    the dequantization works quaternion by quaternion; up to :data:`DEQUANTIZED_KEEP` of them
    are also kept dequantized).  Quantized :data:`QUANT_BLOCK` frames at a time (memory)."""

    def __init__(self, rotations, keyed, bits):
        F, T = rotations.shape[0], len(keyed)
        self.bits, self.shape = int(bits), (F, T, 4)
        self.idx = np.empty((F, T), dtype=np.uint8)
        self.codes = np.empty((F, T, 3), dtype=np.uint32 if self.bits > 16 else np.uint16)
        step = max(1, QUANT_BLOCK // max(1, T))
        for a in range(0, F if T else 0, step):
            q = rotations[a:a + step][:, keyed].reshape(-1, 4)
            i, n = ct.quantize_quaternions(q, self.bits)
            m = len(q) // T
            self.idx[a:a + m] = i.reshape(m, T)
            self.codes[a:a + m] = n.reshape(m, T, 3)
        # small clips: every value dequantized once (the same values; many small requests)
        self.values = self._dequantized(np.s_[:]) if F * T <= DEQUANTIZED_KEEP else None

    def __len__(self):
        return self.shape[0]

    def __getitem__(self, index):
        if self.values is not None:
            out = self.values[index]
            # a new array (integer-array indexing gives one: no second copy)
            return out.copy() if np.may_share_memory(out, self.values) else out
        return self._dequantized(index)

    def _dequantized(self, index):
        i, c = self.idx[index], self.codes[index]
        q = ct.dequantize_quaternions(i.reshape(-1), c.reshape(-1, 3), self.bits)
        return q.reshape(i.shape + (4,))


QUANT_BLOCK = 1 << 16
"""Quaternions quantized per block by :class:`QuantizedKeys`."""

DEQUANTIZED_KEEP = 1 << 18
"""Up to this many quaternions (8 MB), :class:`QuantizedKeys` also keeps them dequantized."""


class HeldVectors:
    """(F, J, 3) translations or scales as the decoder reads them, gathered by frames: the
    ``held`` tracks (stored constant) hold their first value, the others are ``values``.
    ``[frames]`` (1-D int array) or ``[frames[:, None], joints]`` returns the rows (a new
    array);
    nothing of the clip's size is stored (memory)."""

    def __init__(self, values, held):
        self.values = values
        self.held = np.asarray(held, dtype=bool)
        self.shape = values.shape

    def __getitem__(self, index):
        out = self.values[index]                    # fancy indexing: a new array
        if isinstance(index, tuple):
            jj = np.asarray(index[1], dtype=np.int64).reshape(-1)
            h = self.held[jj]
            if h.any():
                out[..., h, :] = self.values[0, jj[h]]
        elif self.held.any():
            out[..., self.held, :] = self.values[0, self.held]
        return out

    def copy(self):
        """The whole (F, J, 3) array."""
        return self[np.arange(self.shape[0])]


class Problem:
    """Source data for fast segment evaluation.

    clip:    the source clip.
    metric:  ``vv``, ``rot`` or ``pos``.
    shell:   virtual-vertex distance (file units; None: 2 % of the height).
    bits:    rotation bits: key values are the smallest-three round trip of
             the source rotations (what the decoder reads), constant tracks exact.
    """

    def __init__(self, clip, metric="vv", shell=None, bits=16):
        if metric not in ERROR_METRICS:
            raise GeoanimError(f"unknown error metric {metric!r} (use vv, rot or pos)")
        self.clip = clip
        self.metric = metric
        self.F, self.J = clip.frames, clip.joints
        self.src = Source(clip, shell)
        self.rc = constant_tracks(clip.rotations)
        self.keyed = np.nonzero(~self.rc)[0]
        self.qk = QuantizedKeys(clip.rotations, self.keyed, int(bits))
        # translations / scales as the decoder reads them: tracks the container stores
        # constant hold their first value; keyed tracks are the source values, their
        # range quantization is bounded by ``vector_slack`` (subtracted from the target)
        tol = vector_const_tolerance(bits)
        tc = constant_tracks(clip.translations, tol, clip.skeleton.height())
        self.tra = HeldVectors(clip.translations, tc)
        self.sca = None
        if clip.scales is not None:
            self.sca = HeldVectors(clip.scales, constant_tracks(clip.scales, tol))
        self.vector_slack = self._vector_slack(tc, bits)
        self.evaluations = 0          # frames of the candidate segments (for the report)
        self.use_c = True             # the compiled segment and subtree kernels where they apply (False: NumPy)

    def _vector_slack(self, tc, bits):
        """Upper bound of the metric error the quantization of the keyed translation tracks
        can add (``vv``/``pos``; ``rot``: 0): a keyed track's component errs by at most
        ``range / (2 (2^tbits - 1))`` on its keys, hence between them (linear interpolation);
        a translation error of joint ``a`` moves the points below it rigidly (no scales), so
        a point's error grows by at most the sum of those bounds along its chain.  With
        scales, ``inf``: the target then keeps the fixed margin :data:`SELECTION_MARGIN`."""
        if self.metric == "rot":
            return 0.0
        if self.clip.scales is not None:
            return math.inf
        tb = ct.translation_bits(int(bits))
        tr = self.clip.translations
        rng = tr.max(axis=0) - tr.min(axis=0)                                  # (J, 3)
        d = np.linalg.norm(rng, axis=-1) / (2.0 * (2.0 ** tb - 1.0))
        d = np.where(tc, 0.0, d) * (1.0 + 1e-6)
        par = self.clip.skeleton.parents
        chain = np.zeros(self.J)
        for j in range(self.J):
            chain[j] = d[j] + (chain[par[j]] if par[j] >= 0 else 0.0)
        return float(chain.max()) if self.J else 0.0

    def target(self, E):
        """The selection's target for the bound E: ``SELECTION_MARGIN (E (1 - 1e-6) - slack)``
        with ``slack`` = :meth:`_vector_slack` (at least ``E / 2``); with scales (slack not
        bounded here) ``SCALES_MARGIN E``.  The verification loop guarantees E in any case."""
        if not math.isfinite(self.vector_slack):
            return SCALES_MARGIN * E
        return SELECTION_MARGIN * max(E * (1.0 - 1e-6) - self.vector_slack, 0.5 * E)

    def segment_errors(self, a, b, beta, gamma, side, limit=None):
        """Worst error of each segment between keys ``a[i] < b[i]`` (frames strictly inside).

        beta, gamma, side: (J,) metrics of the geodesic between the keys.
        limit: for callers that only ask ``err <= limit``: the compiled pass may stop a segment
        at its first frame over ``limit`` (``err`` and ``worst`` are then that frame's).
        Returns ``(err (S,), worst (S,) frame index; -1 for empty segments)``."""
        a = np.asarray(a, dtype=np.int64)
        b = np.asarray(b, dtype=np.int64)
        S = len(a)
        err = np.zeros(S)
        worst = -np.ones(S, dtype=np.int64)
        n = np.maximum(b - a - 1, 0)
        if self._compiled(beta, gamma):
            for i in range(0, S, SEGMENT_BLOCK):
                sl = slice(i, i + SEGMENT_BLOCK)
                err[sl], worst[sl] = self._segments_c(a[sl], b[sl], limit)
            self.evaluations += int(n.sum())
            return err, worst
        per = max(1, CHUNK // max(1, self.J))
        i = 0
        while i < S:
            j, tot = i, 0
            while j < S and (tot == 0 or tot + n[j] <= per):
                tot += n[j]
                j += 1
            if tot:
                e, w = self._chunk(a[i:j], b[i:j], n[i:j], beta, gamma, side)
                err[i:j], worst[i:j] = e, w
            i = j
        return err, worst

    def _compiled(self, beta, gamma) -> bool:
        """Whether :meth:`segment_errors` runs the compiled kernel: SLERP on every keyed
        joint, no scales, a world-space metric, the source's whole world transforms kept
        (:attr:`geoanim.metrics.Source.kept`), the kernel built."""
        if self.metric == "rot" or self.sca is not None or self.clip.scales is not None or not self.use_c \
                or not self.src.kept:
            return False
        k = self.keyed
        return bool(np.all(beta[k] == 1.0) and np.all(gamma[k] == 1.0)) and kin.has_segment_kernel()

    def _segments_c(self, a, b, limit=None):
        """:meth:`_chunk`'s values by :func:`geoanim.core.kinematics.slerp_segment_errors`."""
        p = self.qk[a]
        lv = qm.shortest_log(p, self.qk[b])
        return kin.slerp_segment_errors(self.clip.skeleton.parents, self.keyed, self.clip.rotations[0], p, lv,
                                        self.tra[a], self.tra[b], a, b, self.src.pos, self.src.wrot,
                                        self.src.shell, 4 if self.metric == "vv" else 1, limit)

    def _chunk(self, a, b, n, beta, gamma, side):
        clip = self.clip
        S = len(a)
        tot = int(n.sum())
        seg = np.repeat(np.arange(S), n)
        start = np.cumsum(n) - n
        f = a[seg] + (np.arange(tot) - start[seg]) + 1
        u = (f - a[seg]) / (b - a)[seg]
        self.evaluations += tot
        rot = np.broadcast_to(clip.rotations[0], (tot, self.J, 4)).copy()
        T = len(self.keyed)
        if T:
            p = self.qk[a]                                    # (S, T, 4)
            q = self.qk[b]
            q = np.where((np.sum(p * q, axis=-1) < 0)[..., None], -q, q)
            bk, gk, sk = beta[self.keyed], gamma[self.keyed], side[self.keyed]
            fitted = (bk != 1.0) | (gk != 1.0)
            out = np.empty((tot, T, 4))
            sl = np.nonzero(~fitted)[0]
            if len(sl):
                # qm.slerp with the log taken once per segment (not per frame): same values
                ps = p[:, sl]
                v = qm.to_rotvec(qm.mul(qm.conj(ps), q[:, sl]))              # (S, n, 3)
                out[:, sl] = qm.mul(ps[seg], qm.from_rotvec(u[:, None, None] * v[seg]))
            gj = np.nonzero(fitted)[0]
            if len(gj):
                B = np.broadcast_to(bk[gj], (S, len(gj)))
                G = np.broadcast_to(gk[gj], (S, len(gj)))
                D = np.broadcast_to(sk[gj], (S, len(gj)))
                pg, qg = p[:, gj], q[:, gj]
                v, ok = gd.log_or_zero(pg, qg, B, G, D, tol=SEL_TOL)
                uu = np.broadcast_to(u[:, None], (tot, len(gj)))
                with np.errstate(all="ignore"):
                    r = gd.sample(pg[seg], v[seg], B[seg], G[seg], D[seg], uu)
                bad = ~ok[seg]
                if np.any(bad):             # the decoder's fallback: slerp
                    ti, ji = np.nonzero(bad)
                    r[ti, ji] = qm.slerp(pg[seg[ti], ji], qg[seg[ti], ji], u[ti])
                out[:, gj] = r
            rot[:, self.keyed] = out
        w = u[:, None, None]
        tr = self.tra
        tra = tr[a][seg] + w * (tr[b][seg] - tr[a][seg])
        sca = None
        if self.sca is not None:
            sc = self.sca
            sca = sc[a][seg] + w * (sc[b][seg] - sc[a][seg])
        e = frame_max_errors(self.src, self.metric, f, rot, tra, sca)
        emax = np.full(S, -np.inf)
        np.maximum.at(emax, seg, e)
        # first frame reaching the maximum of its segment
        hit = e >= emax[seg]
        first = np.full(S, tot, dtype=np.int64)
        np.minimum.at(first, seg[hit], np.nonzero(hit)[0])
        worst = np.where(n > 0, f[np.minimum(first, tot - 1)], -1)
        return np.where(n > 0, emax, 0.0), worst


def metric_arrays(J, beta=None, gamma=None, side=None):
    b = np.ones(J) if beta is None else np.asarray(beta, dtype=np.float64)
    g = np.ones(J) if gamma is None else np.asarray(gamma, dtype=np.float64)
    s = np.zeros(J, dtype=np.int8) if side is None else np.asarray(side).astype(np.int8)
    return b, g, s


def _insert(prob, keys, target, b, g, s, check=None):
    """Greedy insertion: split every segment over ``target`` at its worst frame.

    keys: sorted key frames; check: (S,) bool, segments to evaluate (default all).
    Returns ``(keys, rounds)``."""
    keys = np.asarray(keys, dtype=np.int64)
    a, bb = keys[:-1], keys[1:]
    if check is not None:
        a, bb = a[check], bb[check]
    rounds = 0
    while len(a):
        rounds += 1
        err, worst = prob.segment_errors(a, bb, b, g, s)
        bad = err > target
        if not bad.any():
            break
        w = worst[bad]
        keys = union(keys, w)
        a = np.concatenate([a[bad], w])
        bb = np.concatenate([w, bb[bad]])
        o = np.argsort(a, kind="stable")
        a, bb = a[o], bb[o]
    return keys, rounds


def _remove(prob, keys, target, b, g, s):
    """Batched removal: drop keys (alternating parity) whose merged segment stays within target."""
    keys = np.asarray(keys, dtype=np.int64)
    for _ in range(REMOVAL_SWEEPS):
        moved = False
        for parity in (1, 2):
            if len(keys) <= 2:
                break
            i = np.arange(parity, len(keys) - 1, 2)
            if len(i) == 0:
                continue
            err, _ = prob.segment_errors(keys[i - 1], keys[i + 1], b, g, s, limit=target)
            drop = i[err <= target]
            if len(drop):
                keys = np.delete(keys, drop)
                moved = True
        if not moved:
            break
    return keys


SELECT_METHODS = ("reach",)
"""Selections :func:`select_keys` runs from ``{0, F-1}`` (the smallest result is kept):
``"reach"`` (farthest reach, then removal) and/or ``"insertion"`` (greedy insertion, then
removal).  The reach needed no more keys than the insertion on every corpus BVH clip at 1 %,
0.1 % and 0.03 % of the height (45 of 45, 600-frame windows; fewer on 27), so the insertion
is not run by default (``docs/max-error.md``)."""


def select_keys(prob: Problem, target, beta=None, gamma=None, side=None, *, start=None,
                methods=None):
    """Common key frames whose interpolation stays within ``target`` (``prob.metric``).

    prob:   a :class:`Problem`.
    target: the error bound used by the selection (units of the metric).
    beta, gamma, side: (J,) per-bone metrics of the geodesics (default SLERP).
    start:  initial keys (default ``{0, F-1}``).

    methods: selections run from ``{0, F-1}`` (default :data:`SELECT_METHODS`); with
            ``start`` the insertion from those keys.

    Returns ``(keys (K,) int64 sorted, info dict)``.  Translations and scales
    are the unquantized source values between keys (the final verification in
    :func:`encode_bounded` accounts for their quantization).
    """
    F = prob.F
    b, g, s = metric_arrays(prob.J, beta, gamma, side)
    if F == 1:
        return np.zeros(1, dtype=np.int64), {"rounds": 0}
    methods = SELECT_METHODS if methods is None else tuple(methods)
    if start is not None or "insertion" in methods or "reach" not in methods:
        keys = np.array([0, F - 1], dtype=np.int64) if start is None else \
            union(np.asarray(start, dtype=np.int64), [0, F - 1])
        keys, rounds = _insert(prob, keys, target, b, g, s)
        k_ins = len(keys)
        keys = _remove(prob, keys, target, b, g, s)
        info = {"rounds": rounds, "keys_after_insertion": int(k_ins), "method": "insertion",
                "keys_insertion": int(len(keys))}
    else:
        keys, info = None, {"rounds": 0}
    if start is None and "reach" in methods:
        kr = _remove(prob, reach(prob, target, b, g, s), target, b, g, s)
        info["keys_reach"] = int(len(kr))
        if keys is None or len(kr) <= len(keys):
            keys, info["method"] = kr, "reach"
    return keys, info


REACH_WINDOW = 8
"""Smallest candidate window of :func:`reach` (ends ``a+1 .. a+REACH_WINDOW``)."""
REACH_BLOCK = 256
"""Most starts whose smallest windows :func:`reach` evaluates in one batch."""
REACH_FIRST_BLOCK = 8
"""Starts of :func:`reach`'s first batch of smallest windows (each next batch twice as many,
up to :data:`REACH_BLOCK`)."""


def reach(prob, target, b, g, s):
    """Greedy farthest reach: from each key, the next key is the farthest frame whose
    segment stays within ``target`` among the candidate ends ``a+1 .. a+cap``; the window
    ``cap`` starts at ``max(8, 2 × the previous step)`` and doubles while every candidate is
    within and the clip goes on.  The candidate ends of a key are evaluated in one batch per
    window, a doubled window only its ends past the smaller one's (all within); the smallest
    windows (``cap = 8``, where keys are dense) of :data:`REACH_BLOCK`
    consecutive starts are evaluated together ahead of need, from :data:`REACH_FIRST_BLOCK`
    starts doubling to :data:`REACH_BLOCK` as they are used (the same segments, so the same
    keys, with far fewer batches where keys are dense, few wasted where they are not)."""
    F = prob.F
    W = REACH_WINDOW
    keys = [0]
    a, cap = 0, W
    pre = [0, 0, None]                # the batch evaluated last: first start, starts, ok (n, W)
    block = [REACH_FIRST_BLOCK]

    def window_ok(a):
        if not pre[0] <= a < pre[0] + pre[1]:
            starts = np.arange(a, min(F - 1, a + block[0]))
            block[0] = min(REACH_BLOCK, 2 * block[0])
            A = np.repeat(starts, W)
            B = A + np.tile(np.arange(1, W + 1), len(starts))
            valid = B <= F - 1
            err, _ = prob.segment_errors(A[valid], B[valid], b, g, s, limit=target)
            okm = np.zeros(len(A), dtype=bool)
            okm[valid] = err <= target
            pre[:] = [a, len(starts), okm.reshape(len(starts), W)]
        s0, _, okm = pre
        return okm[a - s0, :min(F - 1, a + W) - a]

    while a < F - 1:
        known = 0                  # the ends a+1 .. a+known are within (a smaller window's)
        if cap == W:
            ok = window_ok(a)
            hi = min(F - 1, a + W)
            if not (ok.all() and hi < F - 1):
                ends = np.arange(a + 1, hi + 1)
                nxt = int(ends[ok].max()) if ok.any() else a + 1
                keys.append(nxt)
                cap = max(W, 2 * (nxt - a))
                a = nxt
                continue
            known = W
            cap *= 2
        while True:
            # a doubled window evaluates its new ends only (the segments of the others, and
            # so their errors, are those of the smaller window, all within)
            hi = min(F - 1, a + cap)
            ends = np.arange(a + 1 + known, hi + 1)
            err, _ = prob.segment_errors(np.full(len(ends), a), ends, b, g, s, limit=target)
            ok = err <= target
            if ok.all() and hi < F - 1:
                known = hi - a
                cap *= 2
                continue
            break
        nxt = int(ends[ok].max()) if ok.any() else (a + known if known else a + 1)
        keys.append(nxt)
        cap = max(W, 2 * (nxt - a))
        a = nxt
    return np.asarray(keys, dtype=np.int64)
