"""Interpolation methods and keyframe selection (geoanim.curves.interpolation)."""

import sys
import types

import numpy as np
import pytest
from scipy.spatial.transform import RotationSpline, Slerp

import geoanim.core
from geoanim.curves import interpolation as I
from geoanim.core import quaternion as qm
from geoanim.errors import GeoanimError


# --- independent quaternion helpers (plain numpy, written for the tests) -----

def hprod(a, b):
    a0, a1, a2, a3 = a
    b0, b1, b2, b3 = b
    return np.array([a0 * b0 - a1 * b1 - a2 * b2 - a3 * b3,
                     a0 * b1 + a1 * b0 + a2 * b3 - a3 * b2,
                     a0 * b2 - a1 * b3 + a2 * b0 + a3 * b1,
                     a0 * b3 + a1 * b2 - a2 * b1 + a3 * b0])


def hconj(a):
    return np.array([a[0], -a[1], -a[2], -a[3]])


def hlog(a):
    """Quaternion log of a unit quaternion: the pure quaternion (0, theta n)."""
    th = np.arccos(np.clip(a[0], -1, 1))
    s = np.sin(th)
    if s < 1e-15:
        return np.zeros(4)
    return np.concatenate([[0.0], th * a[1:] / s])


def hexp(p):
    th = np.linalg.norm(p[1:])
    if th < 1e-15:
        return np.array([1.0, 0, 0, 0])
    return np.concatenate([[np.cos(th)], np.sin(th) * p[1:] / th])


def hslerp(a, b, h):
    return hprod(a, hexp(h * hlog(hprod(hconj(a), b))))


def axis_angle(axis, deg):
    axis = np.asarray(axis, float) / np.linalg.norm(axis)
    h = np.radians(deg) / 2
    return np.concatenate([[np.cos(h)], np.sin(h) * axis])


def exact_up_to_sign(a, b):
    a, b = np.asarray(a), np.asarray(b)
    return bool(np.all(np.all(a == b, axis=-1) | np.all(a == -b, axis=-1)))


def same_rot(a, b):
    """Max |1 - |dot|| over the last axis (0 when a == ±b)."""
    d = np.abs(np.sum(np.asarray(a) * np.asarray(b), axis=-1))
    return float(np.max(np.abs(1 - d)))


def random_keys(K, J, seed, spread=1.0):
    """Keys with moderate steps (a random walk of rotation vectors)."""
    rng = np.random.default_rng(seed)
    steps = rng.normal(scale=spread, size=(K, J, 3))
    q = qm.from_rotvec(steps[0])[None]
    out = [q[0]]
    for k in range(1, K):
        out.append(qm.mul(out[-1], qm.from_rotvec(steps[k])))
    return np.stack(out)


KT = np.array([0.0, 0.4, 1.0, 1.25, 2.0, 3.1])


# --- keyframe selection -----------------------------------------------------

def test_keyframe_indices_step():
    assert I.keyframe_indices(10, step=4).tolist() == [0, 4, 8, 9]
    assert I.keyframe_indices(9, step=4).tolist() == [0, 4, 8]
    assert I.keyframe_indices(9).tolist() == [0, 4, 8]          # DEFAULT_STEP = 4
    assert I.DEFAULT_STEP == 4
    assert I.keyframe_indices(5, step=1).tolist() == [0, 1, 2, 3, 4]
    assert I.keyframe_indices(1, step=3).tolist() == [0]
    assert I.keyframe_indices(2, step=8).tolist() == [0, 1]


def test_keyframe_indices_rate():
    assert I.keyframe_indices(11, rate=1.0).tolist() == list(range(11))
    idx = I.keyframe_indices(101, rate=0.25)
    assert idx[0] == 0 and idx[-1] == 100 and len(idx) == 25
    assert np.all(np.diff(idx) > 0)
    assert np.ptp(np.diff(idx)) <= 1                           # uniformly spaced
    assert I.keyframe_indices(10, rate=0.01).tolist() == [0, 9]  # at least two keys
    assert I.keyframe_indices(1, rate=0.5).tolist() == [0]
    assert np.array_equal(I.keyframe_indices(777, rate=0.3), I.keyframe_indices(777, rate=0.3))


@pytest.mark.parametrize("kw", [dict(step=0), dict(step=2.5), dict(rate=0.0), dict(rate=1.5),
                                dict(rate=float("nan")), dict(step=2, rate=0.5)])
def test_keyframe_indices_bad(kw):
    with pytest.raises(GeoanimError):
        I.keyframe_indices(10, **kw)


def test_keyframe_indices_bad_frames():
    for f in (0, -3, 2.5):
        with pytest.raises(GeoanimError):
            I.keyframe_indices(f)


# --- methods against references -------------------------------------------------

def test_slerp_equals_scipy():
    kq = random_keys(len(KT), 3, 1)
    t = np.linspace(0, KT[-1], 57)
    out = I.interpolate("slerp", KT, kq, t)
    for j in range(3):
        ref = qm.from_scipy(Slerp(KT, qm.to_scipy(kq[:, j]))(t))
        assert same_rot(out[:, j], ref) < 1e-12


def test_spline_equals_rotation_spline():
    kq = random_keys(len(KT), 2, 2)
    t = np.linspace(0, KT[-1], 41)
    out = I.interpolate("spline", KT, kq, t)
    for j in range(2):
        ref = qm.from_scipy(RotationSpline(KT, qm.to_scipy(kq[:, j]))(t))
        assert same_rot(out[:, j], ref) < 1e-12


def test_squad_equals_shoemake_formula():
    # hand-made keys about different axes, signs deliberately mixed
    keys = [axis_angle([0, 0, 1], 0), axis_angle([0, 0, 1], 40),
            -axis_angle([1, 0, 0], 30), axis_angle([1, 1, 0], 80)]
    kq = np.array(keys)[:, None, :]
    kt = np.array([0.0, 1.0, 2.0, 3.0])
    # independent evaluation: align signs, control points, squad
    q = [keys[0]]
    for k in keys[1:]:
        q.append(k if np.dot(k, q[-1]) >= 0 else -k)
    s = [q[0]]
    for i in range(1, 3):
        inv = hconj(q[i])
        s.append(hprod(q[i], hexp(-(hlog(hprod(inv, q[i + 1])) + hlog(hprod(inv, q[i - 1]))) / 4)))
    s.append(q[3])
    times, ref = [], []
    for i in range(3):
        for u in (0.1, 0.25, 0.5, 0.8):
            times.append(kt[i] + u)
            ref.append(hslerp(hslerp(q[i], q[i + 1], u), hslerp(s[i], s[i + 1], u), 2 * u * (1 - u)))
    out = I.interpolate("squad", kt, kq, np.array(times))
    assert same_rot(out[:, 0], np.array(ref)) < 1e-12
    # and it is not slerp (the control points matter)
    sl = I.interpolate("slerp", kt, kq, np.array(times))
    assert np.max(qm.angle(out, sl)) > 1e-3


def test_squad_two_keys_is_slerp():
    kq = random_keys(2, 2, 3)
    kt = np.array([0.0, 1.0])
    t = np.linspace(0, 1, 11)
    assert same_rot(I.interpolate("squad", kt, kq, t), I.interpolate("slerp", kt, kq, t)) < 1e-12


def test_linear_euler_equals_lerp_of_angles():
    # joint 0 "ZXY", joint 1 "XYZ"; angles in degrees, in channel order
    e = np.array([[[10, 20, 30], [0, 0, 0]],
                  [[30, -20, 90], [100, 50, -60]]], float)
    orders = ["ZXY", "XYZ"]
    kq = np.stack([qm.from_euler(o, e[:, j]) for j, o in enumerate(orders)], axis=1)
    kt = np.array([0.0, 2.0])
    out = I.interpolate("linear", kt, kq, np.array([0.5]), key_euler=e, orders=orders)
    # u = 0.25: joint 0 angles (15, 10, 45), joint 1 (25, 12.5, -15); intrinsic: R = R1 R2 R3
    ax = {"X": [1, 0, 0], "Y": [0, 1, 0], "Z": [0, 0, 1]}
    exp0 = hprod(hprod(axis_angle(ax["Z"], 15), axis_angle(ax["X"], 10)), axis_angle(ax["Y"], 45))
    exp1 = hprod(hprod(axis_angle(ax["X"], 25), axis_angle(ax["Y"], 12.5)), axis_angle(ax["Z"], -15))
    assert same_rot(out[0, 0], exp0) < 1e-12
    assert same_rot(out[0, 1], exp1) < 1e-12


def test_linear_euler_long_way_is_kept():
    # the stored channels are interpolated as they are: 170 -> -170 passes through 0
    e = np.array([[[170.0, 0, 0]], [[-170.0, 0, 0]]])
    kq = qm.from_euler("ZXY", e)
    out = I.interpolate("linear", [0.0, 1.0], kq, [0.5], key_euler=e, orders=["ZXY"])
    assert same_rot(out[0, 0], [1, 0, 0, 0]) < 1e-12


def test_linear_quaternion_is_nlerp():
    q0 = axis_angle([0, 0, 1], 10)
    q1 = -axis_angle([0, 1, 0], 120)        # opposite sign: nlerp aligns it first
    kq = np.array([q0, q1])[:, None]
    out = I.interpolate("linear", [0.0, 1.0], kq, [0.3])
    v = 0.7 * q0 + 0.3 * (-q1)
    assert same_rot(out[0, 0], v / np.linalg.norm(v)) < 1e-12


def test_step_is_previous_key():
    kq = random_keys(len(KT), 2, 4)
    t = np.array([-1.0, 0.0, 0.39, 0.4, 1.1, 3.0, 3.1, 9.0])
    out = I.interpolate("step", KT, kq, t)
    expect = [0, 0, 0, 1, 2, 4, 5, 5]
    for i, k in enumerate(expect):
        assert same_rot(out[i], kq[k]) < 1e-15


@pytest.mark.parametrize("method", ["step", "linear", "slerp", "squad", "spline"])
def test_passes_through_keys_clamps_and_is_continuous(method):
    kq = random_keys(len(KT), 4, 5, spread=0.8)
    kq[2] *= -1                               # a sign flip in the input keys
    out = I.interpolate(method, KT, kq, KT)
    assert out.shape == kq.shape
    assert exact_up_to_sign(out, kq)          # exactly (up to sign)
    t = np.linspace(-0.5, 3.6, 200)
    o = I.interpolate(method, KT, kq, t)
    assert np.allclose(np.linalg.norm(o, axis=-1), 1, atol=1e-12)
    assert np.all(np.sum(o[1:] * o[:-1], axis=-1) >= 0)        # hemisphere-continuous
    assert same_rot(o[t <= 0], kq[0][None]) < 1e-15
    assert same_rot(o[t >= KT[-1]], kq[-1][None]) < 1e-15


def test_single_key():
    kq = random_keys(1, 2, 6)
    for m in ["step", "linear", "slerp", "squad", "spline"]:
        out = I.interpolate(m, [1.0], kq, [0.0, 1.0, 2.0])
        assert same_rot(out, np.broadcast_to(kq, (3, 2, 4))) < 1e-15


def test_interpolate_vectors():
    kv = np.array([[[0.0, 0, 0]], [[2.0, 4, -2]], [[2.0, 0, 0]]])
    kt = [0.0, 1.0, 3.0]
    out = I.interpolate_vectors(kt, kv, [-1.0, 0.25, 1.0, 2.0, 5.0])
    assert np.allclose(out[:, 0], [[0, 0, 0], [0.5, 1, -0.5], [2, 4, -2], [2, 2, -1], [2, 0, 0]])


def test_bad_input():
    kq = random_keys(3, 1, 7)
    with pytest.raises(GeoanimError):
        I.interpolate("cubic", [0, 1, 2], kq, [0.5])
    with pytest.raises(GeoanimError):
        I.interpolate("slerp", [0, 2, 1], kq, [0.5])
    with pytest.raises(GeoanimError):
        I.interpolate("slerp", [0, 1], kq, [0.5])
    with pytest.raises(GeoanimError):
        I.interpolate("slerp", [0, 1, 2], kq, [np.nan])
    with pytest.raises(GeoanimError):
        I.interpolate("geodesic", [0, 1, 2], kq, [0.5])              # no metric
    with pytest.raises(GeoanimError):
        I.interpolate("linear", [0, 1, 2], kq, [0.5], key_euler=np.zeros((3, 1, 3)), orders=["ZZY"])
    with pytest.raises(GeoanimError):
        I.side_array(["left", "up"], (2,))


# --- geodesic plumbing with a stand-in geodesic module ------------------------

def _fake_geodesic(bad=None):
    """A geodesic module whose metric is ignored (bi-invariant): log/sample = slerp.

    ``bad``: (segment, joint) pairs for which log reports not ok (and returns NaN)."""
    m = types.ModuleType("geoanim.core.geodesic")
    calls = {"log": 0, "sample": 0}

    def log(p, q, beta, gamma, side):
        calls["log"] += 1
        assert p.shape == q.shape and beta.shape == p.shape[:-1] and side.shape == p.shape[:-1]
        v = qm.to_rotvec(qm.mul(qm.conj(p), q))
        ok = np.ones(p.shape[:-1], bool)
        for (k, j) in bad or ():
            ok[k, j] = False
            v[k, j] = np.nan
        return v, ok

    def sample(p, v, beta, gamma, side, t):
        calls["sample"] += 1
        assert np.all(np.isfinite(v))
        return qm.mul(p, qm.from_rotvec(np.asarray(t)[..., None] * v))

    from geoanim.core.geodesic import _or_zero
    m.log, m.sample, m.calls = log, sample, calls
    m.log_or_zero = lambda *a, **k: _or_zero(*log(*a, **k))     # as the real module's
    return m


def test_geodesic_plumbing_and_fallback(monkeypatch):
    fake = _fake_geodesic(bad=[(1, 0), (3, 2)])
    monkeypatch.setitem(sys.modules, "geoanim.core.geodesic", fake)
    monkeypatch.setattr(geoanim.core, "geodesic", fake, raising=False)
    kq = random_keys(len(KT), 3, 8)
    t = np.linspace(-0.2, 3.3, 90)
    out, ok = I.geodesic_interpolate(KT, kq, t, [1.0, 2, 3], 1.5, ["left", "right", "left"],
                                     return_ok=True)
    assert ok.shape == (len(KT) - 1, 3) and ok.sum() == ok.size - 2 and not ok[1, 0] and not ok[3, 2]
    assert fake.calls == {"log": 1, "sample": 1}          # vectorised: one call each
    assert same_rot(out, I.interpolate("slerp", KT, kq, t)) < 1e-12
    # via interpolate() and the registry
    out2 = I.interpolate("geodesic", KT, kq, t, beta=np.ones(3), gamma=np.ones(3), side=np.zeros(3, int))
    assert same_rot(out2, out) < 1e-12
    assert I.GEODESIC_MODES["geodesic"](KT, kq, t, 1.0, 1.0, 0).shape == (len(t), 3, 4)


# --- the real geodesic module ---------------------------------------------------

def _real_geodesic():
    try:
        import geoanim.core.geodesic as gd  # noqa: F401
    except ImportError:
        pytest.skip("geoanim.core.geodesic is not there yet")
    return gd


@pytest.mark.parametrize("side", ["left", "right"])
def test_geodesic_bi_invariant_equals_slerp(side):
    _real_geodesic()
    kq = random_keys(len(KT), 4, 10, spread=0.9)
    t = np.linspace(0, KT[-1], 77)
    out = I.interpolate("geodesic", KT, kq, t, beta=np.ones(4), gamma=np.ones(4), side=side)
    assert np.max(qm.angle(out, I.interpolate("slerp", KT, kq, t))) < 1e-7


def test_geodesic_passes_through_keys_and_differs_from_slerp():
    _real_geodesic()
    kq = random_keys(len(KT), 3, 11, spread=0.5)
    beta, gamma, side = np.array([0.7, 1.3, 1.6]), np.array([1.4, 0.8, 1.1]), np.array([0, 1, 1])
    out, ok = I.geodesic_interpolate(KT, kq, KT, beta, gamma, side, return_ok=True)
    assert exact_up_to_sign(out, kq)
    t = np.linspace(0, KT[-1], 120)
    o = I.interpolate("geodesic", KT, kq, t, beta=beta, gamma=gamma, side=side)
    assert np.all(np.sum(o[1:] * o[:-1], axis=-1) >= 0)
    # where log converged, the curve ends at the next key and is not slerp
    seg, u = I.segments(KT, t)
    near_end = u > 0.999
    assert np.max(qm.angle(o[near_end], kq[seg[near_end] + 1])) < 0.01
    if ok.all():
        assert np.max(qm.angle(o, I.interpolate("slerp", KT, kq, t))) > 1e-4


@pytest.mark.parametrize("mode", sorted(I.GEODESIC_MODES))
def test_every_geodesic_mode_passes_through_keys(mode):
    _real_geodesic()
    kq = random_keys(4, 2, 12, spread=0.4)
    kt = KT[:4]
    out = I.interpolate(mode, kt, kq, kt, beta=[1.2, 0.9], gamma=[0.8, 1.1], side=[0, 1])
    assert exact_up_to_sign(out, kq)
