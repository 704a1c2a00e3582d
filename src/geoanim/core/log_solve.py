"""The logarithm of an invariant metric on SO(3) from the identity: shooting with Newton's
method on :func:`geoanim.core.rigid_body.exp_id`, with continuation in the target and in the
metric where Newton alone does not converge.  The batched entry points are in
:mod:`geoanim.core.geodesic`."""

from __future__ import annotations

import numpy as np

from .rigid_body import exp_id, qconj, qexp, qlog, qmul

# ---------------------------------------------------------------------------
# log from the identity by shooting
# ---------------------------------------------------------------------------

def _rot_inv(q, v):
    """Rotate 3-vectors by the inverse of quaternions q (component tuples)."""
    w, x, y, z = q
    vx, vy, vz = v
    # t = 2 (-qv) × v ; v' = v + w t + (-qv) × t
    tx = 2.0 * (-y * vz + z * vy)
    ty = 2.0 * (-z * vx + x * vz)
    tz = 2.0 * (-x * vy + y * vx)
    return (vx + w * tx + (-y * tz + z * ty),
            vy + w * ty + (-z * tx + x * tz),
            vz + w * tz + (-x * ty + y * tx))


def _eval(u, I, r):
    """End point q = exp_id(u) and residual F = Log(q⁻¹ r)."""
    q = exp_id(u[0], u[1], u[2], *I)
    return qlog(*qmul(qconj(q), r)), q


def _norm3(f):
    return np.sqrt(f[0] * f[0] + f[1] * f[1] + f[2] * f[2])


def _inv3(J):
    a, b, c, d, e, f, g, h, i = J
    A = e * i - f * h
    B = f * g - d * i
    C = d * h - e * g
    det = a * A + b * B + c * C
    k = 1.0 / np.where(det == 0, 1e-300, det)
    return (A * k, (c * h - b * i) * k, (b * f - c * e) * k,
            B * k, (a * i - c * g) * k, (c * d - a * f) * k,
            C * k, (b * g - a * h) * k, (a * e - b * d) * k)


def _mat3(A, B):
    return tuple(A[3 * i] * B[j] + A[3 * i + 1] * B[3 + j] + A[3 * i + 2] * B[6 + j]
                 for i in range(3) for j in range(3))


def _fd_dir(u, I):
    """Unit direction e3 ∝ u × I⁻¹((I u) × u) of the forward-difference column,
    its step h and the mask where it is used (:func:`_step_matrix` and the line
    search's end points evaluated ahead both take them from here: the same bits)."""
    I1, I2, I3 = I
    ux, uy, uz = u
    mx, my, mz = I1 * ux, I2 * uy, I3 * uz
    d2 = ((my * uz - mz * uy) / I1, (mz * ux - mx * uz) / I2, (mx * uy - my * ux) / I3)
    d3 = (uy * d2[2] - uz * d2[1], uz * d2[0] - ux * d2[2], ux * d2[1] - uy * d2[0])
    nu_ = _norm3(u)
    n2 = _norm3(d2)
    n3 = _norm3(d3)
    good = (n3 > 1e-3 * nu_ * n2) & (nu_ > 1e-6)
    hs = 1e-7 * np.maximum(1.0, nu_)
    n3s = np.where(good, n3, 1.0)
    return tuple(d3[k] / n3s for k in range(3)), hs, good


_SPEC_MAX = 2048     # line search: evaluate the next Jacobian's end point ahead below this batch size ...
_SPEC_RN = 1e-7      # ... for elements whose residual is above this (else they converge)


def _step_matrix(u, I, q, JE_old=None, have_old=None, sy=None, pre=None):
    """Newton step matrix K (d = K F, u_new = u + d) and the Jacobian J_E of
    u -> end point (body frame), both as row-major 9-tuples.

    With ξ = q⁻¹ dq: two directions are exact from the symmetries of the
    problem: scaling u -> (1+ε) u moves the end point along the geodesic
    (δ1 = u, ξ1 = Ω(1) = I⁻¹ q⁻¹ (I u) q), and shifting the start along the
    geodesic (u -> Ω(ε)) gives δ2 = I⁻¹((I u) × u), ξ2 = Ω(1) - q⁻¹ u q.  The
    third direction δ3 ∝ δ1 × δ2 uses the previous iterate's J_E where given
    (``have_old``), else a forward difference.  Where δ1, δ2 are (nearly)
    parallel all three columns are forward differences along x, y, z.
    """
    I1, I2, I3 = I
    ux, uy, uz = u
    mx, my, mz = I1 * ux, I2 * uy, I3 * uz
    M1 = _rot_inv(q, (mx, my, mz))
    W1 = (M1[0] / I1, M1[1] / I2, M1[2] / I3)
    d2 = ((my * uz - mz * uy) / I1, (mz * ux - mx * uz) / I2, (mx * uy - my * ux) / I3)
    uq = _rot_inv(q, u)
    x2 = (W1[0] - uq[0], W1[1] - uq[1], W1[2] - uq[2])
    e3all, hs, good = _fd_dir(u, I)
    n = ux.shape[0]
    K = [np.zeros(n) for _ in range(9)]
    JE = [np.zeros(n) for _ in range(9)]
    qc = qconj(q)
    j = np.nonzero(good)[0]
    if j.size:
        e3 = tuple(c[j] for c in e3all)                     # unit direction
        x3 = [np.empty(j.size) for _ in range(3)]
        if have_old is None:
            fd = np.ones(j.size, dtype=bool)
        else:
            fd = ~have_old[j]
            o = np.nonzero(~fd)[0]
            if o.size:
                Jo = tuple(c[j[o]] for c in JE_old)
                eo = tuple(c[o] for c in e3)
                for k in range(3):
                    x3[k][o] = Jo[3 * k] * eo[0] + Jo[3 * k + 1] * eo[1] + Jo[3 * k + 2] * eo[2]
                if sy is not None:
                    # secant (Broyden) correction of the carried column: J s = y,
                    # applied along e3 only, so the exact columns stay exact
                    jo = j[o]
                    s_ = tuple(c[jo] for c in sy[:3])
                    y_ = tuple(c[jo] for c in sy[3:])
                    es = eo[0] * s_[0] + eo[1] * s_[1] + eo[2] * s_[2]
                    ok_ = np.abs(es) > 0.2 * _norm3(s_)
                    inv = np.where(ok_, 1.0 / np.where(ok_, es, 1.0), 0.0)
                    for k in range(3):
                        Js = Jo[3 * k] * s_[0] + Jo[3 * k + 1] * s_[1] + Jo[3 * k + 2] * s_[2]
                        x3[k][o] += (y_[k] - Js) * inv
        f = np.nonzero(fd)[0]
        if f.size:
            jf = j[f]
            h = hs[jf]
            if pre is not None and pre[1][jf].any():
                # end points exp(u + h e3) computed ahead by the line search
                # (same u, same expressions: the same bits)
                hp = pre[1][jf]
                qp = [c[jf].copy() for c in pre[0]]
                nf = np.nonzero(~hp)[0]
                if nf.size:
                    jn = jf[nf]
                    up = tuple(u[k][jn] + h[nf] * e3[k][f[nf]] for k in range(3))
                    qn = exp_id(*up, *_sub(I, jn))
                    for k in range(4):
                        qp[k][nf] = qn[k]
            else:
                up = tuple(u[k][jf] + h * e3[k][f] for k in range(3))
                qp = exp_id(*up, *_sub(I, jf))
            xf = qlog(*qmul(_sub(qc, jf), qp))
            for k in range(3):
                x3[k][f] = xf[k] / h
        Xi = (W1[0][j], x2[0][j], x3[0], W1[1][j], x2[1][j], x3[1], W1[2][j], x2[2][j], x3[2])
        De = (ux[j], d2[0][j], e3[0], uy[j], d2[1][j], e3[1], uz[j], d2[2][j], e3[2])
        Kj = _mat3(De, _inv3(Xi))
        Jj = _mat3(Xi, _inv3(De))
        for k in range(9):
            K[k][j] = Kj[k]
            JE[k][j] = Jj[k]
    j = np.nonzero(~good)[0]
    if j.size:
        cols = []
        for c in range(3):
            up = [u[k][j] for k in range(3)]
            up[c] = up[c] + hs[j]
            qp = exp_id(*up, *_sub(I, j))
            cols.append(tuple(x / hs[j] for x in qlog(*qmul(_sub(qc, j), qp))))
        Xi = (cols[0][0], cols[1][0], cols[2][0],
              cols[0][1], cols[1][1], cols[2][1],
              cols[0][2], cols[1][2], cols[2][2])
        Kj = _inv3(Xi)
        for k in range(9):
            K[k][j] = Kj[k]
            JE[k][j] = Xi[k]
    return K, JE


def _newton(r, I1, I2, I3, u, tol, max_iter, state=None, want_state=False):
    """Damped Newton on F(u) = Log(exp_id(u)⁻¹ r) = 0.

    With ξ = q⁻¹ dq the body-frame derivative of the end point,
    dF = -J_l(F)⁻¹ ξ, and J_l(F) F = F, so the exact Newton step is
    d = J⁻¹ F with J the Jacobian of u -> ξ (see :func:`_step_matrix`: two
    columns exact, the third by one forward difference at the first iterate and
    carried over from the previous iterate afterwards).  Steps are capped at
    1 rad and shortened (x 1/4, up to 5 times) until the residual decreases.  Whole-batch, with the active set compressed as
    elements converge.  Returns (u, residual, residual norm), and with
    ``want_state`` also ``(q,)``, the end points at u, which a following solve
    from the same u and metric takes as ``state`` instead of re-evaluating them.

    Small batches (per-call overhead dominates): the remaining step lengths of
    a line search are evaluated in one exp call (``_LS_FUSE``), and the
    full-step candidates' call also evaluates the forward-difference end point
    the next Jacobian needs (``_SPEC_MAX``); both give the same bits as the
    plain path.
    """
    I = (I1, I2, I3)
    n = u[0].shape[0]
    u = [c.copy() for c in u]
    JEall = [np.zeros(n) for _ in range(9)]
    have = np.zeros(n, dtype=bool)        # J_E of an earlier iterate stored
    SY = [np.zeros(n) for _ in range(6)]  # last step s and end-point change y
    if state is None:
        res, q = _eval(u, I, r)
    else:
        # same u and metric as the end of a previous solve (continuation in the
        # target): its end point carries over (the same bits as re-evaluating
        # it), only r changed.  (Carrying the Jacobian over too was tried: it
        # changes the continuation path and lost pairs at 170°.)
        q = tuple(c.copy() for c in state[0])
        res = qlog(*qmul(qconj(q), r))
    res = list(res)
    q = list(q)
    rn = _norm3(res)
    PQ = None                             # end points exp(u + h e3) evaluated ahead ...
    pre_ok = np.zeros(n, dtype=bool)      # ... valid for the current u
    act = np.nonzero(rn > tol)[0]
    for _it in range(max_iter):
        if act.size == 0:
            break
        a = act
        ua = [u[k][a] for k in range(3)]
        Ia = _sub(I, a)
        ra = _sub(r, a)
        f0 = _sub(res, a)
        rn0 = rn[a]
        K, JEa = _step_matrix(ua, Ia, _sub(q, a), _sub(JEall, a), have[a], _sub(SY, a),
                              None if PQ is None else (_sub(PQ, a), pre_ok[a]))
        pre_ok[a] = False
        for k in range(9):
            JEall[k][a] = JEa[k]
        d = tuple(K[3 * i] * f0[0] + K[3 * i + 1] * f0[1] + K[3 * i + 2] * f0[2] for i in range(3))
        dn = _norm3(d)
        sc = np.where(dn > 1.0, 1.0 / np.maximum(dn, 1e-300), 1.0)
        d = tuple(c * sc for c in d)
        lam = np.ones(a.size)
        pend = np.arange(a.size)
        newu = [c.copy() for c in ua]
        newf = [c.copy() for c in f0]
        newq = [c.copy() for c in _sub(q, a)]
        newrn = rn0.copy()
        moved = np.zeros(a.size, dtype=bool)

        def accept(gp, rows, cand, fc, qc, rc):
            """Elements ``gp`` take the candidates ``rows`` (a mask or indices)."""
            for k in range(3):
                newu[k][gp] = cand[k][rows]
                newf[k][gp] = fc[k][rows]
            for k in range(4):
                newq[k][gp] = qc[k][rows]
            newrn[gp] = rc[rows]
            moved[gp] = True

        spec = None
        for _ls in range(6):
            cand = [ua[k][pend] + lam[pend] * d[k][pend] for k in range(3)]
            if _ls == 0 and a.size <= _SPEC_MAX:
                # small batch (per-call overhead dominates): evaluate ahead, in
                # the same exp call, the forward-difference end point that the
                # next iteration's Jacobian needs at the full step
                e3c, hc, gc = _fd_dir(cand, Ia)
                long_ = (_norm3(tuple(cand[k] - ua[k] for k in range(3)))
                         > _CARRY * np.maximum(_norm3(cand), 0.1))
                spec = np.nonzero(gc & long_ & (rn0 > _SPEC_RN))[0]
                m_ = a.size
                allu = [np.concatenate((cand[k], cand[k][spec] + hc[spec] * e3c[k][spec]))
                        for k in range(3)]
                Iall = tuple(np.concatenate((c, c[spec])) for c in Ia)
                qall = exp_id(*allu, *Iall)
                qc = tuple(c[:m_] for c in qall)
                qs = tuple(c[m_:] for c in qall)
                fc = qlog(*qmul(qconj(qc), ra))
            else:
                fc, qc = _eval(cand, _sub(Ia, pend), _sub(ra, pend))
            rc = _norm3(fc)
            good = (rc < rn0[pend]) & np.isfinite(rc)
            gp = pend[good]
            if spec is not None and _ls == 0:
                # keep the speculative end points of the elements that moved
                if PQ is None:
                    PQ = tuple(np.zeros(n) for _ in range(4))
                acc_ = good[spec]
                ja = a[spec[acc_]]
                for k in range(4):
                    PQ[k][ja] = qs[k][acc_]
                pre_ok[ja] = True
            accept(gp, good, cand, fc, qc, rc)
            pend = pend[~good]
            if pend.size == 0:
                break
            lam[pend] *= 0.25
            nrest = 5 - _ls
            if 0 < nrest and pend.size * nrest <= _LS_FUSE:
                # few left: all remaining step lengths in one exp call (the
                # per-call overhead dominates); the first that decreases |F|
                # wins, exactly as the sequential search would choose
                m_ = pend.size
                lk = np.concatenate([lam[pend] * 0.25 ** i for i in range(nrest)])
                cand = [np.tile(ua[k][pend], nrest) + lk * np.tile(d[k][pend], nrest)
                        for k in range(3)]
                fc, qc = _eval(cand, tuple(np.tile(c[pend], nrest) for c in Ia),
                               tuple(np.tile(c[pend], nrest) for c in ra))
                rc = _norm3(fc)
                goodm = ((rc < np.tile(rn0[pend], nrest)) & np.isfinite(rc)).reshape(nrest, m_)
                anyg = goodm.any(axis=0)
                sel = np.argmax(goodm, axis=0) * m_ + np.arange(m_)
                sel = sel[anyg]
                accept(pend[anyg], sel, cand, fc, qc, rc)
                break
        yv = qlog(*qmul(qconj(_sub(q, a)), newq))
        for k in range(3):
            SY[k][a] = newu[k] - ua[k]
            SY[3 + k][a] = yv[k]
            u[k][a] = newu[k]
            res[k][a] = newf[k]
        for k in range(4):
            q[k][a] = newq[k]
        rn[a] = newrn
        # a failed line search with a transported column retries with a fresh one
        retry = ~moved & have[a]
        # carry J_E over only after a short step (its error is O(step))
        have[a] = moved & (_norm3(tuple(c[a] for c in SY[:3]))
                           <= _CARRY * np.maximum(_norm3(newu), 0.1))
        act = a[(moved | retry) & (newrn > tol)]
    if want_state:
        return u, res, rn, (q,)
    return u, res, rn


def _sub(t, j):
    return tuple(c[j] for c in t)


def _energy3(u, I1, I2, I3):
    return 0.5 * (I1 * u[0] * u[0] + I2 * u[1] * u[1] + I3 * u[2] * u[2])


def _cont_target(r, w, I, u_start, K, tol, max_iter):
    """Continuation in the target: solve exp_id(u) = Exp(s w), s = 1/K, ..., 1."""
    u = u_start
    st = None
    for k in range(1, K + 1):
        s = k / K
        rs = r if k == K else qexp(s * w[0], s * w[1], s * w[2])
        u, res, rn, st = _newton(rs, *I, u, tol if k == K else _STAGE_TOL,
                                 max_iter if k == K else _STAGE_ITER, st, True)
    return u, rn


def _cont_metric(r, w, I, K, tol, max_iter):
    """Continuation in the metric from the bi-invariant one: I(s) = I^s."""
    L = tuple(np.log(c) for c in I)
    u = w
    for k in range(1, K + 1):
        s = k / K
        Is = tuple(np.exp(s * c) for c in L)
        u, res, rn = _newton(r, *Is, u, tol if k == K else _STAGE_TOL,
                             max_iter if k == K else _STAGE_ITER)
    return u, rn


# shooting parameters (tuned on the benchmark batch and the 170° / [0.05, 20] test set)
_RESTART_STACK = 64    # fixed restarts: one stacked Newton batch up to this many elements
_FIRST_ITER = 8        # Newton iterations before an element goes to continuation
_CARRY = 0.02          # carry J_E over steps shorter than this fraction of |u|
_LS_FUSE = 4096       # line search: fuse the remaining step lengths below this many evaluations
_STAGE_TOL = 1e-3      # intermediate continuation stages: residual target ...
_STAGE_ITER = 4        # ... and iteration cap
_TARGET_K = (8, 32)    # stage counts of the continuation in the target
_METRIC_K = (4,)       # stage counts of the continuation in the metric


def _series_start(w, I1, I2, I3, want_mask=False):
    """Start for Newton from the series Log exp_id(u) = u + Ω1/2 + Ω2/6 + u×Ω1/12 + O(u⁴)
    (Ω1 = I⁻¹((Iu)×u), Ω2 = I⁻¹((IΩ1)×u + (Iu)×Ω1)), inverted by three
    fixed-point sweeps; used where the correction is < 0.3 |w| and the sweeps
    settle, else w itself."""
    u = w
    prev = w
    for _ in range(3):
        prev = u
        c = _series_corr(u, I1, I2, I3)
        u = (w[0] - c[0], w[1] - c[1], w[2] - c[2])
    c2 = _norm3(c)
    moved = _norm3(tuple(u[k] - prev[k] for k in range(3)))
    wn = _norm3(w)
    safe = (c2 <= 0.3 * wn) & (moved <= 0.1 * c2 + 1e-300)
    out = [np.where(safe, u[k], w[k]) for k in range(3)]
    # where the sweeps do not settle (strong anisotropy: their contraction
    # factor exceeds 1), invert the same series by Newton (cheap: no special
    # functions); used where that converges to a small correction
    j = np.nonzero(~safe & (wn > 0))[0]
    if j.size:
        wj = tuple(c[j] for c in w)
        Ij = (I1[j], I2[j], I3[j])
        uj = _series_newton(wj, Ij, _SERIES_NEWTON_ITER)
        cj = _norm3(tuple(uj[k] - wj[k] for k in range(3)))
        fj = _series_corr(uj, *Ij)
        rj = _norm3(tuple(uj[k] + fj[k] - wj[k] for k in range(3)))
        use = np.isfinite(rj) & (rj <= 1e-8 * wn[j]) & (cj <= _SERIES_NEWTON_MAX * wn[j])
        ju = j[use]
        for k in range(3):
            out[k][ju] = uj[k][use]
        if want_mask:
            mask = np.zeros(wn.shape, dtype=bool)
            mask[ju] = True
            return tuple(out), mask
    if want_mask:
        return tuple(out), np.zeros(wn.shape, dtype=bool)
    return tuple(out)


_SERIES_NEWTON_ITER = 6     # Newton iterations inverting the series start
_FAR = 0.3                  # (see log_id)
_SERIES_NEWTON_MAX = 0.5    # ... used where its correction is below this fraction of |w|


def _series_corr(u, I1, I2, I3):
    """Ω1/2 + Ω2/6 + u×Ω1/12 (the series of Log exp_id(u) - u to third order)."""
    ux, uy, uz = u
    mx, my, mz = I1 * ux, I2 * uy, I3 * uz
    ax = (my * uz - mz * uy) / I1
    ay = (mz * ux - mx * uz) / I2
    az = (mx * uy - my * ux) / I3
    nx, ny, nz = I1 * ax, I2 * ay, I3 * az
    bx = (ny * uz - nz * uy + my * az - mz * ay) / I1
    by = (nz * ux - nx * uz + mz * ax - mx * az) / I2
    bz = (nx * uy - ny * ux + mx * ay - my * ax) / I3
    cx = uy * az - uz * ay
    cy = uz * ax - ux * az
    cz = ux * ay - uy * ax
    return (0.5 * ax + bx / 6.0 + cx / 12.0, 0.5 * ay + by / 6.0 + cy / 12.0,
            0.5 * az + bz / 6.0 + cz / 12.0)


def _series_newton(w, I, iters):
    """Solve u + corr(u) = w by Newton from u = w (Jacobian by forward differences
    of the cubic series), elements leaving once |F| <= 1e-10 |w|."""
    uf = [c.copy() for c in w]
    wn = _norm3(w)
    act = np.arange(w[0].shape[0])
    for _ in range(iters):
        # elements drop out once converged (elementwise: no batch dependence)
        u = tuple(c[act] for c in uf)
        Ia = tuple(c[act] for c in I)
        f = _series_corr(u, *Ia)
        F = tuple(u[k] + f[k] - w[k][act] for k in range(3))
        more = ~(_norm3(F) <= 1e-10 * wn[act])      # (the series itself is far less exact)
        if not more.all():
            act = act[more]
            if act.size == 0:
                break
            u = tuple(c[more] for c in u)
            F = tuple(c[more] for c in F)
            Ia = tuple(c[more] for c in Ia)
            f = tuple(c[more] for c in f)
        h = 1e-6 * np.maximum(_norm3(u), 1e-3)
        ih = 1.0 / h
        cols = []
        for c in range(3):
            up = list(u)
            up[c] = u[c] + h
            fp = _series_corr(up, *Ia)
            cols.append(tuple((fp[k] - f[k]) * ih + (1.0 if k == c else 0.0) for k in range(3)))
        J = (cols[0][0], cols[1][0], cols[2][0],
             cols[0][1], cols[1][1], cols[2][1],
             cols[0][2], cols[1][2], cols[2][2])
        K = _inv3(J)
        for i in range(3):
            uf[i][act] = u[i] - (K[3 * i] * F[0] + K[3 * i + 1] * F[1] + K[3 * i + 2] * F[2])
    return tuple(uf)


def log_id(r, I1, I2, I3, tol=1e-11, max_iter=30):
    """Shooting log from the identity: u with exp_id(u) = r.  Returns (u 3-tuple, ok).

    Candidates (each a damped Newton solve), in this fixed order: Newton from
    the bi-invariant Log r; for elements that failed or whose energy exceeds
    that of the one-parameter-subgroup path (an upper bound of the minimum),
    continuation in the target (8 then 32 stages) and in the metric (4
    stages), for angles > 90° Newton from the long-way Log, and for what is
    still unsolved Newton from 8 fixed offsets around Log r (stopping at the
    first success).  The converged candidate of least energy wins (ties:
    first in that order).
    """
    I = (I1, I2, I3)
    w0 = qlog(*r)
    Ebound = _energy3(w0, *I) * (1.0 + 1e-9)
    g0, gn = _series_start(w0, I1, I2, I3, want_mask=True)
    u, res, rn = _newton(r, *I, g0, tol, min(max_iter, _FIRST_ITER))
    u = list(u)
    ok = rn <= tol
    E = np.where(ok, _energy3(u, *I), np.inf)
    # starts from the series inverted by Newton (strong anisotropy) that failed
    # or ended far from where they started: also Newton from Log r (the start
    # the sweeps fall back to), the least energy wins
    far = gn & (~ok | (_norm3(tuple(u[k] - g0[k] for k in range(3))) > _FAR * _norm3(w0)))
    j = np.nonzero(far)[0]
    suspect = np.zeros(far.shape, dtype=bool)
    if j.size:
        uc, resc, rnc = _newton(_sub(r, j), *_sub(I, j), _sub(w0, j), tol, min(max_iter, _FIRST_ITER))
        okc = rnc <= tol
        Ec = np.where(okc, _energy3(uc, *_sub(I, j)), np.inf)
        take = (okc & (Ec < E[j] * (1.0 - 1e-9))) | (~ok[j] & ~okc & (rnc < rn[j]))
        jj = j[take]
        for c in range(3):
            u[c][jj] = uc[c][take]
        E[jj] = Ec[take]
        rn[jj] = rnc[take]
        ok[jj] = okc[take]
        # where Newton from Log r fails, continuation runs as it would have
        suspect[j[~okc]] = True

    def consider(j, uc, rnc):
        okc = rnc <= tol
        Ec = np.where(okc, _energy3(uc, *(c[j] for c in I)), np.inf)
        take = okc & (Ec < E[j] * (1.0 - 1e-9))
        jj = j[take]
        for c in range(3):
            u[c][jj] = uc[c][take]
        E[jj] = Ec[take]
        # keep the best residual for elements with nothing converged
        nob = ~ok[j] & ~okc & (rnc < rn[j])
        jn = j[nob]
        for c in range(3):
            u[c][jn] = uc[c][nob]
        rn[jn] = rnc[nob]
        ok[j[okc]] = True

    # 1. continuation in the target for failures and suspicious energies
    j = np.nonzero(~ok | (E > Ebound) | suspect)[0]
    for K in _TARGET_K:
        if j.size == 0:
            break
        zero = np.zeros(j.size)
        uc, rnc = _cont_target(_sub(r, j), _sub(w0, j), _sub(I, j), [zero, zero, zero], K, tol, max_iter)
        consider(j, uc, rnc)
        suspect[:] = False
        j = np.nonzero(~ok | (E > Ebound))[0]
    # 2. continuation in the metric
    for K in _METRIC_K:
        j = np.nonzero(~ok)[0]
        if j.size == 0:
            break
        uc, rnc = _cont_metric(_sub(r, j), _sub(w0, j), _sub(I, j), K, tol, max_iter)
        consider(j, uc, rnc)
    # 3. the long way round for large angles
    th = _norm3(w0)
    j = np.nonzero(th > 0.5 * np.pi)[0]
    if j.size:
        f = (th[j] - 2.0 * np.pi) / th[j]
        wl = tuple(c[j] * f for c in w0)
        uc, resc, rnc = _newton(_sub(r, j), *_sub(I, j), wl, tol, max_iter)
        consider(j, uc, rnc)
        jf = j[~ok[j]]
        if jf.size:
            f = (th[jf] - 2.0 * np.pi) / th[jf]
            zero = np.zeros(jf.size)
            uc, rnc = _cont_target(_sub(r, jf), tuple(c[jf] * f for c in w0), _sub(I, jf),
                                   [zero, zero, zero], 16, tol, max_iter)
            consider(jf, uc, rnc)
    # 4. fixed restarts around Log r for what is left (folds of the continuation paths)
    j = np.nonzero(~ok)[0]
    if 0 < j.size <= _RESTART_STACK:
        # few left: all restarts in one Newton batch (per-call overhead
        # dominates), then taken in order for the elements still failing:
        # the same results as the sequential loop below
        nr = len(_RESTARTS)
        m_ = j.size
        scale = np.maximum(th[j], 0.3)
        st = tuple(np.concatenate([w0[k][j] + scale * dlt[k] for dlt in _RESTARTS]) for k in range(3))
        jt = np.tile(j, nr)
        uc, resc, rnc = _newton(_sub(r, jt), *_sub(I, jt), st, tol, min(max_iter, 15))
        for i in range(nr):
            if j.size == 0:
                break
            rows = i * m_ + np.searchsorted(jt[:m_], j)   # rows of the still-failing elements
            consider(j, tuple(c[rows] for c in uc), rnc[rows])
            j = j[~ok[j]]
        j = j[:0]
    if j.size:
        for dlt in _RESTARTS:
            if j.size == 0:
                break
            scale = np.maximum(th[j], 0.3)   # (codec helper: recomputed as j shrinks)
            st = tuple(w0[k][j] + scale * dlt[k] for k in range(3))
            uc, resc, rnc = _newton(_sub(r, j), *_sub(I, j), st, tol, min(max_iter, 15))
            consider(j, uc, rnc)
            j = j[~ok[j]]
    bad = ~ok & ~(np.isfinite(u[0]) & np.isfinite(u[1]) & np.isfinite(u[2]))
    for k in range(3):
        u[k] = np.where(bad, w0[k], u[k])
    return tuple(u), ok


# deterministic restart offsets (relative to max(|Log r|, 0.3)), fixed once
_RESTARTS = tuple(tuple(c) for c in 0.7 * np.random.default_rng(20261213).normal(size=(8, 3)))



