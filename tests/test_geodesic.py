"""Tests of geoanim.geodesic: exp / log / geodesic of invariant metrics on SO(3)."""

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from geoanim import geodesic as G
from geoanim import quaternion as Q
from geoanim.errors import GeoanimError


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


def rand_quat(rng, n):
    return Q.normalize(rng.normal(size=(n, 4)))


def rand_rotvec(rng, n, max_angle):
    return Q.normalize(rng.normal(size=(n, 3))) * rng.uniform(0, max_angle, (n, 1))


def loguniform(rng, lo, hi, n):
    return np.exp(rng.uniform(np.log(lo), np.log(hi), n))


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
