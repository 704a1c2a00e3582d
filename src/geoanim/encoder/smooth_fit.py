"""The smooth mode's encoder choices: the per-bone metric search on the fitted-rate curve
(:func:`search_metrics`) and the per-bone choice of key-rate rule, velocity scale, metric and
stored rate offsets judged in the decoded pose (:func:`fit_clip_scale`); the smooth rows of
``geoanim eval`` (:func:`fixed_rows`, :func:`fitted_rows`).  The curve itself is
:mod:`geoanim.curves.smooth`."""

from __future__ import annotations


import numpy as np

from ..core import quaternion as qm
from ..core.kinematics import depths, linear_forward, update_linear_forward
from ..curves.keys import finish_segments
from ..curves.sampling import constant_tracks, sample_vectors
from ..curves.smooth import (dequantize_rate_offsets, fit_rate_offsets, prepare, quantize_rate_offsets,
                             scale_array, smooth_interpolate)
from ..errors import GeoanimError
from .fit import MARGIN, FitResult, candidates, fit_on_own_keys, search_frames


RATE_SEARCH_ELEMENTS = 1 << 21
"""Frames x columns per batch of :func:`search_metrics` (memory)."""


def _rate_errors(kf, key_q, frames, target, jidx, b, g, sd):
    """Mean local angle (N,) of the rule-2 curve of joint ``jidx[i]`` with metric
    ``(b[i], g[i], sd[i])``, its offsets fitted on ``frames`` and evaluated there
    (inf where the metric failed and the curve fell back to beta = gamma = 1)."""
    N = len(jidx)
    M = max(1, len(frames))
    step = max(1, RATE_SEARCH_ELEMENTS // M)
    err = np.empty(N)
    kfx = kf.astype(np.float64)
    x = frames.astype(np.float64)
    for i0 in range(0, N, step):
        i1 = min(N, i0 + step)
        jj = jidx[i0:i1]
        kq, tq = key_q[:, jj], target[:, jj]
        bb, gg, ss = b[i0:i1], g[i0:i1], sd[i0:i1]
        with np.errstate(all="ignore"):
            o, good = fit_rate_offsets(kfx, kq, x, tq, bb, gg, ss)
            r = smooth_interpolate(kfx, kq, x, bb, gg, ss, rule=2, rate_offsets=o)
        e = qm.angle(r, tq).mean(axis=0)
        err[i0:i1] = np.where(good | ((bb == 1.0) & (gg == 1.0)), e, np.inf)
    return err


SEARCH_WINDOWS = 8
"""Windows of consecutive key segments on which :func:`search_metrics` judges its
finalists (all their in-between frames; a clip with at most
``SEARCH_WINDOWS * SEARCH_RUN`` segments is judged whole)."""


SEARCH_RUN = 6
"""Key segments per search window."""


SEARCH_FINALISTS = 6
"""Candidates per bone (besides ``(1, 1, left)``) that the first stage keeps."""


def _search_windows(kf, inb):
    """[(key index range (a, b), frames)] of the windows of :func:`search_metrics`."""
    S = len(kf) - 1
    if S <= SEARCH_WINDOWS * SEARCH_RUN:
        starts = [0]
        run = S
    else:
        run = SEARCH_RUN
        starts = np.floor(np.arange(SEARCH_WINDOWS) * ((S - run) / (SEARCH_WINDOWS - 1)) + 0.5)
        starts = np.unique(starts.astype(np.int64))
    out = []
    for a in starts:
        a = int(a)
        b = a + run
        fr = inb[(inb > kf[a]) & (inb < kf[b])]
        if len(fr):
            out.append(((a, b), fr))
    return out


def _window_errors(clip, kf, key_q, windows, jidx, b, g, sd, subsample=False):
    """Frame-weighted mean of :func:`_rate_errors` over the windows (``subsample``: on
    :func:`geoanim.fit.search_frames` of each window instead of all its frames)."""
    tot = np.zeros(len(jidx))
    n = 0
    for (a, e), fr in windows:
        if subsample:
            fr = search_frames(kf[a:e + 1], fr)
        err = _rate_errors(kf[a:e + 1], key_q[a:e + 1], fr, clip.rotations[fr], jidx, b, g, sd)
        tot += err * len(fr)
        n += len(fr)
    return tot / max(n, 1)


def search_metrics(clip, key_frames, key_q, *, rot_const=None):
    """Per-bone metric search for the fitted-rate curve (rule 2).

    Parameters
    ----------
    clip : the source :class:`~geoanim.clip.Clip`.
    key_frames : (K,) key frame indices; key_q : (K, J, 4) keys as decoded.
    rot_const : (J,) bool, joints the decoder holds constant (default: exactly
        constant source tracks).

    Returns
    -------
    dict with ``beta``, ``gamma``, ``side`` (J,), ``rot`` and ``rot_reference``
    (J,, radians: the mean local angle of the chosen metric's and of
    ``(1, 1, left)``'s rule-2 curve on the judging windows), ``searched`` (J,)
    and ``evaluations``.

    The candidates are :mod:`geoanim.fit`'s coarse grid of ``(beta, gamma)`` on
    both sides (``(1, 1, left)`` first).  A bone's local curve depends only on
    its own metric, so each bone is searched independently, on local angles:
on up to :data:`SEARCH_WINDOWS` runs of :data:`SEARCH_RUN` consecutive key
    segments (the whole clip when it is short), each run fitted as a clip of its
    own: first every candidate on at most 3 frames per segment
    (:func:`geoanim.fit.search_frames`; offsets fitted on those frames), then the
    :data:`SEARCH_FINALISTS` best and ``(1, 1, left)`` on every in-between frame
    of the runs.  (Judging on the subsampled frames alone overfits: their few
    frames per segment let every metric's offsets fit them.)  A bone keeps
    ``(1, 1, left)`` unless the best finalist is lower by the fit's relative
    margin.  Positions are judged afterwards by :func:`fit_clip_scale`, in the
    decoded pose, on all frames.
    """
    F, J = clip.frames, clip.joints
    kf = np.asarray(key_frames, dtype=np.int64)
    key_q = qm.make_continuous(qm.normalize(np.asarray(key_q, dtype=np.float64)), axis=0)
    if rot_const is None:
        rot_const = constant_tracks(clip.rotations)
    moving = ~np.asarray(rot_const, dtype=bool) & ~np.all(np.abs(key_q - key_q[:1]) == 0, axis=(0, 2))
    inb = np.setdiff1d(np.arange(F), kf)
    out = {"beta": np.ones(J), "gamma": np.ones(J), "side": np.zeros(J, dtype=np.int8),
           "rot": np.zeros(J), "rot_reference": np.zeros(J), "searched": np.zeros(J, dtype=bool),
           "evaluations": 0}
    if len(kf) < 2 or len(inb) == 0 or not np.any(moving):
        return out
    mv = np.nonzero(moving)[0]
    nm = len(mv)
    out["searched"][mv] = True
    windows = _search_windows(kf, inb)
    cb, cg, cs = candidates()
    C = len(cb)
    err = _window_errors(clip, kf, key_q, windows, np.repeat(mv, C), np.tile(cb, nm),
                         np.tile(cg, nm), np.tile(cs, nm).astype(np.int8),
                         subsample=True).reshape(nm, C)
    T = min(SEARCH_FINALISTS, C - 1)
    # finalists: the T best other candidates (stable order: ties by grid index)
    order = np.argsort(err[:, 1:], axis=1, kind="stable")[:, :T] + 1
    fin = np.concatenate([np.zeros((nm, 1), dtype=np.int64), order], axis=1)      # (nm, T + 1)
    e2 = _window_errors(clip, kf, key_q, windows, np.repeat(mv, T + 1), cb[fin].ravel(),
                        cg[fin].ravel(), cs[fin].ravel().astype(np.int8)).reshape(nm, T + 1)
    out["evaluations"] = int(err.size + e2.size)
    ref = e2[:, 0]
    best = np.argmin(e2, axis=1)
    i = np.arange(nm)
    be = e2[i, best]
    keep = be < ref * (1.0 - MARGIN)
    pick = fin[i, best]
    out["beta"][mv] = np.where(keep, cb[pick], 1.0)
    out["gamma"][mv] = np.where(keep, cg[pick], 1.0)
    out["side"][mv] = np.where(keep, cs[pick], 0)
    out["rot"][mv] = np.where(keep, be, ref)
    out["rot_reference"][mv] = ref
    return out


def fit_clip_scale(clip, key_frames, key_q, beta, gamma, side, *, objective="hybrid",
                   key_t=None, key_s=None, rot_const=None, candidates=None, rules=None, passes=2,
                   position_weight=None, quantum=None, t_hat=None):
    """Per-bone key-velocity scale and metric choice of the smooth mode.

    Parameters
    ----------
    clip : the source :class:`~geoanim.clip.Clip` (its frames are the targets).
    key_frames : (K,) key frame indices (the curve's time unit is the frame).
    key_q : (K, J, 4) key rotations as the decoder sees them.
    beta, gamma, side : (J,) the fitted metric (:func:`geoanim.fit.fit_metrics`
        with ``interp="smooth"``).
    objective : ``rot``, ``pos`` or ``hybrid``, as in :mod:`geoanim.fit`.
    key_t, key_s : (K, J, 3) decoded key translations / scales (default: source).
    rot_const : (J,) bool, joints the decoder holds constant (default: exactly
        constant source tracks); they keep scale 1 and ``(1, 1, left)``.
    candidates : scales to try with rules 0 and 1 (default :data:`DEFAULT_SCALES` when
        rule 2 is offered, else :data:`SCALE_GRID`).
    rules : key-velocity rules offered (:data:`KEY_RULES`), starting with 0
        (default :data:`DEFAULT_RULES`);
        rule 2 (fitted rates, :func:`fit_rate_offsets`) adds one candidate per
        metric, at scale 1, fitted to the bone's source rotations on every
        in-between frame.
    t_hat : (M, J, 3) decoded translations at all in-between frames (default: the
        key translations interpolated linearly; the codec passes its smooth ones).
    quantum : step of the stored rule-2 offsets (:func:`quantize_rate_offsets`;
        the candidates use the dequantized offsets, as the decoder will); None:
        not quantized.

    Returns
    -------
    dict with ``scale``, ``beta``, ``gamma``, ``side``, ``rule`` (J,),
    ``rate_offsets`` (K, J, 3; dequantized, zero but on rule-2 bones),
    ``rate_codes`` (K, J, 3 int64, the stored integers; only with ``quantum``)
    (with rule 2 also ``reference_rate_offsets`` / ``reference_rate_codes``, those of
    the reference) and ``score``, ``score_reference`` (J,).  Every bone chooses
    among the fitted metric and ``beta = gamma = 1`` (left), each with every
    offered rule and scale, root-down on the in-between frames (at most
    :data:`CHOICE_FRAMES` of them, evenly spaced), each bone with its ancestors
    at their final choice.  The reference is the mode's own ``beta = gamma = 1``
    case: ``(1, 1, left)`` with fitted rates when rule 2 is offered, else rule 0
    at scale 1; a bone leaves it only when its score drops by more than the
    fit's relative margin, so ``score <= score_reference`` bone by bone.

    The score of bone ``j`` is its share of the clip-level
    objective in the decoded pose, with its subtree at its current (decoded)
    choice: for ``hybrid``
    ``rot_j / (A R0) + sum_{d below j} e_d / (J H L0)``, where ``rot_j`` is
    its mean local angle, ``e_d`` the mean world position error of joint ``d``
    (decoded translations and scales), ``A`` the number of joints with a
    rotation channel, ``H`` the skeleton height and ``R0``, ``L0`` the
    clip-level mean angle and mean position error / ``H`` of the reference
    (every bone at ``(1, 1, left)``, scale 1).  With every other bone fixed,
    ``Q = q_rot / R0 + q_loc_rel / L0`` (the clip means of ``docs/evaluate.md``,
    angles in radians) changes by exactly the change of bone ``j``'s score, so
    every accepted choice lowers ``Q``: the clip's relative rotation plus
    relative position error is never above the reference's.  ``pos``: the
    position part only; ``rot``: the angle only.
    """
    F, J = clip.frames, clip.joints
    kf = np.asarray(key_frames, dtype=np.int64)
    inb = np.setdiff1d(np.arange(F), kf)
    beta = np.array(np.broadcast_to(np.asarray(beta, dtype=np.float64), (J,)))
    gamma = np.array(np.broadcast_to(np.asarray(gamma, dtype=np.float64), (J,)))
    side = np.array(np.broadcast_to(np.asarray(side), (J,))).astype(np.int8)
    K = len(kf)
    res = {"scale": np.ones(J), "beta": beta.copy(), "gamma": gamma.copy(), "side": side.copy(),
           "rule": np.zeros(J, dtype=np.int64), "score": np.zeros(J), "score_reference": np.zeros(J),
           "rate_offsets": np.zeros((K, J, 3))}
    if quantum is not None:
        res["rate_codes"] = np.zeros((K, J, 3), dtype=np.int64)
    if len(inb) == 0 or len(kf) < 2:
        return res
    key_q = np.asarray(key_q, dtype=np.float64)
    if key_t is None:
        key_t = clip.translations[kf]
    if key_s is None and clip.scales is not None:
        key_s = clip.scales[kf]
    if rot_const is None:
        rot_const = constant_tracks(clip.rotations)
    keyed = np.nonzero(~np.asarray(rot_const, dtype=bool))[0]
    if rules is None:
        rules = DEFAULT_RULES
    if candidates is None:
        candidates = SCALE_GRID if 2 not in rules else DEFAULT_SCALES
    c = np.asarray(candidates, dtype=np.float64).ravel()
    c = np.concatenate([[1.0], np.sort(c[c != 1.0])])
    scale_array(c, c.shape[0])
    C = c.shape[0]
    # the rates are fitted on every in-between frame; the choice is judged on at most
    # CHOICE_FRAMES of them (evenly spaced; all of them for clips of up to that many)
    inb_all = inb
    pick_t = np.arange(len(inb))
    if len(inb) > CHOICE_FRAMES:
        pick_t = np.unique(np.round(np.linspace(0, len(inb) - 1, CHOICE_FRAMES)).astype(np.int64))
        inb = inb[pick_t]
    x = inb.astype(np.float64)
    aligned = qm.make_continuous(qm.normalize(key_q), axis=0)
    rules = tuple(int(r) for r in rules)
    if not rules or rules[0] != 0 or any(r not in (0, 1, 2) for r in rules) \
            or len(set(rules)) != len(rules):
        raise GeoanimError("rules must start with 0 (spline) and may add 1 (bessel), 2 (fitted)")
    fitted_rates = 2 in rules
    rules = tuple(r for r in rules if r != 2)
    # candidate columns: with rule 2 first (scale 1) column 0 = (1, 1, left), column 1 = the
    # fitted metric; then (from column P) blocks of C scales: block 2r = (1, 1, left) with
    # rule rules[r], block 2r + 1 = fitted metric with rule rules[r].  Column 0 is the
    # reference: the mode's own beta = gamma = 1 case ((1, 1, left), rule 2 if offered, else
    # rule 0, scale 1)
    NB = 2 * len(rules)
    P = 2 if fitted_rates else 0
    NC = P + NB * C
    cand = np.empty((len(inb), J, NC, 4))
    cand[:] = aligned[0][None, :, None, :]
    rate = {}
    if len(keyed):
        n = len(keyed)
        ref = (np.ones(n), np.ones(n), np.zeros(n, np.int8))
        fit_m = (beta[keyed], gamma[keyed], side[keyed])
        blocks = []
        for r in rules:
            blocks += [ref + (r,), fit_m + (r,)]
        kfx = kf.astype(np.float64)
        for block, (b, g, sd, rl) in enumerate(blocks):
            kt, kq, seg, u, prep = prepare(kfx, key_q[:, keyed], x, b, g, sd, rule=rl)
            with np.errstate(all="ignore"):
                for i, s in enumerate(c):
                    cand[:, keyed, P + block * C + i] = finish_segments(
                        prep.evaluate(seg, u, np.full(n, s)), kq, seg, u)
        if fitted_rates:
            # targets: every frame (frames at key times carry no weight); the source array
            # itself when every joint is keyed (memory)
            src_k = clip.rotations if len(keyed) == J else clip.rotations[:, keyed]
            t_all = np.arange(F, dtype=np.float64)
            for col, (b, g, sd) in enumerate((ref, fit_m)):
                with np.errstate(all="ignore"):
                    o, _ = fit_rate_offsets(kfx, key_q[:, keyed], t_all, src_k, b, g, sd)
                codes = None
                if quantum is not None:
                    codes = quantize_rate_offsets(o, quantum)
                    o = dequantize_rate_offsets(codes, quantum)
                rate[col] = (o, codes)
                kt, kq, seg, u, prep = prepare(kfx, key_q[:, keyed], x, b, g, sd, rule=2,
                                                rate_offsets=o)
                with np.errstate(all="ignore"):
                    cand[:, keyed, col] = finish_segments(prep.evaluate(seg, u, np.ones(n)), kq, seg, u)
    th = sample_vectors(kf, key_t, x) if t_hat is None else \
        np.asarray(t_hat, dtype=np.float64)[pick_t]
    sh = sample_vectors(kf, key_s, x) if key_s is not None else None
    res = _pose_select(clip, inb, cand, th, sh, keyed, objective, c, beta, gamma, side, res,
                       rules, passes, POSITION_WEIGHT if position_weight is None
                       else float(position_weight), fitted_rates)
    if fitted_rates and len(keyed):
        o, codes = rate[0]          # the reference: (1, 1, left) with fitted rates
        res["reference_rate_offsets"] = np.zeros((K, J, 3))
        res["reference_rate_offsets"][:, keyed] = o
        if codes is not None:
            res["reference_rate_codes"] = np.zeros((K, J, 3), dtype=np.int64)
            res["reference_rate_codes"][:, keyed] = codes
        r2 = res["rule"][keyed] == 2
        for col in (0, 1):
            o, codes = rate[col]
            sel = r2 & (res["fitted_column"][keyed] == col)
            js = keyed[sel]
            res["rate_offsets"][:, js] = o[:, sel]
            if codes is not None:
                res["rate_codes"][:, js] = codes[:, sel]
    res.pop("fitted_column", None)
    # joints the decoder holds constant have no curve: rule 0 (nothing stored for them)
    res["rule"][~np.isin(np.arange(J), keyed)] = 0
    return res


POSITION_WEIGHT = 1.0
"""Weight ``w`` of the relative position error in the decoded-pose objective
``q_rot / R0 + w q_loc_rel / L0`` (:func:`fit_clip_scale`)."""


POSE_CHUNK = 1 << 17
"""Elements (frames x points x candidates) per block of the decoded-pose score (memory)."""


POSE_MATRIX_BYTES = 1 << 27
"""Bytes of candidate rotation matrices the decoded-pose choice keeps between visits (speed)."""


def _pose_select(clip, inb, cand, th, sh, keyed, objective, c, beta, gamma, side, res, rules,
                 passes, wpos=1.0, fitted_rates=False):
    """Choice in the decoded pose (:func:`fit_clip_scale`)."""
    parents = np.asarray(clip.skeleton.parents)
    M, J, NC = cand.shape[:3]
    C = len(c)
    H = clip.skeleton.height()
    anim = np.asarray(clip.animated_rotation, dtype=bool)
    A = max(1, int(np.count_nonzero(anim)))
    use_rot = objective in ("rot", "hybrid")
    use_pos = objective in ("pos", "hybrid") and J > 1
    src_q = clip.rotations[inb]
    rot = np.zeros((J, NC))
    mstep = max(1, POSE_CHUNK // max(1, J * NC))
    for m0 in range(0, M, mstep):            # in blocks of frames (temporaries stay small)
        m1 = min(M, m0 + mstep)
        rot += qm.angle(src_q[m0:m1, :, None, :], cand[m0:m1]).sum(axis=0)
    rot /= M                                                                        # (J, NC)
    rot = np.where(anim[:, None], rot, 0.0)
    desc = [[] for _ in range(J)]          # subtree of each joint (ascending)
    anc = [[] for _ in range(J)]           # ancestors of each joint (parent first)
    for d in range(J):
        p = parents[d]
        while p >= 0:
            desc[p].append(d)
            anc[d].append(p)
            p = parents[p]
    p_src = L0 = None
    if use_pos:
        src = clip.scales[inb] if clip.scales is not None else None
        _, p_src = linear_forward(parents, clip.rotations[inb], clip.translations[inb], src)
        _, pos = linear_forward(parents, cand[:, :, 0], th, sh)
        L0 = float(np.linalg.norm(pos - p_src, axis=-1).mean()) / H
        use_pos = L0 > 0
    R0 = float(rot[:, 0].sum()) / A
    if not (R0 > 0):
        use_rot = False
    wr = 1.0 / (A * R0) if use_rot else 0.0
    wp = wpos / (J * H * L0) if use_pos else 0.0
    movable = np.zeros(J, dtype=bool)
    movable[keyed] = True
    lev = depths(parents)

    def clip_q(pick):
        q = wr * float(rot[np.arange(J), pick].sum())
        if use_pos:
            _, pos = linear_forward(parents, cand[:, np.arange(J), pick], th, sh)
            q += wp * float(np.linalg.norm(pos - p_src, axis=-1).mean(axis=0).sum())
        return q

    # a bone's score depends only on the choices of its ancestors, itself and its subtree:
    # scores are kept per bone under that key, shared by the passes and the starts (the
    # world transforms are the same function of the choices, so the same values)
    memo = [dict() for _ in range(J)]
    rmat, budget = {}, [POSE_MATRIX_BYTES]        # candidate rotation matrices per bone

    def pos_error(j, dd, lin, pos, cur):
        """Position part (NC,): sum over frames and the subtree of the world position error."""
        p = parents[j]
        G = lin[:, p] if p >= 0 else None
        # subtree joints in j's rotated frame: p_d = P_j + G R_j v_d
        rel = pos[:, dd] - pos[:, j][:, None]
        if p < 0:
            v = rel                              # G = I
        else:
            try:
                v = np.linalg.solve(G[:, None], rel[..., None])[..., 0]
            except np.linalg.LinAlgError:        # a zero scale above j
                v = np.einsum("mab,mnb->mna", np.linalg.pinv(G), rel)
        v = qm.rotate(qm.conj(cur[:, j])[:, None], v)                        # (M, n, 3)
        vt = np.ascontiguousarray(np.swapaxes(v, 1, 2))                      # (M, 3, n)
        # offsets P_j - p_src_d, as (M, 3, 1, n)
        off = np.swapaxes(pos[:, j][:, None] - p_src[:, dd], 1, 2)[:, :, None]
        n = len(dd)
        e = np.zeros(NC)
        Rj = rmat.get(j)
        if Rj is None:
            # rows (a, c): R_c[a, :] of every candidate c, so that one product per frame
            # gives (R_c v)_a for all c
            Rj = np.ascontiguousarray(np.swapaxes(qm.to_matrix(cand[:, j]), 1, 2)).reshape(M, 3 * NC, 3)
            if budget[0] >= Rj.nbytes:
                rmat[j] = Rj
                budget[0] -= Rj.nbytes
        ident = p < 0
        step = max(1, POSE_CHUNK // max(1, n * NC))
        for m0 in range(0, M, step):
            m1 = min(M, m0 + step)
            mm = m1 - m0
            u = np.matmul(Rj[m0:m1], vt[m0:m1]).reshape(mm, 3, NC * n)      # R_c v
            w = u if ident else np.matmul(G[m0:m1], u)                       # G R_c v
            w = w.reshape(mm, 3, NC, n)
            np.add(w, off[m0:m1], out=w)
            np.multiply(w, w, out=w)
            r2 = w[:, 0] + w[:, 1]
            r2 += w[:, 2]
            np.sqrt(r2, out=r2)
            e += r2.sum(axis=(0, 2))
        return e

    def run(start):
        pick = start.copy()
        cur = cand[:, np.arange(J), pick].copy()
        score = np.zeros(J)
        score_ref = np.zeros(J)
        # decoded world transforms of the current choice, updated per changed subtree
        world = linear_forward(parents, cur, th, sh) if use_pos else None
        for _ in range(max(1, int(passes))):
            before = pick.copy()
            for L in range(int(lev.max()) + 1):
                for j in np.nonzero(lev == L)[0]:
                    s = wr * rot[j]
                    dd = desc[j]
                    if use_pos and dd:
                        key = (tuple(pick[anc[j]]), int(pick[j]), tuple(pick[dd]))
                        e = memo[j].get(key)
                        if e is None:
                            e = pos_error(j, dd, world[0], world[1], cur)
                            memo[j][key] = e
                        s = s + wp * e / M
                    b = int(np.argmin(s))
                    k = b if (movable[j] and s[b] < s[0] * (1.0 - MARGIN)) else 0
                    changed = k != pick[j]
                    pick[j] = k
                    score[j], score_ref[j] = s[k], s[0]
                    cur[:, j] = cand[:, j, k]
                    if changed and use_pos:
                        update_linear_forward(parents, [j] + desc[j], world[0], world[1], cur, th, sh)
            if np.array_equal(pick, before):
                break
        return pick, score, score_ref

    P = 2 if fitted_rates else 0              # first column of the scale blocks
    starts = [np.zeros(J, dtype=np.int64)]
    if 1 in rules:       # second start: every keyed bone at (1, 1, left), bessel, scale 1
        st = np.zeros(J, dtype=np.int64)
        st[keyed] = P + 2 * rules.index(1) * C
        starts.append(st)
    best = None
    for st in starts:
        pick, score, score_ref = run(st)
        q = clip_q(pick)
        if best is None or q < best[0]:
            best = (q, pick, score, score_ref)
    q, pick, score, score_ref = best
    r2 = pick < P
    rest = np.maximum(pick - P, 0)
    block = np.where(r2, 0, rest // C)
    fitted = np.where(r2, pick == 1, (block % 2) == 1)
    res["scale"] = np.where(r2, 1.0, c[rest % C]).astype(np.float64)
    res["beta"] = np.where(fitted, beta, 1.0)
    res["gamma"] = np.where(fitted, gamma, 1.0)
    res["side"] = np.where(fitted, side, 0).astype(np.int8)
    res["rule"] = np.where(r2, 2, np.asarray(rules, dtype=np.int64)[block // 2])
    res["fitted_column"] = np.where(r2, pick, -1)
    res["score"], res["score_reference"] = score, score_ref
    res["objective"] = q
    res["objective_reference"] = clip_q(np.zeros(J, dtype=np.int64))
    return res


def fixed_rows(clip, key_indices, beta, gamma, side, *, times=None):
    """The smooth mode with one given metric per bone and its fitted rates (rule 2).

    clip, key_indices : source clip and key frame indices (keys = source rotations).
    beta, gamma, side : (J,) the metric of every bone.
    times : (F,) output times (default ``clip.times``).

    Returns ``(rotations (F, J, 4), good (J,))``: the rule-2 curve with offsets
    fitted (unquantized) on the clip's in-between frames; ``good`` False where
    the metric failed and the bone fell back to ``beta = gamma = 1``.  Used by
    :mod:`geoanim.evaluate` for rows such as ``smooth:1,1,left`` (the mode's own
    ``beta = gamma = 1`` case).
    """
    ki = np.asarray(key_indices, dtype=np.int64)
    times = clip.times if times is None else np.asarray(times, dtype=np.float64)
    kq = clip.rotations[ki]
    J = clip.joints
    if len(ki) < 2:
        return smooth_interpolate(times[ki], kq, times, beta, gamma, side), np.ones(J, dtype=bool)
    inb = np.setdiff1d(np.arange(clip.frames), ki)
    kt = clip.times[ki]
    with np.errstate(all="ignore"):
        o, good = fit_rate_offsets(kt, kq, clip.times[inb], clip.rotations[inb], beta, gamma, side)
        rot = smooth_interpolate(kt, kq, times, beta, gamma, side, rule=2, rate_offsets=o)
    return rot, good


def fitted_rows(clip, key_indices, beta, gamma, side, *, objective="hybrid", times=None,
                t_hat=None):
    """The smooth mode's rotations as the encoder stores them: the per-bone choice of
    :func:`fit_clip_scale` (fitted metric or ``(1, 1, left)``, fitted key rates or the
    spline rule), unquantized.

    clip, key_indices : source clip and key frame indices (keys = source rotations).
    beta, gamma, side : (J,) the metric fit (``fit.fit_clip(..., interp="smooth")``).
    times : (F,) output times (default ``clip.times``).
    t_hat : (M, J, 3) translations at the M in-between frames that the choice is
        judged with (:func:`fit_clip_scale`; default: linear from the keys).

    Returns ``(rotations (F, J, 4), choice)`` with ``choice`` the dict of
    :func:`fit_clip_scale` (``scale``, ``beta``, ``gamma``, ``side``, scores).
    Used by :mod:`geoanim.evaluate` for the ``smooth`` row.
    """
    ki = np.asarray(key_indices, dtype=np.int64)
    times = clip.times if times is None else np.asarray(times, dtype=np.float64)
    kq = clip.rotations[ki]
    with np.errstate(all="ignore"):
        r = fit_clip_scale(clip, ki, kq, beta, gamma, side, objective=objective, t_hat=t_hat)
        rot = smooth_interpolate(times[ki], kq, times, r["beta"], r["gamma"], r["side"],
                                 scale=r["scale"], rule=r["rule"], rate_offsets=r["rate_offsets"])
    return rot, r


SCALE_GRID = np.arange(13) / 8.0
"""Key-velocity scales the per-bone scale fit tries: 0, 1/8, ..., 3/2 (1 = the
spline velocities).  A fitted scale is one of these, so it can be stored as
the byte ``round(8 * scale)``."""


DEFAULT_RULES = (0, 2)
"""Key-velocity rules :func:`fit_clip_scale` offers by default: the spline system
and the fitted rates (the Bessel rule and the scales hardly ever win once fitted
rates are offered: on the proxy clips the choice was the same with and without
them, at a quarter of the time)."""


CHOICE_FRAMES = 1 << 13
"""In-between frames on which :func:`fit_clip_scale` judges its choice at most (evenly
spaced; memory of long clips); the rates are fitted on every frame."""


DEFAULT_SCALES = (1.0,)
"""Key-velocity scales offered by default together with the fitted rates."""


def fit_metrics_smooth(clip, key_frames, key_q, *, rot_const=None, objective="hybrid", progress=None):
    """The smooth mode's metric fit: :func:`geoanim.smooth.search_metrics` (the
    fitted-rate curve's per-bone grid search on local angles); positions are
    judged by :func:`geoanim.smooth.fit_clip_scale` in the decoded pose.  ``score``
    and ``rot`` are the chosen metric's mean local angle on the search frames,
    ``score_slerp`` / ``rot_slerp`` those of ``(1, 1, left)`` (the mode's own
    ``beta = gamma = 1`` case); ``pos`` parts 0."""
    if progress:
        progress(0, 1)
    r = search_metrics(clip, key_frames, key_q, rot_const=rot_const)
    if progress:
        progress(1, 1)
    J = clip.joints
    return FitResult(beta=r["beta"], gamma=r["gamma"], side=r["side"], objective=objective,
                     searched=r["searched"], score=r["rot"].copy(), score_slerp=r["rot_reference"].copy(),
                     rot=r["rot"], rot_slerp=r["rot_reference"], pos=np.zeros(J), pos_slerp=np.zeros(J),
                     evaluations=r["evaluations"], info={"search": "fitted-rate grid"})


def fit_clip_smooth(clip, key_indices, *, objective="hybrid", progress=None) -> FitResult:
    """:func:`geoanim.encoder.fit.fit_clip` for the smooth mode: the fit on the clip's own
    (unquantized) keys at ``key_indices``."""
    return fit_on_own_keys(fit_metrics_smooth, clip, key_indices, objective=objective, progress=progress)
