"""The smooth mode's encoder choices: the per-bone metric search on the fitted-rate curve
(:func:`search_metrics`) and the per-bone choice of key-rate rule, velocity scale, metric and
stored rate offsets judged in the decoded pose
(:func:`~geoanim.encoder.bone_curves.choose_bone_curves`); the smooth rows of ``geoanim eval`` (:func:`fixed_rows`, :func:`fitted_rows`).  The curve itself is
:mod:`geoanim.curves.smooth`."""

from __future__ import annotations


import numpy as np

from ..core import quaternion as qm
from ..curves.sampling import constant_tracks
from ..curves.smooth import fit_rate_offsets, smooth_interpolate
from .bone_curves import choose_bone_curves
from .fit import MARGIN, FitResult, candidates, fit_on_own_keys, search_frames
from ..core.indices import others, unique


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
        starts = unique(starts.astype(np.int64))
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
    margin.  Positions are judged afterwards by :func:`~geoanim.encoder.bone_curves.choose_bone_curves`, in the
    decoded pose, on all frames.
    """
    F, J = clip.frames, clip.joints
    kf = np.asarray(key_frames, dtype=np.int64)
    key_q = qm.make_continuous(qm.normalize(np.asarray(key_q, dtype=np.float64)), axis=0)
    if rot_const is None:
        rot_const = constant_tracks(clip.rotations)
    moving = ~np.asarray(rot_const, dtype=bool) & ~np.all(np.abs(key_q - key_q[:1]) == 0, axis=(0, 2))
    inb = others(F, kf)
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


fit_clip_scale = choose_bone_curves
""":func:`geoanim.encoder.bone_curves.choose_bone_curves` under the name
:mod:`geoanim.encoder.encode` calls."""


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
    inb = others(clip.frames, ki)
    kt = clip.times[ki]
    with np.errstate(all="ignore"):
        o, good = fit_rate_offsets(kt, kq, clip.times[inb], clip.rotations[inb], beta, gamma, side)
        rot = smooth_interpolate(kt, kq, times, beta, gamma, side, rule=2, rate_offsets=o)
    return rot, good


def fitted_rows(clip, key_indices, beta, gamma, side, *, objective="hybrid", times=None,
                t_hat=None):
    """The smooth mode's rotations as the encoder stores them: the per-bone choice of
    :func:`~geoanim.encoder.bone_curves.choose_bone_curves` (fitted metric or ``(1, 1, left)``, fitted key rates or the
    spline rule), unquantized.

    clip, key_indices : source clip and key frame indices (keys = source rotations).
    beta, gamma, side : (J,) the metric fit (``fit.fit_clip(..., interp="smooth")``).
    times : (F,) output times (default ``clip.times``).
    t_hat : (M, J, 3) translations at the M in-between frames that the choice is
        judged with (:func:`~geoanim.encoder.bone_curves.choose_bone_curves`; default: linear from the keys).

    Returns ``(rotations (F, J, 4), choice)`` with ``choice`` the dict of
    :func:`~geoanim.encoder.bone_curves.choose_bone_curves` (``scale``, ``beta``, ``gamma``, ``side``, scores).
    Used by :mod:`geoanim.evaluate` for the ``smooth`` row.
    """
    ki = np.asarray(key_indices, dtype=np.int64)
    times = clip.times if times is None else np.asarray(times, dtype=np.float64)
    kq = clip.rotations[ki]
    with np.errstate(all="ignore"):
        r = choose_bone_curves(clip, ki, kq, beta, gamma, side, objective=objective, t_hat=t_hat)
        rot = smooth_interpolate(times[ki], kq, times, r["beta"], r["gamma"], r["side"],
                                 scale=r["scale"], rule=r["rule"], rate_offsets=r["rate_offsets"])
    return rot, r


def fit_metrics_smooth(clip, key_frames, key_q, *, rot_const=None, objective="hybrid", progress=None):
    """The smooth mode's metric fit: :func:`geoanim.smooth.search_metrics` (the
    fitted-rate curve's per-bone grid search on local angles); positions are
    judged by :func:`~geoanim.encoder.bone_curves.choose_bone_curves` in the decoded pose.  ``score``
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
