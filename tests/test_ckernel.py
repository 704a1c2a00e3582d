"""The compiled kernels (geoanim.core._ckernel) against the NumPy path of geoanim.core.geodesic.

Skipped when the extension is not built, unless GEOANIM_REQUIRE_CKERNEL=1 (CI): then
these tests fail.
"""

import os

import numpy as np
import pytest

from geoanim.core import geodesic as G
from geoanim.core import quaternion as Q
from geoanim.errors import GeoanimError
from conftest import loguniform, rand_pairs as _pairs, rand_quat, rand_rotvec

CK = G._CK
REQUIRE = os.environ.get("GEOANIM_REQUIRE_CKERNEL") == "1"
WHY = ("geoanim.core._ckernel is not importable (not built: `pip install -e .` or "
       "`python setup.py build_ext --inplace`, or GEOANIM_NO_CKERNEL=1)")


@pytest.fixture
def ck():
    if CK is None:
        if REQUIRE:
            pytest.fail(WHY + ", and GEOANIM_REQUIRE_CKERNEL=1")
        pytest.skip(WHY)
    return CK


@pytest.fixture
def numpy_path(monkeypatch):
    """Call ``f(*a, **k)`` with the C kernel switched off."""
    def call(f, *a, **k):
        with monkeypatch.context() as m:
            m.setattr(G, "_CK", None)
            return f(*a, **k)
    return call




def edge_batch(rng, n=6000, vmax=3.5):
    """Random batch with the special cases mixed in."""
    p = rand_quat(rng, n)
    v = rand_rotvec(rng, n, vmax)
    b = loguniform(rng, 0.05, 20, n)
    g = loguniform(rng, 0.05, 20, n)
    b[:500] = g[:500]                        # beta = gamma
    b[500:800] = 1.0                         # beta = 1
    g[800:1100] = 1.0                        # gamma = 1
    b[1100:1300] = g[1100:1300] = 1.0        # bi-invariant
    v[1300:1400] = 0.0                       # zero velocity
    v[1400:1500, 1:] = 0.0                   # principal axes
    v[1500:1600, :2] = 0.0
    b[1600:1700] = 1.0 + 1e-9 * rng.uniform(-1, 1, 100)   # near-symmetric
    v[1700:1800] *= 1e-9                     # tiny velocity
    b[1800:1900] = 0.05
    g[1800:1900] = 20.0                      # extreme anisotropy
    s = rng.integers(0, 2, n)
    return p, v, b, g, s


def test_kernel_is_used(ck):
    assert G._CK is ck
    assert ck.PREP_NC > 30


def test_exp_matches_numpy_path(ck, numpy_path):
    rng = np.random.default_rng(101)
    p, v, b, g, s = edge_batch(rng)
    got = G.exp(p, v, b, g, s)
    ref = numpy_path(G.exp, p, v, b, g, s)
    assert got.shape == ref.shape == (p.shape[0], 4)
    assert Q.angle(got, ref).max() < 1e-12
    # each side alone, large |v|
    v2 = rand_rotvec(rng, 2000, 12.0)
    b2, g2 = loguniform(rng, 0.05, 20, 2000), loguniform(rng, 0.05, 20, 2000)
    for side in ("left", "right"):
        a = G.exp(p[:2000], v2, b2, g2, side)
        r = numpy_path(G.exp, p[:2000], v2, b2, g2, side)
        assert Q.angle(a, r).max() < 1e-11


def test_exp_near_separatrix_matches_numpy_path(ck, numpy_path):
    # momentum close to the middle axis' separatrix: the Carlson branch of the precession angle
    rng = np.random.default_rng(102)
    n = 600
    b = np.full(n, 2.0)
    g = np.full(n, 4.0)
    eps = 10.0 ** rng.uniform(-9, -2, n)
    # 2E I_mid = M²: Ω = (x, y, z) with x² (1)(1 - 2) + z² 4 (4 - 2) = 0 -> x = sqrt(8) z
    z = rng.uniform(0.2, 1.0, n)
    v = np.stack([np.sqrt(8.0) * z * (1 + eps), rng.uniform(-1, 1, n), z], axis=1)
    v *= rng.uniform(0.5, 3.0, (n, 1))
    p = rand_quat(rng, n)
    s = rng.integers(0, 2, n)
    assert Q.angle(G.exp(p, v, b, g, s), numpy_path(G.exp, p, v, b, g, s)).max() < 1e-12


def test_sample_and_prepared_match_numpy_path(ck, numpy_path):
    rng = np.random.default_rng(103)
    p, v, b, g, s = edge_batch(rng, 4000)
    t = rng.uniform(-0.5, 1.5, 4000)
    got = G.sample(p, v, b, g, s, t)
    ref = numpy_path(G.sample, p, v, b, g, s, t)
    assert Q.angle(got, ref).max() < 1e-12
    geo = G.Geodesics(p, v, b, g, s)
    geo_np = numpy_path(G.Geodesics, p, v, b, g, s)
    assert geo._ckc is not None and geo_np._ckc is None
    assert Q.angle(geo.sample(t), ref).max() < 1e-12
    idx = rng.integers(0, 4000, (30, 200))
    tt = rng.uniform(0, 1, (30, 200))
    a = geo.sample(tt, index=idx)
    r = numpy_path(geo_np.sample, tt, index=idx)
    assert a.shape == r.shape == (30, 200, 4)
    assert Q.angle(a, r).max() < 1e-12
    # lean (int64, float64, contiguous) and general (int32 index, list t) inputs: same bits
    a32 = geo.sample(tt, index=idx.astype(np.int32))
    assert a32.tobytes() == a.tobytes()
    assert geo.sample(0.25).tobytes() == geo.sample(np.full(4000, 0.25)).tobytes()
    assert Q.angle(geo.sample(0.0), p).max() < 1e-14


def _check_log_agrees(p, q, b, g, s, numpy_path, **kw):
    v1, ok1 = G.log(p, q, b, g, s, **kw)
    v2, ok2 = numpy_path(G.log, p, q, b, g, s, **kw)
    assert (ok1 == ok2).all()
    assert np.isfinite(v1).all()
    d = np.abs(v1 - v2).max(axis=-1)
    # the same iterations to rounding; where one path needs one Newton step more
    # than the other the velocities differ by the last residual (< tol)
    assert np.median(d) < 1e-14
    assert np.mean(d > 1e-12) < 0.002
    assert d[ok1].max() < 1e-9
    e1 = G.exp(p, v1, b, g, s)
    assert Q.angle(e1[ok1], q[ok1]).max() < 1e-10
    return v1, ok1


def test_log_matches_numpy_path_animation_like(ck, numpy_path):
    rng = np.random.default_rng(104)
    n = 4000
    p = rand_quat(rng, n)
    ang = np.abs(rng.normal(0.0, 0.3, n))
    q = Q.mul(p, Q.from_rotvec(Q.normalize(rng.normal(size=(n, 3))) * ang[:, None]))
    b, g = loguniform(rng, 0.1, 10, n), loguniform(rng, 0.1, 10, n)
    b[:300] = g[:300]
    b[300:500] = g[300:500] = 1.0
    q[500:550] = p[500:550]                   # zero relative rotation
    v, ok = _check_log_agrees(p, q, b, g, rng.integers(0, 2, n), numpy_path)
    assert ok.all()
    assert np.abs(v[500:550]).max() < 1e-15


def test_log_matches_numpy_path_large_angles_extreme_metrics(ck, numpy_path):
    # continuations, the long way round and restarts run in C too; ok flags agree
    rng = np.random.default_rng(105)
    p, q, b, g, s = _pairs(rng, 2500, np.radians(179), 0.05, 20)
    v, ok = _check_log_agrees(p, q, b, g, s, numpy_path)
    assert ok.mean() > 0.99
    # max_iter = 0: nothing converges except the trivial pair, in both paths
    q[0] = p[0]
    _, ok0 = _check_log_agrees(p[:50], q[:50], b[:50], g[:50], s[:50], numpy_path, max_iter=0)
    assert ok0[0] and not ok0[1:].any()


def test_log_least_energy_matches_numpy_path(ck, numpy_path):
    rng = np.random.default_rng(106)
    n = 400
    v0 = rand_rotvec(rng, n, 1.0) * 3.0
    b, g = loguniform(rng, 0.2, 5, n), loguniform(rng, 0.2, 5, n)
    p = rand_quat(rng, n)
    q = G.exp(p, v0, b, g, "left")
    v, ok = _check_log_agrees(p, q, b, g, "left", numpy_path)
    v2, _ = numpy_path(G.log, p, q, b, g, "left")
    # the same candidate wins (least energy among those tried; mostly below the known one)
    E, E2, E0 = G.energy(v, b, g), G.energy(v2, b, g), G.energy(v0, b, g)
    assert ok.all() and np.abs(E - E2).max() <= 1e-9 * E0.max()
    assert np.mean(E <= E0 * (1 + 1e-9)) > 0.98


def test_scalar_and_broadcast_shapes(ck, numpy_path):
    rng = np.random.default_rng(107)
    p1 = rand_quat(rng, 1)[0]
    v1 = rand_rotvec(rng, 1, 2.0)[0]
    for side in ("left", "right"):
        a = G.exp(p1, v1, 0.3, 4.0, side)
        assert a.shape == (4,)
        assert Q.angle(a, numpy_path(G.exp, p1, v1, 0.3, 4.0, side)) < 1e-13
        vv, ok = G.log(p1, a, 0.3, 4.0, side)
        assert vv.shape == (3,) and ok.shape == () and bool(ok)
        vn, okn = numpy_path(G.log, p1, a, 0.3, 4.0, side)
        assert bool(okn) and np.abs(vv - vn).max() < 1e-12
        assert Q.angle(G.exp(p1, vv, 0.3, 4.0, side), a) < 1e-10
    p = rand_quat(rng, 6).reshape(2, 3, 4)
    q = Q.mul(p, Q.from_rotvec(rand_rotvec(rng, 6, 1.0).reshape(2, 3, 3)))
    b = np.array([0.5, 1.0, 2.0])
    s = np.array([[0], [1]])
    v, ok = G.log(p, q, b, 0.7, s)
    v2, ok2 = numpy_path(G.log, p, q, b, 0.7, s)
    assert v.shape == (2, 3, 3) and ok.shape == (2, 3) and ok.all() and (ok == ok2).all()
    assert np.abs(v - v2).max() < 1e-12
    e = G.exp(p, v, b, 0.7, s)
    assert e.shape == (2, 3, 4) and Q.angle(e, numpy_path(G.exp, p, v, b, 0.7, s)).max() < 1e-13
    t = np.linspace(0, 1, 5)
    gg = G.geodesic(p, q, b, 0.7, s, t)
    assert gg.shape == (2, 3, 5, 4)
    assert Q.angle(gg, numpy_path(G.geodesic, p, q, b, 0.7, s, t)).max() < 1e-11
    # python lists and 1-element broadcasts (general path) give the lean path's bits
    pl = rand_quat(rng, 5)
    vl = rand_rotvec(rng, 5, 2.0)
    ref = G.exp(pl, vl, 2.0, 0.5, "right")
    assert G.exp(pl.tolist(), vl.tolist(), [2.0], np.float32(0.5), 1).tobytes() == ref.tobytes()


def test_lean_and_general_paths_same_bits_for_non_unit_input(ck):
    # the lean path normalises in C exactly as geodesic._unit does
    rng = np.random.default_rng(108)
    p, q, b, g, s = _pairs(rng, 500, 2.0, 0.1, 10)
    p = p * (1.0 + 1e-8 * rng.uniform(-1, 1, (500, 1)))
    q = q * (1.0 + 1e-8 * rng.uniform(-1, 1, (500, 1)))
    v1, ok1 = G.log(p, q, b, g, s)                       # lean (C-contiguous float64)
    v2, ok2 = G.log(np.asfortranarray(p), q, list(b), g, s.astype(np.int32))   # general
    assert v1.tobytes() == v2.tobytes() and (ok1 == ok2).all()
    e1 = G.exp(p, v1, b, g, s)
    e2 = G.exp(np.asfortranarray(p), v1, list(b), g, s.astype(np.int32))
    assert e1.tobytes() == e2.tobytes()


def test_bad_input_raises_through_lean_path(ck):
    p = Q.identity((3,))
    v = np.zeros((3, 3))
    b = np.ones(3)
    with pytest.raises(GeoanimError):
        G.exp(p * 1.1, v, b, b, "left")
    with pytest.raises(GeoanimError):
        G.exp(p, np.full((3, 3), np.nan), b, b, "left")
    with pytest.raises(GeoanimError):
        G.exp(p, v, -b, b, "left")
    with pytest.raises(GeoanimError):
        G.exp(p, v, b, 0.0, "left")
    with pytest.raises(GeoanimError):
        G.exp(p, v, b, b, np.array([0, 1, 2]))
    with pytest.raises(GeoanimError):
        G.exp(p, v, b, b, "up")
    with pytest.raises(GeoanimError):
        G.sample(p, v, b, b, "left", np.array([0.0, np.inf, 1.0]))
    with pytest.raises(GeoanimError):
        G.log(p, p * 2.0, b, b, "left")
    with pytest.raises(GeoanimError):
        G.log(p, p, b, b, "left", tol=-1.0)
    with pytest.raises(GeoanimError):
        G.log(p, p, b, np.array([1.0, np.nan, 1.0]), 0)
    geo = G.Geodesics(p, v, b, b, "left")
    with pytest.raises(GeoanimError):
        geo.sample(np.zeros(3), index=np.array([0, 3, 1]))
    with pytest.raises(GeoanimError):
        geo.sample(np.array([0.0, np.nan, 0.0]))
    with pytest.raises(GeoanimError):
        geo.sample(np.zeros(7))


def test_deterministic_and_elementwise(ck):
    rng = np.random.default_rng(109)
    p, q, b, g, s = _pairs(rng, 1500, np.radians(160), 0.05, 20)
    v1, ok1 = G.log(p, q, b, g, s)
    v2, ok2 = G.log(p, q, b, g, s)
    assert v1.tobytes() == v2.tobytes() and ok1.tobytes() == ok2.tobytes()
    idx = np.arange(3, 1500, 11)
    v3, ok3 = G.log(p[idx], q[idx], b[idx], g[idx], s[idx])
    assert v3.tobytes() == v1[idx].tobytes() and (ok3 == ok1[idx]).all()
    t = rng.uniform(0, 1, 1500)
    a1 = G.sample(p, v1, b, g, s, t)
    assert a1.tobytes() == G.sample(p, v1, b, g, s, t).tobytes()
    assert a1[idx].tobytes() == G.sample(p[idx], v1[idx], b[idx], g[idx], s[idx], t[idx]).tobytes()
    geo = G.Geodesics(p, v1, b, g, s)
    gi = rng.integers(0, 1500, 5000)
    ti = rng.uniform(0, 1, 5000)
    assert geo.sample(ti, index=gi).tobytes() == G.Geodesics(p, v1, b, g, s).sample(ti, index=gi).tobytes()


def test_rejected_elements_fall_back_to_numpy(ck, monkeypatch):
    # elements the kernel does not accept are solved by the NumPy _log_id, and
    # non-finite exact solutions by the NumPy exp: simulate both
    rng = np.random.default_rng(110)
    p, q, b, g, s = _pairs(rng, 200, 2.0, 0.1, 10)
    v_ref, ok_ref = G.log(p, q, b, g, s)

    t = rng.uniform(0, 1, 200)
    geo_ref = G.Geodesics(p, v_ref, b, g, s).sample(t)

    class Wrap:
        PREP_NC = ck.PREP_NC
        prep = ck.prep

        @staticmethod
        def prep_eval(C, IDX, T, OUT, BAD):
            code, nbad = ck.prep_eval(C, IDX, T, OUT, BAD)
            OUT[1::5] = np.nan
            BAD[1::5] = 1
            return code, int(BAD.sum())

        @staticmethod
        def log(P, Qq, B, Gg, S, tol, max_iter, normalize, V, ST):
            code, nrej = ck.log(P, Qq, B, Gg, S, tol, max_iter, normalize, V, ST)
            ST[::3] = False                  # pretend every third one was rejected
            return code, int((~ST).sum())

        @staticmethod
        def exp(P, V, B, Gg, S, T, normalize, OUT, BAD):
            code, nbad = ck.exp(P, V, B, Gg, S, T, normalize, OUT, BAD)
            OUT[::4] = np.nan
            BAD[::4] = 1
            return code, int(BAD.sum())

    monkeypatch.setattr(G, "_CK", Wrap)
    v, ok = G.log(p, q, b, g, s)
    assert ok.all() and np.isfinite(v).all()
    assert np.abs(v - v_ref).max() < 1e-9
    e = G.exp(p, v, b, g, s)
    assert np.isfinite(e).all() and Q.angle(e, q).max() < 1e-9
    a = G.Geodesics(p, v_ref, b, g, s).sample(t)
    assert np.isfinite(a).all() and Q.angle(a, geo_ref).max() < 1e-13


def test_carlson_and_period_against_scipy(ck):
    from scipy import special
    rng = np.random.default_rng(111)
    worst = 0.0
    for _ in range(3000):
        x = np.cos(rng.uniform(0, np.pi / 2)) ** 2
        m1 = rng.uniform() ** rng.choice([1, 4, 20])
        y = x + m1 * (1 - x)
        pp = 1 + 10.0 ** rng.uniform(-4, 4) * (1 - x)
        rf, rj, _ = ck._carlson(x, y, 1.0, pp)
        worst = max(worst, abs(rf / special.elliprf(x, y, 1.0) - 1), abs(rj / special.elliprj(x, y, 1.0, pp) - 1))
        k = 10.0 ** rng.uniform(-300, 0)
        worst = max(worst, abs(ck._carlson(1.0, 1.0, 1.0, k)[2] / special.ellipkm1(k) - 1))
    assert worst < 5e-15


def test_env_switch_forces_numpy_path(ck):
    import subprocess
    import sys
    code = "from geoanim.core import geodesic as G; print(G._CK is None)"
    env = dict(os.environ, GEOANIM_NO_CKERNEL="1")
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "True"
    env["GEOANIM_NO_CKERNEL"] = "0"
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False"
