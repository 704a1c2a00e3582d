"""Error-bounded keyframe selection (issue 9): ``geoanim encode --max-error E``.

Instead of a sampling step the user states the largest error they accept; the
encoder picks **common key times for all bones** (per clip) so that the
*decoded* clip stays within the bound on every source frame and joint.  See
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
    what the decoder reads), so rotation quantization is accounted for.

Fit interaction
    SLERP selection -> per-bone metric fit on those keys -> selection with the
    fitted geodesics (a key needed under SLERP may be droppable) -> re-fit on
    the new keys and repair -> the smaller of the two.  The target during
    selection is :data:`SELECTION_MARGIN` · E.

Guarantee
    The chosen keys are packed, the container is decoded at the source rate
    with :func:`geoanim.codec.decode_bytes`, and the error of every frame is
    measured with the evaluator's functions; where it exceeds E a key is
    inserted at the worst frame of each violated segment and the loop repeats.
    The encoder never returns a container that violates the bound: if even
    keys on every frame do not reach it (E below the quantization floor), it
    raises :class:`~geoanim.errors.GeoanimError`.
"""

from __future__ import annotations

import math
import time

import numpy as np

from . import container as ct
from . import geodesic as gd
from . import quaternion as qm
from .errors import GeoanimError
from .evaluate import SHELL_FRACTION, _Source, _virtual_vertices, compare_clips
from .fit import constant_tracks
from .kinematics import forward

__all__ = ["ERROR_METRICS", "parse_max_error", "parse_shell", "Problem", "select_keys",
           "encode_bounded", "frame_errors", "achieved_error", "REPORT_KEY"]

ERROR_METRICS = ("vv", "rot", "pos")
"""``--error-metric`` names."""
REPORT_KEY = {"vv": "vv_max", "rot": "max_rot_deg", "pos": "max_loc"}
"""The :func:`geoanim.evaluate.compare_clips` field that is each metric's maximum."""
UNITS = {"vv": "file units", "rot": "degrees", "pos": "file units"}

SELECTION_MARGIN = 0.97
"""Selection aims at this fraction of E (room for the re-fit and translation quantization)."""
REMOVAL_SWEEPS = 4
VERIFY_ROUNDS = 32
SEL_TOL = 1e-10              # geodesic.log tolerance during selection (radians)
_CHUNK = 1 << 17             # (frames x joints) evaluated per batch (memory bound)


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

def _errors_from(src: _Source, metric, frames, rot_hat, tra_hat, sca_hat):
    """(M,) per-frame maximum error of a reconstruction at source ``frames``.

    The same arithmetic as :func:`geoanim.evaluate._row_metrics`: ``rot`` the
    local angle (degrees) over animated rotations, ``pos`` world joint
    positions, ``vv`` the virtual vertices of :func:`evaluate._virtual_vertices`."""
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
    vv = _virtual_vertices(pos, wrot, lin, src.shell)
    return np.linalg.norm(vv - src.vv[frames], axis=-1).max(axis=(1, 2))


def frame_errors(src: _Source, decoded, metric) -> np.ndarray:
    """(F,) per-frame maximum ``metric`` error of a decoded clip on the source's frame grid."""
    F = src.clip.frames
    if decoded.frames != F or decoded.joints != src.clip.joints:
        raise GeoanimError("the decoded clip does not match the source's frames and joints")
    sca = decoded.scales
    if src.clip.scales is not None and sca is None:
        sca = np.ones(decoded.translations.shape)
    out = np.empty(F)
    step = max(1, _CHUNK // max(1, decoded.joints))
    for a in range(0, F, step):
        fr = np.arange(a, min(F, a + step))
        out[fr] = _errors_from(src, metric, fr, decoded.rotations[fr], decoded.translations[fr],
                               None if sca is None else sca[fr])
    return out


def achieved_error(clip, decoded, metric, shell=None) -> float:
    """The maximum ``metric`` error over all frames, by :func:`geoanim.evaluate.compare_clips`."""
    m = compare_clips(clip, decoded, shell=shell)
    v = m.get(REPORT_KEY[metric])
    return 0.0 if v is None else float(v)


# ---------------------------------------------------------------------------
# the selection problem
# ---------------------------------------------------------------------------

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
        self.src = _Source(clip, shell)
        self.rc = constant_tracks(clip.rotations)
        self.keyed = np.nonzero(~self.rc)[0]
        T = len(self.keyed)
        if T:
            q = clip.rotations[:, self.keyed].reshape(-1, 4)
            idx, n = ct.quantize_quaternions(q, int(bits))
            self.qk = ct.dequantize_quaternions(idx, n, int(bits)).reshape(self.F, T, 4)
        else:
            self.qk = np.zeros((self.F, 0, 4))
        self.evaluations = 0          # frames evaluated (for the report)

    def segment_errors(self, a, b, beta, gamma, side):
        """Worst error of each segment between keys ``a[i] < b[i]`` (frames strictly inside).

        beta, gamma, side: (J,) metrics of the geodesic between the keys.
        Returns ``(err (S,), worst (S,) frame index; -1 for empty segments)``."""
        a = np.asarray(a, dtype=np.int64)
        b = np.asarray(b, dtype=np.int64)
        S = len(a)
        err = np.zeros(S)
        worst = -np.ones(S, dtype=np.int64)
        n = np.maximum(b - a - 1, 0)
        per = max(1, _CHUNK // max(1, self.J))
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
                out[:, sl] = qm.slerp(p[seg][:, sl], q[seg][:, sl], u[:, None])
            gj = np.nonzero(fitted)[0]
            if len(gj):
                B = np.broadcast_to(bk[gj], (S, len(gj)))
                G = np.broadcast_to(gk[gj], (S, len(gj)))
                D = np.broadcast_to(sk[gj], (S, len(gj)))
                pg, qg = p[:, gj], q[:, gj]
                with np.errstate(all="ignore"):
                    v, ok = gd.log(pg, qg, B, G, D, tol=SEL_TOL)
                v = np.asarray(v, dtype=np.float64)
                ok = np.asarray(ok, dtype=bool) & np.all(np.isfinite(v), axis=-1)
                v = np.where(ok[..., None], v, 0.0)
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
        tr = clip.translations
        tra = tr[a][seg] + w * (tr[b][seg] - tr[a][seg])
        sca = None
        if clip.scales is not None:
            sc = clip.scales
            sca = sc[a][seg] + w * (sc[b][seg] - sc[a][seg])
        e = _errors_from(self.src, self.metric, f, rot, tra, sca)
        emax = np.full(S, -np.inf)
        np.maximum.at(emax, seg, e)
        # first frame reaching the maximum of its segment
        hit = e >= emax[seg]
        first = np.full(S, tot, dtype=np.int64)
        np.minimum.at(first, seg[hit], np.nonzero(hit)[0])
        worst = np.where(n > 0, f[np.minimum(first, tot - 1)], -1)
        return np.where(n > 0, emax, 0.0), worst


def _metric_arrays(J, beta=None, gamma=None, side=None):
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
        keys = np.union1d(keys, w)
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
            err, _ = prob.segment_errors(keys[i - 1], keys[i + 1], b, g, s)
            drop = i[err <= target]
            if len(drop):
                keys = np.delete(keys, drop)
                moved = True
        if not moved:
            break
    return keys


def select_keys(prob: Problem, target, beta=None, gamma=None, side=None, *, start=None):
    """Common key frames whose interpolation stays within ``target`` (``prob.metric``).

    prob:   a :class:`Problem`.
    target: the error bound used by the selection (units of the metric).
    beta, gamma, side: (J,) per-bone metrics of the geodesics (default SLERP).
    start:  initial keys (default ``{0, F-1}``).

    Returns ``(keys (K,) int64 sorted, info dict)``.  Translations and scales
    are the unquantized source values between keys (the final verification in
    :func:`encode_bounded` accounts for their quantization).
    """
    F = prob.F
    b, g, s = _metric_arrays(prob.J, beta, gamma, side)
    if F == 1:
        return np.zeros(1, dtype=np.int64), {"rounds": 0}
    keys = np.array([0, F - 1], dtype=np.int64) if start is None else \
        np.union1d(np.asarray(start, dtype=np.int64), [0, F - 1])
    keys, rounds = _insert(prob, keys, target, b, g, s)
    k_ins = len(keys)
    keys = _remove(prob, keys, target, b, g, s)
    info = {"rounds": rounds, "keys_after_insertion": int(k_ins), "method": "insertion"}
    if start is None:
        kr = _remove(prob, _reach(prob, target, b, g, s), target, b, g, s)
        info["keys_insertion"] = int(len(keys))
        info["keys_reach"] = int(len(kr))
        if len(kr) <= len(keys):
            keys, info["method"] = kr, "reach"
    return keys, info


def _reach(prob, target, b, g, s):
    """Greedy farthest reach: from each key, the next key is the farthest frame whose
    segment stays within ``target``; all candidate ends of a key are evaluated in one batch
    (window doubled until a candidate fails or the clip ends)."""
    F = prob.F
    keys = [0]
    a, cap = 0, 8
    while a < F - 1:
        while True:
            hi = min(F - 1, a + cap)
            ends = np.arange(a + 1, hi + 1)
            err, _ = prob.segment_errors(np.full(len(ends), a), ends, b, g, s)
            ok = err <= target
            if ok.all() and hi < F - 1:
                cap *= 2
                continue
            break
        nxt = int(ends[ok].max()) if ok.any() else a + 1
        keys.append(nxt)
        cap = max(8, 2 * (nxt - a))
        a = nxt
    return np.asarray(keys, dtype=np.int64)


# ---------------------------------------------------------------------------
# encoding
# ---------------------------------------------------------------------------

def _fit(clip, kf, bits, interp, objective, progress=None):
    from .codec import _contents
    from .fit import fit_metrics
    c = _contents(clip, kf, bits, interp, objective)
    dec = ct.roundtrip(c)
    return fit_metrics(clip, kf, dec.rotations, dec.translations, dec.scales, rot_const=c.rot_const,
                       objective=objective, interp=interp, progress=progress)


def _pack(clip, kf, bits, interp, objective, b, g, s):
    from .codec import _contents
    c = _contents(clip, kf, bits, interp, objective)
    c.beta, c.gamma, c.side = np.asarray(b, dtype=np.float64), np.asarray(g, dtype=np.float64), \
        np.asarray(s).astype(np.int8)
    return c, ct.pack(c)


def _verify(prob, clip, kf, E, bits, interp, objective, b, g, s):
    """Pack, decode, measure; insert keys until every frame is within E.

    Returns ``(keys, contents, data, decoded clip, per-frame errors, rounds)``."""
    from .codec import decode_bytes
    F = clip.frames
    for rnd in range(VERIFY_ROUNDS):
        c, data = _pack(clip, kf, bits, interp, objective, b, g, s)
        dec = decode_bytes(data, "<encoded>", max_samples=1 << 62)
        e = frame_errors(prob.src, dec, prob.metric)
        bad = e > E
        if not bad.any():
            return kf, c, data, dec, e, rnd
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
        kf = np.union1d(kf, fr[order][first])
    raise GeoanimError(f"--max-error: the verification did not converge in {VERIFY_ROUNDS} rounds")


def encode_bounded(clip, max_error, *, metric="vv", shell=None, objective="hybrid", bits=16,
                   interp="geodesic", progress=None, refit=False, fit=True, metrics=None):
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
    refit : also re-fit the metrics on the keys chosen with the first fit and
        keep whichever needs fewer keys (one more fit; rarely wins, see
        ``docs/max-error.md``).
    fit : False = plain SLERP selection and metrics (the baseline).
    metrics : optional ``(beta (J,), gamma (J,), side (J,))`` to select with instead of
        fitting (e.g. the metrics an earlier encode of the same clip fitted).

    Returns
    -------
    data : the container bytes.
    report : :func:`geoanim.codec.encode_clip`'s report (``keyframes``,
        ``bytes``, ``geodesic``, ``slerp``, ``metrics``, ...) plus
        ``max_error``: ``{metric, bound, bound_rel, shell, achieved,
        achieved_rel, within_bound, selection ("per-clip"),
        keyframes_slerp, keyframes_before_verify, metrics_from, verify_rounds,
        frames_evaluated, candidates}`` (``candidates``: the key sets compared
        before verification, ``{metrics_from, keyframes, bytes}``; the fewest bytes
        wins).  ``achieved`` is the evaluator's maximum
        (:func:`geoanim.evaluate.compare_clips`) over all frames of the decoded
        container at the source rate.
    """
    t0 = time.perf_counter()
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
    target = SELECTION_MARGIN * E
    tick = progress or (lambda done, total: None)
    # 1. SLERP selection (also the baseline)
    kf_s, info_s = select_keys(prob, target)
    tick(1, 5)
    b1 = np.ones(J)
    g1 = np.ones(J)
    s1 = np.zeros(J, dtype=np.int8)
    cands = [(len(kf_s), 0, kf_s, b1, g1, s1, "slerp")]
    if metrics is not None and F > 2 and len(kf_s) < F:
        mb, mg, msd = _metric_arrays(J, *metrics)
        kf_m, _ = select_keys(prob, target, mb, mg, msd)
        cands.append((len(kf_m), 1, kf_m, mb, mg, msd, "given metrics"))
    elif fit and F > 2 and len(kf_s) < F:
        # 2. fit on the SLERP keys, 3. select with the fitted geodesics
        fit1 = _fit(clip, kf_s, bits, interp, objective)
        tick(2, 5)
        kf_1, _ = select_keys(prob, target, fit1.beta, fit1.gamma, fit1.side)
        cands.append((len(kf_1), 1, kf_1, fit1.beta, fit1.gamma, fit1.side, "fit on slerp keys"))
        tick(3, 5)
        # 4. re-fit on the chosen keys, repair (insert where the new metrics exceed the target)
        if refit and len(kf_1) < F:
            fit2 = _fit(clip, kf_1, bits, interp, objective)
            kf_2, _ = _insert(prob, kf_1, target, fit2.beta, fit2.gamma, fit2.side)
            kf_2 = _remove(prob, kf_2, target, fit2.beta, fit2.gamma, fit2.side)
            cands.append((len(kf_2), 2, kf_2, fit2.beta, fit2.gamma, fit2.side, "re-fit on own keys"))
        tick(4, 5)
    # the candidate giving the fewest bytes (then fewest keys, then SLERP first)
    sized = [(len(_pack(clip, x[2], bits, interp, objective, x[3], x[4], x[5])[1]),) + x
             for x in cands]
    _, _, _, kf, b, g, s, origin = min(sized, key=lambda c: (c[0], c[1], c[2]))
    k_before = len(kf)
    # 5. the guarantee: decode and measure, insert keys where the bound is violated
    kf, c, data, dec, e, vrounds = _verify(prob, clip, kf, E, bits, interp, objective, b, g, s)
    achieved = achieved_error(clip, dec, metric, d)
    if achieved > E:            # cannot happen: frame_errors is compare_clips' arithmetic
        raise GeoanimError(f"internal error: achieved {metric} error {achieved:.6g} > {E:.6g}")
    tick(5, 5)
    rep = _report(clip, c, data, dec, kf, bits, interp, objective, b, g, s)
    rep["max_error"] = {
        "metric": metric, "units": UNITS[metric], "bound": E,
        "bound_rel": E / h if metric != "rot" else None,
        "shell": d if metric == "vv" else None,
        "achieved": achieved, "achieved_rel": achieved / h if metric != "rot" else None,
        "within_bound": bool(achieved <= E), "selection": "per-clip",
        "keyframes": int(len(kf)), "keyframes_slerp": int(len(kf_s)),
        "keyframes_before_verify": int(k_before), "metrics_from": origin,
        "verify_rounds": int(vrounds), "frames_evaluated": int(prob.evaluations),
        "candidates": [{"metrics_from": x[7], "keyframes": int(x[1]), "bytes": int(x[0])}
                       for x in sized],
    }
    rep["seconds"] = time.perf_counter() - t0
    return data, rep


def _report(clip, c, data, dec, kf, bits, interp, objective, b, g, s):
    """The fields of :func:`geoanim.codec.encode_clip`'s report for these keys."""
    from .codec import _SIDES, clip_errors, decode_contents
    packed = ct.unpack(data)
    sl = decode_contents(packed, metric=(1.0, 1.0, 0), interp="geodesic", max_samples=1 << 62)
    inb = np.setdiff1d(np.arange(clip.frames), kf)
    J = clip.joints
    names = clip.skeleton.names
    kt = ~c.trans_const
    terr = float(np.max(np.abs(packed.translations[:, kt] - clip.translations[kf][:, kt]))) \
        if kt.any() else 0.0
    serr = 0.0
    if clip.scales is not None and (~c.scale_const).any():
        ks = ~c.scale_const
        serr = float(np.max(np.abs(packed.scales[:, ks] - clip.scales[kf][:, ks])))
    return {
        "bones": J, "frames": clip.frames, "keyframes": int(len(kf)), "bytes": len(data),
        "raw_bytes": clip.frames * J * 40, "fps": float(clip.fps),
        "duration_s": float(clip.duration), "objective": objective, "bits": int(bits),
        "step": None, "rate": None, "interp": interp, "compression": c.stored_compression,
        "geodesic": clip_errors(clip, dec, inb), "slerp": clip_errors(clip, sl, inb),
        "translation_error_max": terr, "scale_error_max": serr,
        "rotation_error_bound_deg": math.degrees(ct.rotation_error_bound(int(bits))),
        "fit": {"bones_fitted": int(np.sum((b != 1.0) | (g != 1.0)))},
        "metrics": [{"name": names[j], "beta": float(b[j]), "gamma": float(g[j]),
                     "side": _SIDES[int(s[j])]} for j in range(J)],
    }


# ---------------------------------------------------------------------------
# per-bone key times: measurement only (docs/max-error.md, "per clip or per bone")
# ---------------------------------------------------------------------------

def _bone_errors(prob, j, a, b, beta, gamma, side, mode, eps):
    """Worst error per segment when only bone ``j`` is interpolated between keys a, b.

    mode ``alone``: the clip's metric with every other bone at the source pose;
    mode ``budget``: bone j's local angle (radians) divided by its budget ``eps[j]``
    (radians per unit of the bound), compared with the bound like the clip's metric."""
    clip = prob.clip
    S = len(a)
    n = np.maximum(b - a - 1, 0)
    tot = int(n.sum())
    if tot == 0:
        return np.zeros(S), -np.ones(S, dtype=np.int64)
    seg = np.repeat(np.arange(S), n)
    start = np.cumsum(n) - n
    f = a[seg] + (np.arange(tot) - start[seg]) + 1
    u = (f - a[seg]) / (b - a)[seg]
    ki = int(np.nonzero(prob.keyed == j)[0][0])
    p, q = prob.qk[a, ki], prob.qk[b, ki]
    q = np.where((np.sum(p * q, axis=-1) < 0)[..., None], -q, q)
    if beta[j] == 1.0 and gamma[j] == 1.0:
        r = qm.slerp(p[seg], q[seg], u)
    else:
        with np.errstate(all="ignore"):
            v, ok = gd.log(p, q, np.full(S, beta[j]), np.full(S, gamma[j]), np.full(S, side[j]),
                           tol=SEL_TOL)
            v = np.where(ok[:, None], v, 0.0)
            r = gd.sample(p[seg], v[seg], np.full(tot, beta[j]), np.full(tot, gamma[j]),
                          np.full(tot, side[j]), u)
        bad = ~ok[seg]
        if bad.any():
            r[bad] = qm.slerp(p[seg][bad], q[seg][bad], u[bad])
    if mode == "budget":
        e = qm.angle(clip.rotations[f, j], r) / eps[j]
    else:
        rot = clip.rotations[f].copy()
        rot[:, j] = r
        sca = None if clip.scales is None else clip.scales[f]
        e = _errors_from(prob.src, prob.metric, f, rot, clip.translations[f], sca)
    emax = np.full(S, -np.inf)
    np.maximum.at(emax, seg, e)
    hit = e >= emax[seg]
    first = np.full(S, tot, dtype=np.int64)
    np.minimum.at(first, seg[hit], np.nonzero(hit)[0])
    return np.where(n > 0, emax, 0.0), np.where(n > 0, f[np.minimum(first, tot - 1)], -1)


def chain_budget(prob) -> np.ndarray:
    """(J,) conservative per-bone angle budgets (radians per unit of the bound) for ``vv``/``pos``:
    a rotation error ``δ_a`` of ancestor ``a`` moves a point ``x`` by at most ``δ_a |x - p_a|``,
    so with ``δ_a <= eps E`` for every bone the error of every point is at most
    ``eps E Σ_a |x - p_a| <= E`` when ``eps = 1 / max_x Σ_{a ∈ chain(x)} |x - p_a|``
    (max over frames and the metric's points).  ``rot``: ``eps = 1`` degree-to-radian."""
    J = prob.J
    if prob.metric == "rot":
        return np.full(J, np.pi / 180.0)
    par = prob.clip.skeleton.parents
    pts = prob.src.vv if prob.metric == "vv" else prob.src.pos[:, :, None, :]   # (F, J, k, 3)
    worst = 0.0
    for j in range(J):
        a, s = j, np.zeros(pts.shape[0])
        while a >= 0:
            s = s + np.linalg.norm(pts[:, j] - prob.src.pos[:, a][:, None, :], axis=-1).max(axis=1)
            a = par[a]
        worst = max(worst, float(s.max()))
    return np.full(J, 1.0 / max(worst, 1e-12))


def per_bone_keys(prob, target, beta=None, gamma=None, side=None, mode="alone"):
    """(J,) key counts of a per-bone greedy selection (insertion then removal), bone by bone.

    mode ``alone``: each bone must keep the clip's metric within ``target`` with every other
    bone exact -- an optimistic estimate (errors of bones on a chain add up);
    mode ``budget``: each bone's local angle within its :func:`chain_budget` share --
    a conservative selection that guarantees the bound for rotations.
    Constant tracks count 1.  Measurement only: the container stores common key times.
    """
    b, g, s = _metric_arrays(prob.J, beta, gamma, side)
    eps = chain_budget(prob) if mode == "budget" else None
    lim = target
    out = np.ones(prob.J, dtype=np.int64)
    F = prob.F
    for j in prob.keyed:
        keys = np.array([0, F - 1], dtype=np.int64)
        a, bb = keys[:-1], keys[1:]
        while len(a):
            err, worst = _bone_errors(prob, j, a, bb, b, g, s, mode, eps)
            bad = err > lim
            if not bad.any():
                break
            w = worst[bad]
            keys = np.union1d(keys, w)
            a, bb = np.concatenate([a[bad], w]), np.concatenate([w, bb[bad]])
        for _ in range(REMOVAL_SWEEPS):
            moved = False
            for parity in (1, 2):
                i = np.arange(parity, len(keys) - 1, 2)
                if len(i) == 0:
                    continue
                err, _ = _bone_errors(prob, j, keys[i - 1], keys[i + 1], b, g, s, mode, eps)
                drop = i[err <= lim]
                if len(drop):
                    keys = np.delete(keys, drop)
                    moved = True
            if not moved:
                break
        out[j] = len(keys)
    return out
