"""The smooth mode's per-bone curve choice (:func:`choose_bone_curves`): for every keyed bone,
the metric (the fitted one or ``(1, 1, left)``), the key-velocity rule, the velocity scale and
the stored rate offsets, judged in the decoded pose.

The steps, in order: what is offered (:class:`Offer`), the frames the choice is judged on
(:func:`choice_frames`), every candidate curve at those frames (:func:`candidate_curves`),
the root-down choice among them (:func:`choose_in_decoded_pose`), and the rate offsets of the
chosen rule-2 bones (:func:`store_rates`).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ..core import quaternion as qm
from ..core.kinematics import depths, linear_forward, update_linear_forward
from ..curves.keys import finish_segments
from ..curves.sampling import sample_vectors
from ..curves.smooth import (dequantize_rate_offsets, fit_rate_offsets, prepare, quantize_rate_offsets,
                             scale_array)
from ..errors import GeoanimError
from .fit import MARGIN, decoded_key_defaults
from ..core.indices import others, unique

__all__ = ["choose_bone_curves", "Offer", "choice_frames", "candidate_curves", "choose_in_decoded_pose",
           "store_rates", "SCALE_GRID", "DEFAULT_RULES", "DEFAULT_SCALES", "CHOICE_FRAMES",
           "POSITION_WEIGHT", "POSE_CHUNK", "POSE_MATRIX_BYTES"]


SCALE_GRID = np.arange(13) / 8.0
"""Key-velocity scales the per-bone scale fit tries: 0, 1/8, ..., 3/2 (1 = the
spline velocities).  A fitted scale is one of these, so it can be stored as
the byte ``round(8 * scale)``."""


DEFAULT_RULES = (0, 2)
"""Key-velocity rules :func:`choose_bone_curves` offers by default: the spline system
and the fitted rates (the Bessel rule and the scales hardly ever win once fitted
rates are offered: on the proxy clips the choice was the same with and without
them, at a quarter of the time)."""


CHOICE_FRAMES = 1 << 13
"""In-between frames on which :func:`choose_bone_curves` judges its choice at most (evenly
spaced; memory of long clips); the rates are fitted on every frame."""


DEFAULT_SCALES = (1.0,)
"""Key-velocity scales offered by default together with the fitted rates."""


POSITION_WEIGHT = 1.0
"""Weight ``w`` of the relative position error in the decoded-pose objective
``q_rot / R0 + w q_loc_rel / L0`` (:func:`choose_bone_curves`)."""


POSE_CHUNK = 1 << 17
"""Elements (frames x points x candidates) per block of the decoded-pose score (memory)."""


POSE_MATRIX_BYTES = 1 << 27
"""Bytes of candidate rotation matrices the decoded-pose choice keeps between visits (speed)."""


@dataclass(frozen=True)
class Offer:
    """The candidates every keyed bone is offered, and the column layout of the candidate array.

    ``rules`` are the spline-system rules offered (0, and 1 when offered; rule 2 is
    ``fitted_rates``), ``scales`` (C,) the velocity scales, 1 first.  Columns: with fitted
    rates, column 0 = ``(1, 1, left)`` and column 1 = the fitted metric, both rule 2 at scale
    1; then (from column :attr:`first_block`) blocks of C scales: block ``2r`` =
    ``(1, 1, left)`` with rule ``rules[r]``, block ``2r + 1`` = the fitted metric with rule
    ``rules[r]``.  Column 0 is the reference: the mode's own ``beta = gamma = 1`` case.
    """

    rules: tuple
    fitted_rates: bool
    scales: np.ndarray

    @classmethod
    def make(cls, rules=None, scales=None) -> "Offer":
        """The offer of ``rules`` (default :data:`DEFAULT_RULES`; must start with 0) and
        ``scales`` (default :data:`DEFAULT_SCALES` with rule 2, else :data:`SCALE_GRID`)."""
        if rules is None:
            rules = DEFAULT_RULES
        if scales is None:
            scales = SCALE_GRID if 2 not in rules else DEFAULT_SCALES
        c = np.asarray(scales, dtype=np.float64).ravel()
        c = np.concatenate([[1.0], np.sort(c[c != 1.0])])
        scale_array(c, c.shape[0])
        return cls(rules=tuple(rules), fitted_rates=False, scales=c)

    def checked(self) -> "Offer":
        """The offer with its rules checked and rule 2 moved to :attr:`fitted_rates`."""
        rules = tuple(int(r) for r in self.rules)
        if not rules or rules[0] != 0 or any(r not in (0, 1, 2) for r in rules) \
                or len(set(rules)) != len(rules):
            raise GeoanimError("rules must start with 0 (spline) and may add 1 (bessel), 2 (fitted)")
        return Offer(rules=tuple(r for r in rules if r != 2), fitted_rates=2 in rules, scales=self.scales)

    @property
    def first_block(self) -> int:
        """First column of the scale blocks (2 with fitted rates, else 0)."""
        return 2 if self.fitted_rates else 0

    @property
    def columns(self) -> int:
        return self.first_block + 2 * len(self.rules) * len(self.scales)

    def meaning(self, pick, beta, gamma, side) -> dict:
        """``scale``, ``beta``, ``gamma``, ``side``, ``rule`` and ``fitted_column`` (the rule-2
        column, -1 for the other rules) of the columns ``pick`` (J,)."""
        P, C = self.first_block, len(self.scales)
        r2 = pick < P
        rest = np.maximum(pick - P, 0)
        block = np.where(r2, 0, rest // C)
        fitted = np.where(r2, pick == 1, (block % 2) == 1)
        return {"scale": np.where(r2, 1.0, self.scales[rest % C]).astype(np.float64),
                "beta": np.where(fitted, beta, 1.0),
                "gamma": np.where(fitted, gamma, 1.0),
                "side": np.where(fitted, side, 0).astype(np.int8),
                "rule": np.where(r2, 2, np.asarray(self.rules, dtype=np.int64)[block // 2]),
                "fitted_column": np.where(r2, pick, -1)}


def choice_frames(inb):
    """``(frames, picked)``: the in-between frames the choice is judged on (at most
    :data:`CHOICE_FRAMES`, evenly spaced; all of them for clips of up to that many) and
    their indices into ``inb``."""
    pick_t = np.arange(len(inb))
    if len(inb) > CHOICE_FRAMES:
        pick_t = unique(np.round(np.linspace(0, len(inb) - 1, CHOICE_FRAMES)).astype(np.int64))
        inb = inb[pick_t]
    return inb, pick_t


@dataclass
class Candidates:
    """Every candidate curve of every bone at the judged frames.

    ``rotations`` (M, J, columns, 4) in the :class:`Offer`'s column layout (joints the decoder
    holds constant at their first key); ``rates`` maps the rule-2 columns (0, 1) to their
    ``(offsets (K, n, 3), codes or None)`` over the keyed joints.
    """

    rotations: np.ndarray
    rates: dict = field(default_factory=dict)


def candidate_curves(clip, kf, key_q, keyed, metric, x, offer: Offer, quantum=None) -> Candidates:
    """The :class:`Candidates` of keys ``key_q`` (K, J, 4) at frames ``x`` (M,): the fitted
    ``metric`` = (beta, gamma, side) (J,) and ``(1, 1, left)``, each with every offered rule and
    scale.  The rule-2 offsets are fitted on every frame (dequantized with ``quantum`` as the
    decoder will see them, when given)."""
    J = clip.joints
    aligned = qm.make_continuous(qm.normalize(key_q), axis=0)
    out = Candidates(np.empty((len(x), J, offer.columns, 4)))
    out.rotations[:] = aligned[0][None, :, None, :]
    if not len(keyed):
        return out
    n = len(keyed)
    ref = (np.ones(n), np.ones(n), np.zeros(n, np.int8))
    fit_m = tuple(np.asarray(v)[keyed] for v in metric)
    kfx = kf.astype(np.float64)
    kq_keyed = key_q[:, keyed]
    P, C = offer.first_block, len(offer.scales)
    blocks = []
    for r in offer.rules:
        blocks += [ref + (r,), fit_m + (r,)]
    for block, (b, g, sd, rl) in enumerate(blocks):
        kt, kq, seg, u, prep = prepare(kfx, kq_keyed, x, b, g, sd, rule=rl)
        with np.errstate(all="ignore"):
            for i, s in enumerate(offer.scales):
                out.rotations[:, keyed, P + block * C + i] = finish_segments(
                    prep.evaluate(seg, u, np.full(n, s)), kq, seg, u)
    if offer.fitted_rates:
        # targets: every frame (frames at key times carry no weight); the source array
        # itself when every joint is keyed (memory)
        src_k = clip.rotations if n == J else clip.rotations[:, keyed]
        t_all = np.arange(clip.frames, dtype=np.float64)
        for col, (b, g, sd) in enumerate((ref, fit_m)):
            with np.errstate(all="ignore"):
                o, _ = fit_rate_offsets(kfx, kq_keyed, t_all, src_k, b, g, sd)
            codes = None
            if quantum is not None:
                codes = quantize_rate_offsets(o, quantum)
                o = dequantize_rate_offsets(codes, quantum)
            out.rates[col] = (o, codes)
            kt, kq, seg, u, prep = prepare(kfx, kq_keyed, x, b, g, sd, rule=2, rate_offsets=o)
            with np.errstate(all="ignore"):
                out.rotations[:, keyed, col] = finish_segments(prep.evaluate(seg, u, np.ones(n)), kq, seg, u)
    return out


def store_rates(res, rates, keyed):
    """Write into ``res`` the rate offsets (and codes) of the bones whose choice is a rule-2
    column, and the reference's (``reference_rate_offsets`` / ``reference_rate_codes``)."""
    K, J = res["rate_offsets"].shape[:2]
    o, codes = rates[0]          # the reference: (1, 1, left) with fitted rates
    res["reference_rate_offsets"] = np.zeros((K, J, 3))
    res["reference_rate_offsets"][:, keyed] = o
    if codes is not None:
        res["reference_rate_codes"] = np.zeros((K, J, 3), dtype=np.int64)
        res["reference_rate_codes"][:, keyed] = codes
    r2 = res["rule"][keyed] == 2
    for col in (0, 1):
        o, codes = rates[col]
        sel = r2 & (res["fitted_column"][keyed] == col)
        js = keyed[sel]
        res["rate_offsets"][:, js] = o[:, sel]
        if codes is not None:
            res["rate_codes"][:, js] = codes[:, sel]


def choose_bone_curves(clip, key_frames, key_q, beta, gamma, side, *, objective="hybrid",
                       key_t=None, key_s=None, rot_const=None, candidates=None, rules=None, passes=2,
                       position_weight=None, quantum=None, t_hat=None):
    """Per-bone metric, key-velocity rule, velocity scale and rate offsets of the smooth mode.

    Parameters
    ----------
    clip : the source :class:`~geoanim.clip.Clip` (its frames are the targets).
    key_frames : (K,) key frame indices (the curve's time unit is the frame).
    key_q : (K, J, 4) key rotations as the decoder sees them.
    beta, gamma, side : (J,) the fitted metric
        (:func:`geoanim.encoder.smooth_fit.fit_metrics_smooth`).
    objective : ``rot``, ``pos`` or ``hybrid``, as in :mod:`geoanim.encoder.fit`.
    key_t, key_s : (K, J, 3) decoded key translations / scales (default: source).
    rot_const : (J,) bool, joints the decoder holds constant (default: exactly
        constant source tracks); they keep scale 1 and ``(1, 1, left)``.
    candidates : scales to try with rules 0 and 1 (default :data:`DEFAULT_SCALES` when
        rule 2 is offered, else :data:`SCALE_GRID`).
    rules : key-velocity rules offered, starting with 0 (default :data:`DEFAULT_RULES`);
        rule 2 (fitted rates, :func:`~geoanim.curves.smooth.fit_rate_offsets`) adds one
        candidate per metric, at scale 1, fitted to the bone's source rotations on every
        in-between frame.
    passes : root-down passes at most (a pass that changes nothing ends the loop).
    position_weight : ``w`` of the objective (default :data:`POSITION_WEIGHT`).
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
    the reference), ``score``, ``score_reference`` (J,) and ``objective``,
    ``objective_reference`` (the clip-level ``Q`` below).  Every bone chooses among the
    fitted metric and ``beta = gamma = 1`` (left), each with every offered rule and scale
    (:class:`Offer`), root-down on the in-between frames of :func:`choice_frames`, each bone
    with its ancestors at their final choice (:func:`choose_in_decoded_pose`).  A bone
    leaves the reference (column 0 of :class:`Offer`) only when its score drops by more
    than the fit's relative margin, so ``score <= score_reference`` bone by bone.

    The score of bone ``j`` is its share of the clip-level objective in the decoded pose,
    with its subtree at its current (decoded) choice: for ``hybrid``
    ``rot_j / (A R0) + sum_{d below j} e_d / (J H L0)``, where ``rot_j`` is
    its mean local angle, ``e_d`` the mean world position error of joint ``d``
    (decoded translations and scales), ``A`` the number of joints with a
    rotation channel, ``H`` the skeleton height and ``R0``, ``L0`` the
    clip-level mean angle and mean position error / ``H`` of the reference.  With every
    other bone fixed, ``Q = q_rot / R0 + q_loc_rel / L0`` (the clip means of
    ``docs/evaluate.md``, angles in radians) changes by exactly the change of bone ``j``'s
    score, so every accepted choice lowers ``Q``: the clip's relative rotation plus
    relative position error is never above the reference's.  ``pos``: the
    position part only; ``rot``: the angle only.
    """
    F, J = clip.frames, clip.joints
    kf = np.asarray(key_frames, dtype=np.int64)
    inb = others(F, kf)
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
    key_t, key_s, rot_const = decoded_key_defaults(clip, kf, key_t, key_s, rot_const)
    keyed = np.nonzero(~rot_const)[0]
    offer = Offer.make(rules, candidates)
    inb, pick_t = choice_frames(inb)
    x = inb.astype(np.float64)
    offer = offer.checked()
    cand = candidate_curves(clip, kf, key_q, keyed, (beta, gamma, side), x, offer, quantum)
    th = sample_vectors(kf, key_t, x) if t_hat is None else \
        np.asarray(t_hat, dtype=np.float64)[pick_t]
    sh = sample_vectors(kf, key_s, x) if key_s is not None else None
    wpos = POSITION_WEIGHT if position_weight is None else float(position_weight)
    pose = PoseObjective.of(clip, inb, cand.rotations, th, sh, objective, wpos)
    pick, score, score_ref, q = choose_in_decoded_pose(pose, keyed, offer, passes)
    res.update(offer.meaning(pick, beta, gamma, side))
    res["score"], res["score_reference"] = score, score_ref
    res["objective"] = q
    res["objective_reference"] = pose.clip_objective(np.zeros(J, dtype=np.int64))
    if offer.fitted_rates and len(keyed):
        store_rates(res, cand.rates, keyed)
    res.pop("fitted_column", None)
    # joints the decoder holds constant have no curve: rule 0 (nothing stored for them)
    res["rule"][~np.isin(np.arange(J), keyed)] = 0
    return res


def _mean_local_angles(src_q, cand, anim):
    """(J, NC) mean angle over the frames between the source and every candidate (0 on
    joints without a rotation channel), in blocks of frames (temporaries stay small)."""
    M, J, NC = cand.shape[:3]
    rot = np.zeros((J, NC))
    mstep = max(1, POSE_CHUNK // max(1, J * NC))
    for m0 in range(0, M, mstep):
        m1 = min(M, m0 + mstep)
        rot += qm.angle(src_q[m0:m1, :, None, :], cand[m0:m1]).sum(axis=0)
    rot /= M
    return np.where(anim[:, None], rot, 0.0)


def _subtrees(parents):
    """``(desc, anc)``: each joint's subtree (ascending) and ancestors (parent first)."""
    J = len(parents)
    desc = [[] for _ in range(J)]
    anc = [[] for _ in range(J)]
    for d in range(J):
        p = parents[d]
        while p >= 0:
            desc[p].append(d)
            anc[d].append(p)
            p = parents[p]
    return desc, anc


@dataclass
class PoseObjective:
    """The clip-level objective ``Q`` of :func:`choose_bone_curves` over the candidate curves,
    and each bone's share of it.

    ``rot`` (J, NC) mean local angles of every candidate; ``wr``, ``wp`` the weights of the
    rotation and position parts (0 when a part is off or its reference error is 0); ``th``,
    ``sh`` the decoded translations / scales at the judged frames; ``p_src`` the source
    world positions there (None without the position part).
    """

    parents: np.ndarray
    cand: np.ndarray
    th: np.ndarray
    sh: np.ndarray | None
    rot: np.ndarray
    wr: float
    wp: float
    use_pos: bool
    p_src: np.ndarray | None
    desc: list
    anc: list
    memo: list = field(default_factory=list)
    rmat: dict = field(default_factory=dict)
    budget: int = POSE_MATRIX_BYTES

    @classmethod
    def of(cls, clip, inb, cand, th, sh, objective, wpos=1.0) -> "PoseObjective":
        """The objective at frames ``inb`` of candidates ``cand`` (M, J, NC, 4)."""
        parents = np.asarray(clip.skeleton.parents)
        J = cand.shape[1]
        H = clip.skeleton.height()
        anim = np.asarray(clip.animated_rotation, dtype=bool)
        A = max(1, int(np.count_nonzero(anim)))
        use_rot = objective in ("rot", "hybrid")
        use_pos = objective in ("pos", "hybrid") and J > 1
        rot = _mean_local_angles(clip.rotations[inb], cand, anim)
        desc, anc = _subtrees(parents)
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
        # a bone's position part depends only on the choices of its ancestors, itself and its
        # subtree: it is kept per bone under that key, shared by the passes and the starts
        # (the world transforms are the same function of the choices, so the same values)
        return cls(parents, cand, th, sh, rot, wr, wp, use_pos, p_src, desc, anc,
                   memo=[dict() for _ in range(J)])

    def clip_objective(self, pick) -> float:
        """``Q`` with every joint at its column ``pick`` (J,)."""
        J = len(pick)
        q = self.wr * float(self.rot[np.arange(J), pick].sum())
        if self.use_pos:
            _, pos = linear_forward(self.parents, self.cand[:, np.arange(J), pick], self.th, self.sh)
            q += self.wp * float(np.linalg.norm(pos - self.p_src, axis=-1).mean(axis=0).sum())
        return q

    def world(self, cur):
        """Decoded world transforms ``(linear, positions)`` of the current rotations."""
        return linear_forward(self.parents, cur, self.th, self.sh) if self.use_pos else None

    def update_world(self, world, cur, j):
        """``world`` after joint ``j``'s choice changed (its subtree recomputed in place)."""
        update_linear_forward(self.parents, [j] + self.desc[j], world[0], world[1], cur, self.th, self.sh)

    def bone_scores(self, j, pick, world, cur):
        """(NC,) bone ``j``'s share of ``Q`` for each of its candidates, the others at ``pick``."""
        s = self.wr * self.rot[j]
        dd = self.desc[j]
        if self.use_pos and dd:
            key = (tuple(pick[self.anc[j]]), int(pick[j]), tuple(pick[dd]))
            e = self.memo[j].get(key)
            if e is None:
                e = self._subtree_position_error(j, dd, world[0], world[1], cur)
                self.memo[j][key] = e
            s = s + self.wp * e / self.cand.shape[0]
        return s

    def _candidate_rows(self, j):
        """Rows (a, c) of bone ``j``'s candidate matrices: R_c[a, :] of every candidate c, so
        that one product per frame gives (R_c v)_a for all c (kept while the budget lasts)."""
        Rj = self.rmat.get(j)
        if Rj is None:
            M, NC = self.cand.shape[0], self.cand.shape[2]
            Rj = np.ascontiguousarray(np.swapaxes(qm.to_matrix(self.cand[:, j]), 1, 2)).reshape(M, 3 * NC, 3)
            if self.budget >= Rj.nbytes:
                self.rmat[j] = Rj
                self.budget -= Rj.nbytes
        return Rj

    def _subtree_position_error(self, j, dd, lin, pos, cur):
        """(NC,): sum over frames and the subtree ``dd`` of the world position error, for each
        of bone ``j``'s candidates."""
        M, NC = self.cand.shape[0], self.cand.shape[2]
        p = self.parents[j]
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
        off = np.swapaxes(pos[:, j][:, None] - self.p_src[:, dd], 1, 2)[:, :, None]
        n = len(dd)
        e = np.zeros(NC)
        Rj = self._candidate_rows(j)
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


def _descend(pose: PoseObjective, start, movable, passes):
    """Root-down coordinate descent from the columns ``start`` (J,): at every visit a bone
    takes the argmin of its score and keeps the reference (column 0) unless a candidate is
    lower by the relative margin.  Returns ``(pick, score, score_reference)``."""
    cand = pose.cand
    J = cand.shape[1]
    lev = depths(pose.parents)
    pick = start.copy()
    cur = cand[:, np.arange(J), pick].copy()
    score = np.zeros(J)
    score_ref = np.zeros(J)
    # decoded world transforms of the current choice, updated per changed subtree
    world = pose.world(cur)
    for _ in range(max(1, int(passes))):
        before = pick.copy()
        for L in range(int(lev.max()) + 1):
            for j in np.nonzero(lev == L)[0]:
                s = pose.bone_scores(j, pick, world, cur)
                b = int(np.argmin(s))
                k = b if (movable[j] and s[b] < s[0] * (1.0 - MARGIN)) else 0
                changed = k != pick[j]
                pick[j] = k
                score[j], score_ref[j] = s[k], s[0]
                cur[:, j] = cand[:, j, k]
                if changed and pose.use_pos:
                    pose.update_world(world, cur, j)
        if np.array_equal(pick, before):
            break
    return pick, score, score_ref


def choose_in_decoded_pose(pose: PoseObjective, keyed, offer: Offer, passes):
    """The choice: :func:`_descend` from the reference and, when rule 1 is offered, from
    every keyed bone at ``(1, 1, left)``, rule 1, scale 1; the start with the lower ``Q``
    wins.  Returns ``(pick (J,) columns, score, score_reference, Q)``."""
    J = pose.cand.shape[1]
    movable = np.zeros(J, dtype=bool)
    movable[keyed] = True
    starts = [np.zeros(J, dtype=np.int64)]
    if 1 in offer.rules:
        st = np.zeros(J, dtype=np.int64)
        st[keyed] = offer.first_block + 2 * offer.rules.index(1) * len(offer.scales)
        starts.append(st)
    best = None
    for st in starts:
        pick, score, score_ref = _descend(pose, st, movable, passes)
        q = pose.clip_objective(pick)
        if best is None or q < best[0]:
            best = (q, pick, score, score_ref)
    q, pick, score, score_ref = best
    return pick, score, score_ref, q
