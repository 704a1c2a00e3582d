"""Tests of geoanim.core.geodesic: exp / log / geodesic of invariant metrics on SO(3)."""

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from geoanim.core import geodesic as G
from geoanim.core import log_solve as LS
from geoanim.core import rigid_body as RB
from geoanim.core import quaternion as Q
from geoanim.errors import GeoanimError
from conftest import loguniform, rand_pairs as _pairs, rand_quat, rand_rotvec


# ---------------------------------------------------------------------------
# independent reference: scipy DOP853 on (q, Ω), left-invariant from identity
# ---------------------------------------------------------------------------

def ref_exp_id(u, I, t=1.0, rtol=1e-13, atol=1e-13):
    I = np.asarray(I, float)

    def f(_, y):
        w, x, yy, z = y[:4]
        W = y[4:]
        dW = np.cross(I * W, W) / I
        a, b, c = W
        dq = 0.5 * np.array([-x * a - yy * b - z * c, w * a + yy * c - z * b,
                             w * b - x * c + z * a, w * c + x * b - yy * a])
        return np.concatenate([dq, dW])

    sol = solve_ivp(f, (0.0, t), np.concatenate([[1.0, 0, 0, 0], u]), method="DOP853",
                    rtol=rtol, atol=atol)
    q = sol.y[:4, -1]
    return q / np.linalg.norm(q), sol.y[4:, -1]




# ---------------------------------------------------------------------------
# conventions
# ---------------------------------------------------------------------------

def test_biinvariant_is_group_exp_both_sides():
    rng = np.random.default_rng(1)
    p = rand_quat(rng, 500)
    v = rand_rotvec(rng, 500, 3.0)
    assert Q.angle(G.exp(p, v, 1, 1, "left"), Q.mul(p, Q.from_rotvec(v))).max() < 1e-12
    assert Q.angle(G.exp(p, v, 1, 1, "right"), Q.mul(Q.from_rotvec(v), p)).max() < 1e-12


def test_biinvariant_geodesic_is_slerp():
    rng = np.random.default_rng(2)
    p = rand_quat(rng, 300)
    q = Q.mul(p, Q.from_rotvec(rand_rotvec(rng, 300, 3.0)))
    t = np.linspace(0, 1, 7)
    for side in ("left", "right"):
        g = G.geodesic(p, q, 1.0, 1.0, side, t)
        ref = Q.slerp(p[:, None], q[:, None], t[None, :])
        assert g.shape == (300, 7, 4)
        assert Q.angle(g, ref).max() < 1e-12


def test_velocity_convention_right_is_spatial():
    # d/dt exp(p, t v) at t=0 equals ½ (0,v) p for right, ½ p (0,v) for left
    rng = np.random.default_rng(3)
    p = rand_quat(rng, 50)
    v = rand_rotvec(rng, 50, 2.0)
    b, g = 3.0, 0.3
    h = 1e-6
    for side in ("left", "right"):
        d = (G.sample(p, v, b, g, side, h) - G.sample(p, v, b, g, side, -h)) / (2 * h)
        vq = np.concatenate([np.zeros((50, 1)), v], axis=1)
        ref = 0.5 * (Q.mul(p, vq) if side == "left" else Q.mul(vq, p))
        assert np.abs(d - ref).max() < 1e-8


def test_left_right_inversion_identity():
    rng = np.random.default_rng(4)
    n = 200
    p = rand_quat(rng, n)
    q = Q.mul(p, Q.from_rotvec(rand_rotvec(rng, n, 1.5)))
    b = loguniform(rng, 0.1, 10, n)
    g = loguniform(rng, 0.1, 10, n)
    t = np.linspace(0, 1, 5)
    gr = G.geodesic(p, q, b, g, "right", t)
    gl = G.geodesic(Q.conj(p), Q.conj(q), b, g, "left", t)
    assert Q.angle(gr, Q.conj(gl)).max() < 1e-10
    # and the velocities: v_right(p, q) = -v_left(p⁻¹, q⁻¹)
    vr, okr = G.log(p, q, b, g, "right")
    vl, okl = G.log(Q.conj(p), Q.conj(q), b, g, "left")
    assert okr.all() and okl.all()
    assert np.abs(vr + vl).max() < 1e-9


# ---------------------------------------------------------------------------
# exp accuracy
# ---------------------------------------------------------------------------

def test_exp_matches_dop853():
    rng = np.random.default_rng(5)
    n = 60
    u = rand_rotvec(rng, n, np.pi)
    u[:6] *= np.pi / np.linalg.norm(u[:6], axis=1, keepdims=True)
    b = loguniform(rng, 0.05, 20, n)
    g = loguniform(rng, 0.05, 20, n)
    b[:4] = [0.05, 20, 0.05, 20]
    g[:4] = [20, 0.05, 0.05, 20]
    got = G.exp(Q.identity((n,)), u, b, g, "left")
    for i in range(n):
        ref, _ = ref_exp_id(u[i], [1.0, b[i], g[i]])
        assert Q.angle(got[i], ref) < 1e-9, (u[i], b[i], g[i])


def test_symmetric_top_closed_form():
    # beta = gamma: R(t) = Exp(t m / I⊥) Exp(t w e_x), w = (1/I_x - 1/I⊥) m_x
    rng = np.random.default_rng(6)
    n = 100
    u = rand_rotvec(rng, n, np.pi)
    b = loguniform(rng, 0.05, 20, n)
    for t in (0.3, 1.0):
        got = G.sample(Q.identity((n,)), u, b, b, "left", t)
        m = u * np.stack([np.ones(n), b, b], axis=1)
        w = (1.0 - 1.0 / b) * m[:, 0]
        ex = np.zeros((n, 3))
        ex[:, 0] = t * w
        ref = Q.mul(Q.from_rotvec(t * m / b[:, None]), Q.from_rotvec(ex))
        assert Q.angle(got, ref).max() < 1e-12
        # symmetric path agrees with the general exact path just off symmetry
        near = G.sample(Q.identity((n,)), u, b, b * (1 + 1e-7), "left", t)
        assert Q.angle(got, near).max() < 1e-5


def test_exp_matches_dop853_special_regions():
    """Near-separatrix (rotation close to the middle axis), near-symmetric
    metrics, tiny and exactly principal-axis velocities, times t != 1."""
    rng = np.random.default_rng(15)
    cases = []
    for _ in range(8):   # near the middle axis: I = (1, 3, 9), u ~ e_y + small
        e = rng.normal(size=3) * 10.0 ** rng.uniform(-9, -2)
        cases.append((np.array([0.0, 2.5, 0.0]) + e, 3.0, 9.0))
    for _ in range(8):   # middle axis x: I = (1, 0.2, 7)
        e = rng.normal(size=3) * 10.0 ** rng.uniform(-9, -2)
        cases.append((np.array([3.0, 0.0, 0.0]) + e, 0.2, 7.0))
    for _ in range(8):   # near-symmetric
        u = rand_rotvec(rng, 1, np.pi)[0]
        b = float(loguniform(rng, 0.05, 20, 1)[0])
        cases.append((u, b, b * (1 + 10.0 ** rng.uniform(-12, -3))))
        cases.append((u, 1.0 + 10.0 ** rng.uniform(-12, -3), b))
    cases.append((np.array([1e-9, 2e-9, -1e-9]), 5.0, 0.1))
    cases.append((np.array([0.0, 0.0, 3.0]), 5.0, 0.1))
    cases.append((np.array([0.0, 3.0, 0.0]), 5.0, 0.1))   # exactly the middle axis
    cases.append((np.array([0.0, 0.0, 0.0]), 5.0, 0.1))
    u = np.array([c[0] for c in cases])
    b = np.array([c[1] for c in cases])
    g = np.array([c[2] for c in cases])
    for t in (1.0, 0.37):
        got = G.sample(Q.identity((len(cases),)), u, b, g, "left", t)
        for i in range(len(cases)):
            ref, _ = ref_exp_id(u[i], [1.0, b[i], g[i]], t=t)
            assert Q.angle(got[i], ref) < 1e-9, cases[i]


def _body_velocity(p, v, b, g, t, h):
    """Ω(t) = d/ds Log(q(t)⁻¹ q(t+s)) at s=0: 8th-order central stencil at h
    and h/2, Richardson-combined (error O(h^10))."""
    c = np.array([1 / 280, -4 / 105, 1 / 5, -4 / 5, 0, 4 / 5, -1 / 5, 4 / 105, -1 / 280])
    q0 = G.sample(p, v, b, g, "left", t)

    def d(hh):
        om = 0.0
        for k, ck in zip(range(-4, 5), c):
            if ck:
                qk = G.sample(p, v, b, g, "left", t + k * hh)
                om = om + ck * Q.to_rotvec(Q.mul(Q.conj(q0), qk))
        return om / hh[..., None]

    return q0, (256.0 * d(0.5 * h) - d(h)) / 255.0


def test_energy_and_spatial_momentum_conserved():
    rng = np.random.default_rng(9)
    n = 200
    v = rand_rotvec(rng, n, np.pi)
    b = loguniform(rng, 0.05, 20, n)
    g = loguniform(rng, 0.05, 20, n)
    p = Q.identity((n,))
    Imat = np.stack([np.ones(n), b, g], axis=1)
    rate = np.linalg.norm(v, axis=1) * np.sqrt(np.maximum(np.maximum(b, g), 1) / np.minimum(np.minimum(b, g), 1))
    h = 0.1 / np.maximum(rate, 1.0)
    E0 = G.energy(v, b, g)
    m0 = Imat * v
    for t in (0.5, 1.0):
        q, om = _body_velocity(p, v, b, g, np.full(n, t), h)
        E = 0.5 * np.sum(om * Imat * om, axis=1)
        m = Q.rotate(q, Imat * om)
        assert np.max(np.abs(E - E0) / E0) < 1e-10
        assert np.max(np.linalg.norm(m - m0, axis=1) / np.linalg.norm(m0, axis=1)) < 1e-10


def test_energy_function():
    rng = np.random.default_rng(10)
    v = rng.normal(size=(4, 5, 3))
    b, g = 0.3, np.full((4, 5), 2.0)
    e = G.energy(v, b, g)
    assert e.shape == (4, 5)
    assert np.allclose(e, 0.5 * (v[..., 0] ** 2 + 0.3 * v[..., 1] ** 2 + 2.0 * v[..., 2] ** 2))
    # right: energy of the spatial velocity equals that of the inverted left curve
    p = rand_quat(rng, 20)
    q = Q.mul(Q.from_rotvec(rand_rotvec(rng, 20, 1.0)), p)
    vr, ok = G.log(p, q, 3.0, 0.2, "right")
    vl, ok2 = G.log(Q.conj(p), Q.conj(q), 3.0, 0.2, "left")
    assert ok.all() and ok2.all()
    assert np.allclose(G.energy(vr, 3.0, 0.2), G.energy(vl, 3.0, 0.2), rtol=1e-9)


# ---------------------------------------------------------------------------
# log
# ---------------------------------------------------------------------------

def test_log_roundtrip_small_batch_mixed():
    rng = np.random.default_rng(7)
    n = 2000
    p = rand_quat(rng, n)
    q = Q.mul(p, Q.from_rotvec(rand_rotvec(rng, n, np.pi / 2)))
    b = loguniform(rng, 0.3, 3, n)
    g = loguniform(rng, 0.3, 3, n)
    s = rng.integers(0, 2, n)
    v, ok = G.log(p, q, b, g, s)
    assert ok.all()
    assert Q.angle(G.exp(p, v, b, g, s), q).max() < 1e-9


def test_log_roundtrip_100k_up_to_90deg():
    rng = np.random.default_rng(11)
    p, q, b, g, s = _pairs(rng, 100_000, np.pi / 2, 0.1, 10)
    v, ok = G.log(p, q, b, g, s)
    assert ok.all()
    assert np.isfinite(v).all()
    assert Q.angle(G.exp(p, v, b, g, s), q).max() < 1e-9


def test_log_roundtrip_up_to_170deg_extreme_metrics():
    rng = np.random.default_rng(12)
    n = 20_000
    p, q, b, g, s = _pairs(rng, n, np.radians(170), 0.05, 20)
    v, ok = G.log(p, q, b, g, s)
    assert np.isfinite(v).all()
    assert ok.mean() >= 0.999
    err = Q.angle(G.exp(p, v, b, g, s), q)
    assert err[ok].max() < 1e-9          # every ok one is right,
    assert np.all(err[~ok] > 1e-11)      # every wrong one is reported


def test_log_least_energy_among_candidates():
    # exp along a long velocity lands on q; log must return a geodesic to q with
    # energy no larger than the one we started from
    rng = np.random.default_rng(13)
    n = 300
    v0 = rand_rotvec(rng, n, 1.0) * 3.0
    b = loguniform(rng, 0.2, 5, n)
    g = loguniform(rng, 0.2, 5, n)
    p = rand_quat(rng, n)
    q = G.exp(p, v0, b, g, "left")
    v, ok = G.log(p, q, b, g, "left")
    assert ok.all()
    assert Q.angle(G.exp(p, v, b, g, "left"), q).max() < 1e-9
    assert np.all(G.energy(v, b, g) <= G.energy(v0, b, g) * (1 + 1e-9))


def test_not_ok_is_reported_not_nan():
    rng = np.random.default_rng(14)
    p, q, b, g, s = _pairs(rng, 50, np.radians(170), 0.05, 20)
    q[0] = p[0]    # trivially solvable one
    v, ok = G.log(p, q, b, g, s, max_iter=0)  # no Newton iteration allowed: cannot converge
    assert ok[0] and not ok[1:].any()
    assert np.isfinite(v).all()
    with pytest.raises(GeoanimError):
        G.log(p, q, b, g, s, tol=-1.0)
    with pytest.raises(GeoanimError):
        G.log(p, q, b, g, s, max_iter=-1)
    pts = G.geodesic(p, q, b, g, s, np.linspace(0, 1, 3))
    assert np.isfinite(pts).all()


def test_deterministic_and_elementwise():
    rng = np.random.default_rng(16)
    p, q, b, g, s = _pairs(rng, 1500, np.radians(150), 0.05, 20)
    v1, ok1 = G.log(p, q, b, g, s)
    v2, ok2 = G.log(p, q, b, g, s)
    assert v1.tobytes() == v2.tobytes() and ok1.tobytes() == ok2.tobytes()
    idx = np.arange(0, 1500, 7)
    v3, ok3 = G.log(p[idx], q[idx], b[idx], g[idx], s[idx])
    assert v3.tobytes() == v1[idx].tobytes() and (ok3 == ok1[idx]).all()
    t = rng.uniform(0, 1, 1500)
    a1 = G.sample(p, v1, b, g, s, t)
    a2 = G.sample(p[idx], v1[idx], b[idx], g[idx], s[idx], t[idx])
    assert a1[idx].tobytes() == a2.tobytes()


def test_shapes_and_broadcasting():
    rng = np.random.default_rng(8)
    p = rand_quat(rng, 6).reshape(2, 3, 4)
    q = Q.mul(p, Q.from_rotvec(rand_rotvec(rng, 6, 1.0).reshape(2, 3, 3)))
    b = np.array([0.5, 1.0, 2.0])
    s = np.array([[0], [1]])
    v, ok = G.log(p, q, b, 0.7, s)
    assert v.shape == (2, 3, 3) and ok.shape == (2, 3) and ok.all()
    assert G.exp(p, v, b, 0.7, s).shape == (2, 3, 4)
    assert G.geodesic(p, q, b, 0.7, s, 0.5).shape == (2, 3, 4)
    assert G.geodesic(p, q, b, 0.7, s, np.linspace(0, 1, 5)).shape == (2, 3, 5, 4)
    assert G.sample(p, v, b, 0.7, s, np.full((2, 3), 0.25)).shape == (2, 3, 4)
    assert G.energy(v, b, 0.7).shape == (2, 3)
    g = G.geodesic(p, q, b, 0.7, s, np.array([0.0, 1.0]))
    assert Q.angle(g[..., 0, :], p).max() < 1e-12
    assert Q.angle(g[..., 1, :], q).max() < 1e-9


def test_bad_input_raises():
    p = Q.identity((2,))
    with pytest.raises(GeoanimError):
        G.exp(p, np.zeros((2, 3)), -1.0, 1.0, "left")
    with pytest.raises(GeoanimError):
        G.exp(p, np.zeros((2, 3)), 1.0, 1.0, "up")
    with pytest.raises(GeoanimError):
        G.exp(p, np.zeros((2, 2)), 1.0, 1.0, "left")
    with pytest.raises(GeoanimError):
        G.exp(p, np.zeros((3, 3)), 1.0, 1.0, "left")
    with pytest.raises(GeoanimError):
        G.log(p, p * 2.0, 1.0, 1.0, "left")


def test_prepared_geodesics_match_sample():
    rng = np.random.default_rng(17)
    n = 3000
    p = rand_quat(rng, n)
    v = rand_rotvec(rng, n, 3.0)
    b = loguniform(rng, 0.05, 20, n)
    g = loguniform(rng, 0.05, 20, n)
    b[:300] = g[:300]                       # some symmetric tops in the batch
    g[300:400] = 1.0
    s = rng.integers(0, 2, n)
    geo = G.Geodesics(p, v, b, g, s)
    assert geo.shape == (n,)
    t = rng.uniform(-0.5, 1.5, n)
    assert Q.angle(geo.sample(t), G.sample(p, v, b, g, s, t)).max() < 1e-12
    assert Q.angle(geo.sample(0.0), p).max() < 1e-14
    idx = rng.integers(0, n, (40, 250))
    tt = rng.uniform(0, 1, (40, 250))
    got = geo.sample(tt, index=idx)
    assert got.shape == (40, 250, 4)
    ref = G.sample(p[idx], v[idx], b[idx], g[idx], s[idx], tt)
    assert Q.angle(got, ref).max() < 1e-12
    with pytest.raises(GeoanimError):
        geo.sample(tt, index=idx + n)
    with pytest.raises(GeoanimError):
        geo.sample(np.zeros(7))


# ---------------------------------------------------------------------------
# speed paths (benchmarks/bench_geodesic.py): each agrees with the plain path
# ---------------------------------------------------------------------------

def test_fused_line_search_matches_sequential(monkeypatch):
    # the line search evaluates the remaining step lengths in one exp call when
    # few elements are left; it must choose exactly what the sequential one does
    rng = np.random.default_rng(21)
    p, q, b, g, s = _pairs(rng, 600, np.radians(120), 0.05, 20)
    v1, ok1 = G.log(p, q, b, g, s)
    monkeypatch.setattr(LS, "_LS_FUSE", 0)
    v2, ok2 = G.log(p, q, b, g, s)
    assert ok1.mean() > 0.99
    assert (ok1 == ok2).all()
    assert v1.tobytes() == v2.tobytes()


def test_series_start_newton_inverts_series_and_falls_back():
    rng = np.random.default_rng(22)
    n = 4000
    w = tuple(rand_rotvec(rng, n, 0.8).T.copy())
    I = (np.ones(n), loguniform(rng, 0.1, 10, n), loguniform(rng, 0.1, 10, n))
    u, used = LS._series_start(w, *I, want_mask=True)
    assert 0 < used.sum() < n
    c = LS._series_corr(u, *I)
    res = np.sqrt(sum((u[k] + c[k] - w[k]) ** 2 for k in range(3)))
    wn = np.sqrt(sum(x * x for x in w))
    assert (res[used] <= 1e-8 * wn[used]).all()
    # the start is a better guess than Log r where used: smaller exact residual
    r = RB.qexp(*w)
    f_u = RB.qlog(*RB.qmul(RB.qconj(RB.exp_id(*u, *I)), r))
    f_w = RB.qlog(*RB.qmul(RB.qconj(RB.exp_id(*w, *I)), r))
    nu_ = np.sqrt(sum(x * x for x in f_u))[used]
    nw_ = np.sqrt(sum(x * x for x in f_w))[used]
    assert np.median(nu_ / nw_) < 0.5
    # log results: the lowest-energy solution is not worse than from Log r alone
    p = rand_quat(rng, 3000)
    q = Q.mul(p, Q.from_rotvec(rand_rotvec(rng, 3000, 1.2)))
    b, g = loguniform(rng, 0.1, 10, 3000), loguniform(rng, 0.1, 10, 3000)
    v, ok = G.log(p, q, b, g, "left")
    assert ok.all()
    assert Q.angle(G.exp(p, v, b, g, "left"), q).max() < 1e-10


def test_sncndn_fixed_duplications_match_ellipj():
    from scipy import special
    rng = np.random.default_rng(23)
    x = rng.uniform(-2.5, 2.5, 50_000)
    x[:2000] *= 1e-7
    m = rng.uniform(0, 1, x.size)
    m[:1000] = 1 - 1e-12
    m[1000:1500] = 0.0
    s, c, d = RB._sncndn(x, m)
    S, C, D, _ = special.ellipj(x, m)
    assert max(np.abs(s - S).max(), np.abs(c - C).max(), np.abs(d - D).max()) < 5e-14
    # elementwise: a sub-block gives the same bits
    s2, c2, d2 = RB._sncndn(x[::13], m[::13])
    assert s2.tobytes() == s[::13].tobytes() and d2.tobytes() == d[::13].tobytes()
    # out-of-range arguments take per-element duplication counts
    xl = np.array([0.01, 1.0, 5.0, -7.0])
    ml = np.array([0.3, 0.9, 0.5, 0.1])
    sl, cl, dl = RB._sncndn(xl, ml)
    Sl, Cl, Dl, _ = special.ellipj(xl, ml)
    assert np.abs(sl - Sl).max() < 1e-12 and np.abs(dl - Dl).max() < 1e-12


def test_exp_mixed_sides_one_pass_composition():
    rng = np.random.default_rng(24)
    n = 2000
    p = rand_quat(rng, n)
    v = rand_rotvec(rng, n, 2.5)
    b, g = loguniform(rng, 0.1, 10, n), loguniform(rng, 0.1, 10, n)
    s = rng.integers(0, 2, n)
    got = G.exp(p, v, b, g, s)
    for side in (0, 1):
        j = s == side
        e = RB.exp_id(*(((-1.0) ** side) * v[j]).T.copy(), np.ones(j.sum()), b[j], g[j])
        e = np.stack(e, axis=-1)
        ref = Q.mul(p[j], e) if side == 0 else Q.mul(Q.conj(e), p[j])
        assert Q.angle(got[j], ref).max() < 1e-14
    t = rng.uniform(-1, 2, n)
    assert G.sample(p, v, b, g, s, t).tobytes() == G.exp(p, v * t[:, None], b, g, s).tobytes()


def test_stacked_restarts_match_sequential(monkeypatch):
    # the fixed restarts run as one stacked batch for few elements; the result
    # must be the one of the sequential loop (first success in order)
    rng = np.random.default_rng(25)
    p, q, b, g, s = _pairs(rng, 4000, np.radians(170), 0.05, 20)
    calls = []
    orig = LS._newton

    def counting(r, *a, **k):
        calls.append(r[0].shape[0])
        return orig(r, *a, **k)

    monkeypatch.setattr(LS, "_newton", counting)
    v1, ok1 = G.log(p, q, b, g, s)
    n_stacked = len(calls)
    monkeypatch.setattr(LS, "_RESTART_STACK", 0)
    calls.clear()
    v2, ok2 = G.log(p, q, b, g, s)
    assert len(calls) > n_stacked          # the restarts were reached and stacked
    assert (ok1 == ok2).all()
    assert v1.tobytes() == v2.tobytes()
