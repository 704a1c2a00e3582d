"""Tests of the smooth mode's fitted key rates (rule 2, ``fitted``): the curve, the
least-squares fit of the offsets, their quantization, the VRAT section (version 1.2),
the rule-2 metric search and the corpus property against squad / spline."""

import math
import struct

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from geoanim.encoder import encode as codec
from geoanim.format import container as ct
from geoanim.core import geodesic as gd
from geoanim.curves import interpolation as ip
from geoanim.core import quaternion as qm
from geoanim.curves import smooth
from geoanim.errors import FormatError, GeoanimError
from geoanim.decode import decode_bytes, decode_contents
from geoanim.encoder import contents
from geoanim.format import quantize
from geoanim.encoder import smooth_fit

from conftest import (assert_refused_by_cli, chain_clip, corpus_dir, corpus_files, one_sided_velocity,
                      perturbations, rebuild_container, run_cli, with_sections)

METRICS = [  # (beta, gamma, side) per joint: bi-invariant on both sides and anisotropic ones
    (1.0, 1.0, 0), (1.0, 1.0, 1), (0.5, 1.7, 0), (2.0, 0.6, 1), (1.3, 0.4, 0), (0.7, 2.5, 1),
]


def _metrics(rows=METRICS):
    b, g, s = (np.array(c) for c in zip(*rows))
    return b.astype(float), g.astype(float), s.astype(int)


def _keys(K=9, seed=0, spread=0.25, J=len(METRICS)):
    """Non-uniform key times and hemisphere-continuous keys (K, J, 4) (moderate steps: no
    joint falls back to beta = gamma = 1, checked by :func:`_all_good`)."""
    rng = np.random.default_rng(seed)
    kt = np.cumsum(np.r_[0.0, rng.uniform(0.04, 0.16, K - 1)])
    drift = np.linspace(0, 1.2, K)[:, None, None] * rng.normal(size=(1, J, 3))
    kq = qm.make_continuous(qm.from_rotvec(drift + spread * rng.normal(size=(K, J, 3))), axis=0)
    return kt, kq


def _spans(kt):
    """Independent key spans: the one interval at the ends, the mean of the two inside."""
    d = np.diff(kt)
    return np.r_[d[0], [(d[k - 1] + d[k]) / 2 for k in range(1, len(d))], d[-1]]


def _bessel_independent(kt, kq, b, g, s):
    """Bessel key rates from two metric logs per segment (no terminal-velocity shortcut)."""
    K, J = kq.shape[:2]
    n = K - 1
    bb, gg, ss = (np.broadcast_to(a, (n, J)) for a in (b, g, s))
    X, ok1 = gd.log(kq[:-1], kq[1:], bb, gg, ss)
    Y, ok2 = gd.log(kq[1:], kq[:-1], bb, gg, ss)
    assert np.all(ok1) and np.all(ok2)
    d = np.diff(kt)[:, None, None]
    m = np.empty((K, J, 3))
    m[0] = X[0] / d[0]
    m[-1] = -Y[-1] / d[-1]
    for k in range(1, K - 1):
        m[k] = (d[k] * (-Y[k - 1] / d[k - 1]) + d[k - 1] * X[k] / d[k]) / (d[k - 1] + d[k])
    return m


def _all_good(kt, kq, b, g, s, o=None):
    _, good = smooth.smooth_interpolate(kt, kq, kt, b, g, s, rule=2, rate_offsets=o, return_ok=True)
    assert good.all(), good


def _offsets(K, J, seed=1, size=0.15):
    return np.random.default_rng(seed).normal(size=(K, J, 3)) * size


# ---------------------------------------------------------------------------
# 1. the rule-2 curve: through the keys, C1, key velocity = bessel + o / span
# ---------------------------------------------------------------------------

@pytest.mark.parametrize("rows", [[(1.0, 1.0, 0)] * 3, METRICS], ids=["biinvariant", "anisotropic"])
def test_rule2_passes_through_keys_and_is_c1(rows):
    b, g, s = _metrics(rows)
    J = len(rows)
    kt, kq = _keys(K=9, seed=4, J=J)
    o = _offsets(len(kt), J, seed=2)
    _all_good(kt, kq, b, g, s, o)
    fn = lambda T: smooth.smooth_interpolate(kt, kq, T, b, g, s, rule=2, rate_offsets=o)
    assert np.max(qm.angle(fn(kt), kq)) < 1e-9
    near = fn(kt[1:] - 1e-9)                       # the end of each segment, not the key copy
    assert np.max(qm.angle(near, kq[1:])) < 1e-6
    wl, wr, _ = one_sided_velocity(fn, kt[1:-1], 1e-4)
    speed = np.max(np.linalg.norm(wl, axis=-1))
    assert speed > 0.1
    assert np.max(np.linalg.norm(wl - wr, axis=-1)) < 1e-4 * speed
    # the offsets change the curve (they are not ignored) but not the keys
    zero = smooth.smooth_interpolate(kt, kq, kt[:-1] + 0.5 * np.diff(kt), b, g, s, rule=2,
                                     rate_offsets=np.zeros_like(o))
    moved = fn(kt[:-1] + 0.5 * np.diff(kt))
    assert np.min(np.max(qm.angle(zero, moved), axis=0)) > 1e-3


def test_rule2_key_velocity_is_bessel_plus_offset_over_span():
    """The one-sided velocity at every inner key (body for left, spatial for right) is
    bessel_k + o_k / span_k, with the Bessel rates from independent metric logs."""
    b, g, s = _metrics()
    kt, kq = _keys(K=7, seed=6)
    K, J = kq.shape[:2]
    o = _offsets(K, J, seed=3)
    _all_good(kt, kq, b, g, s, o)
    m = _bessel_independent(kt, kq, b, g, s) + o / _spans(kt)[:, None, None]
    np.testing.assert_allclose(smooth.key_spans(kt), _spans(kt), rtol=1e-15)
    fn = lambda T: smooth.smooth_interpolate(kt, kq, T, b, g, s, rule=2, rate_offsets=o)
    _, wr, q0 = one_sided_velocity(fn, kt[1:-1], 1e-5)
    w = np.where(s.astype(bool)[None, :, None], qm.rotate(q0, wr), wr)
    np.testing.assert_allclose(w, m[1:-1], atol=2e-5 * np.abs(m).max())


def test_rule2_offsets_of_other_rules_are_ignored():
    """Offsets only act on rule-2 joints; rule 2 with zero offsets is rule 1 (Bessel)."""
    b, g, s = _metrics()
    kt, kq = _keys(K=6, seed=8)
    K, J = kq.shape[:2]
    t = np.linspace(kt[0], kt[-1], 41)
    o = _offsets(K, J, seed=4)
    _all_good(kt, kq, b, g, s, o)
    rules = np.array([0, 1, 2, 0, 1, 2])
    got = smooth.smooth_interpolate(kt, kq, t, b, g, s, rule=rules, rate_offsets=o)
    plain = smooth.smooth_interpolate(kt, kq, t, b, g, s, rule=rules)
    r2 = rules == 2
    assert np.max(qm.angle(got[:, ~r2], plain[:, ~r2])) < 1e-12
    assert np.min(np.max(qm.angle(got[:, r2], plain[:, r2]), axis=0)) > 1e-3
    bes = smooth.smooth_interpolate(kt, kq, t, b, g, s, rule=1)
    assert np.max(qm.angle(plain[:, r2], bes[:, r2])) < 1e-12
    zero = smooth.smooth_interpolate(kt, kq, t, b, g, s, rule=2, rate_offsets=np.zeros((K, J, 3)))
    assert np.max(qm.angle(zero, bes)) < 1e-12


def test_rule2_bad_offsets_are_refused():
    b, g, s = _metrics()
    kt, kq = _keys(K=5)
    K, J = kq.shape[:2]
    for bad in (np.zeros((K - 1, J, 3)), np.full((K, J, 3), np.nan), np.zeros((K, J))):
        with pytest.raises(GeoanimError):
            smooth.smooth_interpolate(kt, kq, kt, b, g, s, rule=2, rate_offsets=bad)


# ---------------------------------------------------------------------------
# 2. rule 2 = given key velocities; at beta = gamma = 1 an independent scipy construction
# ---------------------------------------------------------------------------

def test_rule2_equals_given_key_velocities():
    b, g, s = _metrics()
    kt, kq = _keys(K=8, seed=9)
    K, J = kq.shape[:2]
    o = _offsets(K, J, seed=5)
    _all_good(kt, kq, b, g, s, o)
    t = np.linspace(kt[0], kt[-1], 77)
    _, _, _, bes, ok = smooth.smooth_controls(kt, kq, b, g, s.astype(bool), rule=1)
    assert ok.all()
    np.testing.assert_allclose(bes, _bessel_independent(kt, kq, b, g, s), atol=1e-8)
    got = smooth.smooth_interpolate(kt, kq, t, b, g, s, rule=2, rate_offsets=o)
    ref = smooth.smooth_interpolate(kt, kq, t, b, g, s,
                                    key_velocities=bes + o / _spans(kt)[:, None, None])
    assert np.max(qm.angle(got, ref)) < 1e-12


def _jr_inv(x):
    """(3,) -> (3, 3) inverse right Jacobian of SO(3)."""
    th = np.linalg.norm(x)
    H = np.array([[0, -x[2], x[1]], [x[2], 0, -x[0]], [-x[1], x[0], 0]])
    c = 1 / 12 if th < 1e-6 else 1 / th ** 2 - (1 + np.cos(th)) / (2 * th * np.sin(th))
    return np.eye(3) + 0.5 * H + c * H @ H


@pytest.mark.parametrize("side", [0, 1])
def test_rule2_biinvariant_is_scipy_segment_form(side):
    """beta = gamma = 1: q_k Exp(x(s)) (left) or Exp(x(s)) q_k (right) with
    x(s) = h10 Δ m_k + h01 X_k + h11 Δ J⁻¹(X_k) m_{k+1} (J_r left, J_l right), m the
    Bessel rates of scipy rotation vectors plus o / span: RotationSpline's segment form."""
    kt, kq = _keys(K=8, seed=11)
    K, J = kq.shape[:2]
    o = _offsets(K, J, seed=6)
    t = np.linspace(kt[0], kt[-1], 91)
    one = np.ones(J)
    got = smooth.smooth_interpolate(kt, kq, t, one, one, np.full(J, side), rule=2, rate_offsets=o)
    dt = np.diff(kt)
    span = _spans(kt)
    ref = np.empty((len(t), J, 4))
    for j in range(J):
        R = qm.to_scipy(kq[:, j])
        if side == 0:
            X = [(R[k].inv() * R[k + 1]).as_rotvec() for k in range(K - 1)]
            Y = [(R[k + 1].inv() * R[k]).as_rotvec() for k in range(K - 1)]
        else:
            X = [(R[k + 1] * R[k].inv()).as_rotvec() for k in range(K - 1)]
            Y = [(R[k] * R[k + 1].inv()).as_rotvec() for k in range(K - 1)]
        m = np.empty((K, 3))
        m[0], m[-1] = X[0] / dt[0], -Y[-1] / dt[-1]
        for k in range(1, K - 1):
            m[k] = (dt[k] * (-Y[k - 1] / dt[k - 1]) + dt[k - 1] * X[k] / dt[k]) / (dt[k - 1] + dt[k])
        m += o[:, j] / span[:, None]
        for i, ti in enumerate(t):
            k = min(np.searchsorted(kt, ti, side="right") - 1, K - 2)
            u = (ti - kt[k]) / dt[k]
            Jinv = _jr_inv(X[k]) if side == 0 else _jr_inv(-X[k])
            x = ((u ** 3 - 2 * u ** 2 + u) * dt[k] * m[k] + (3 * u ** 2 - 2 * u ** 3) * X[k]
                 + (u ** 3 - u ** 2) * dt[k] * Jinv @ m[k + 1])
            E = Rotation.from_rotvec(x)
            ref[i, j] = qm.from_scipy(R[k] * E if side == 0 else E * R[k])
    assert np.max(qm.angle(got, ref)) < 1e-10


# ---------------------------------------------------------------------------
# 3, 4. the least-squares fit of the offsets
# ---------------------------------------------------------------------------

def _smooth_curve(t):
    a = np.stack([np.sin(1.3 * t), 0.7 * np.cos(0.9 * t), 0.5 * t], -1)
    c = np.stack([0.3 * t ** 2, np.sin(2.1 * t + 0.3), 0.2 * np.cos(t)], -1)
    return qm.mul(qm.from_rotvec(a), qm.from_rotvec(c))


def _dense_clip(J, F=97, fps=30.0, seed=0):
    """(times, rotations (F, J, 4)): per joint a smooth curve with its own phase."""
    rng = np.random.default_rng(seed)
    t = np.arange(F) / fps
    ph = rng.uniform(0, 2, J)
    sp = rng.uniform(0.6, 1.0, J)
    q = np.stack([_smooth_curve(sp[j] * t + ph[j]) for j in range(J)], axis=1)
    return t, qm.make_continuous(q, axis=0)


def _chart_objective(kt, kq, t, target, b, g, s, o, ridge):
    """Σ |x_k(s) − log_{q_k}(target)|² + ridge Σ |o|², x_k the rule-2 segment cubic of
    smooth_controls; the target logs with geodesic.log."""
    K, J = kq.shape[:2]
    X, V0, V1, _, ok = smooth.smooth_controls(kt, kq, b, g, s.astype(bool), rule=2,
                                              rate_offsets=o)
    assert ok.all()
    seg = np.clip(np.searchsorted(kt, t, side="right") - 1, 0, K - 2)
    u = (t - kt[seg]) / np.diff(kt)[seg]
    h10, h01, h11 = u ** 3 - 2 * u ** 2 + u, 3 * u ** 2 - 2 * u ** 3, u ** 3 - u ** 2
    x = h10[:, None, None] * V0[seg] + h01[:, None, None] * X[seg] + h11[:, None, None] * V1[seg]
    n = len(t)
    y, oky = gd.log(kq[seg], target, *(np.broadcast_to(a, (n, J)) for a in (b, g, s)))
    assert np.all(oky)
    return float(np.sum((x - y) ** 2) + ridge * np.sum(o ** 2))


def _fit_setup(rows, step=6, F=61, seed=0, uniform=True):
    """Metrics, keys and in-between frames of a dense clip; keys every ``step`` frames,
    or (``uniform=False``) at gaps of 2 to 9 frames."""
    b, g, s = _metrics(rows)
    J = len(rows)
    t, q = _dense_clip(J, F=F, seed=seed)
    if uniform:
        kf = ip.keyframe_indices(F, step=step)
    else:
        gaps = np.random.default_rng(seed).integers(2, 10, F)
        kf = np.cumsum(np.r_[0, gaps])
        kf = np.r_[kf[kf < F - 2], F - 1]
    inb = np.setdiff1d(np.arange(F), kf)
    return b, g, s, t[kf], q[kf], t[inb], q[inb]


@pytest.mark.parametrize("ridge", [smooth.RATE_RIDGE, 0.05])
@pytest.mark.parametrize("rows", [[(1.0, 1.0, 0), (1.0, 1.0, 1)], METRICS[2:]],
                         ids=["biinvariant", "anisotropic"])
def test_fit_rate_offsets_is_the_least_squares_minimum(rows, ridge):
    b, g, s, kt, kq, t, target = _fit_setup(rows, uniform=False)
    assert np.ptp(np.diff(kt)) > 0.1                  # non-uniform keys (spans matter)
    K, J = kq.shape[:2]
    o, good = smooth.fit_rate_offsets(kt, kq, t, target, b, g, s, ridge=ridge)
    assert o.shape == (K, J, 3) and good.all() and np.all(np.isfinite(o))
    f = lambda oo: _chart_objective(kt, kq, t, target, b, g, s, oo, ridge)
    f0 = f(o)
    rng = np.random.default_rng(7)
    for d, fp, fm in perturbations(f, o, rng, (1e-2, 1e-1), 4):
        quad = 0.5 * (fp + fm) - f0              # dᵀHd >= ridge |d|²
        lin = 0.5 * (fp - fm)                    # gradient · d, 0 at the minimum
        assert fp > f0 and fm > f0
        assert quad >= ridge * np.sum(d ** 2) * (1 - 1e-6)
        assert abs(lin) <= 1e-6 * quad
    # one key at a time too (a wrong block of the banded system would show here)
    for k in range(K):
        d = np.zeros_like(o)
        d[k] = 1e-2 * rng.normal(size=(J, 3))
        fp, fm = f(o + d), f(o - d)
        assert abs(fp - fm) <= 1e-6 * (fp + fm - 2 * f0)
    # the fitted rates beat the Bessel rates (o = 0) and the spline rates as offsets
    assert f0 < f(np.zeros_like(o))
    _, _, _, m_sp, _ = smooth.smooth_controls(kt, kq, b, g, s.astype(bool), rule=0)
    _, _, _, m_be, _ = smooth.smooth_controls(kt, kq, b, g, s.astype(bool), rule=1)
    assert f0 <= f((m_sp - m_be) * _spans(kt)[:, None, None])
    # and in mean angle on those frames
    fit = smooth.smooth_interpolate(kt, kq, t, b, g, s, rule=2, rate_offsets=o)
    bes = smooth.smooth_interpolate(kt, kq, t, b, g, s, rule=1)
    assert np.all(qm.angle(fit, target).mean(axis=0) < qm.angle(bes, target).mean(axis=0))


@pytest.mark.parametrize("rows", [[(1.0, 1.0, 0), (1.0, 1.0, 1)], METRICS[2:]],
                         ids=["biinvariant", "anisotropic"])
def test_fitted_rates_beat_bessel_on_a_dense_smooth_clip(rows):
    """Keys every 6 frames of a densely sampled smooth curve: the fitted-rate curve's mean
    angle error on the in-between frames is well below the Bessel curve's (o = 0), and it
    is lower on unseen times (between the frames) too."""
    b, g, s, kt, kq, t, target = _fit_setup(rows, F=97, seed=3)
    K, J = kq.shape[:2]
    o, good = smooth.fit_rate_offsets(kt, kq, t, target, b, g, s)
    assert good.all()
    fit = smooth.smooth_interpolate(kt, kq, t, b, g, s, rule=2, rate_offsets=o)
    bes = smooth.smooth_interpolate(kt, kq, t, b, g, s, rule=2, rate_offsets=np.zeros_like(o))
    e_fit = qm.angle(fit, target).mean(axis=0)
    e_bes = qm.angle(bes, target).mean(axis=0)
    assert np.all(e_bes > 1e-5)                     # the Bessel curve has something to fix
    assert np.all(e_fit < 0.5 * e_bes)
    spl = smooth.smooth_interpolate(kt, kq, t, b, g, s, rule=0)          # the spline rates
    assert np.all(e_fit < 0.5 * qm.angle(spl, target).mean(axis=0))
    # unseen half-frame times
    _, qd = _dense_clip(J, F=193, fps=60.0, seed=3)
    td = np.arange(193) / 60.0
    odd = np.arange(1, 193, 2)
    fd = smooth.smooth_interpolate(kt, kq, td[odd], b, g, s, rule=2, rate_offsets=o)
    bd = smooth.smooth_interpolate(kt, kq, td[odd], b, g, s, rule=1)
    assert np.all(qm.angle(fd, qd[odd]).mean(axis=0) < qm.angle(bd, qd[odd]).mean(axis=0))


def test_fit_rate_offsets_ignores_key_frames_and_is_unit_free():
    """Frames at key times do not change the fit; seconds or frame units give the same
    offsets (they are unit-free); joints are fitted independently."""
    rows = METRICS[:4]
    b, g, s = _metrics(rows)
    F = 61
    t, q = _dense_clip(len(rows), F=F, seed=5)
    kf = ip.keyframe_indices(F, step=5)
    inb = np.setdiff1d(np.arange(F), kf)
    o1, _ = smooth.fit_rate_offsets(t[kf], q[kf], t[inb], q[inb], b, g, s)
    o2, _ = smooth.fit_rate_offsets(t[kf], q[kf], t, q, b, g, s)
    np.testing.assert_allclose(o2, o1, atol=1e-12)
    o3, _ = smooth.fit_rate_offsets(kf.astype(float), q[kf], inb.astype(float), q[inb], b, g, s)
    np.testing.assert_allclose(o3, o1, atol=1e-9)
    o4, _ = smooth.fit_rate_offsets(t[kf], q[kf][:, 2:3], t[inb], q[inb][:, 2:3], b[2:3], g[2:3],
                                    s[2:3])
    np.testing.assert_allclose(o4[:, 0], o1[:, 2], atol=1e-12)


def test_fit_rate_offsets_edge_cases():
    """Two keys (one segment): still the minimum; no in-between frame: zero offsets."""
    rows = METRICS[:4]
    b, g, s = _metrics(rows)
    t, q = _dense_clip(len(rows), F=13, seed=1)
    kf, inb = np.array([0, 12]), np.arange(1, 12)
    o, good = smooth.fit_rate_offsets(t[kf], q[kf], t[inb], q[inb], b, g, s)
    assert o.shape == (2, 4, 3) and good.all() and np.abs(o).max() > 1e-3
    f = lambda oo: _chart_objective(t[kf], q[kf], t[inb], q[inb], b, g, s, oo, smooth.RATE_RIDGE)
    d = np.random.default_rng(0).normal(size=o.shape) * 1e-2
    fp, fm, f0 = f(o + d), f(o - d), f(o)
    assert fp > f0 and abs(fp - fm) <= 1e-6 * (fp + fm - 2 * f0)
    o0, good0 = smooth.fit_rate_offsets(t[kf], q[kf], t[kf], q[kf], b, g, s)
    assert good0.all() and np.all(o0 == 0)
    with pytest.raises(GeoanimError):
        smooth.fit_rate_offsets(t[kf], q[kf], t[inb], q[inb][:, :2], b, g, s)


# ---------------------------------------------------------------------------
# 5. quantization
# ---------------------------------------------------------------------------

@pytest.mark.parametrize("quantum", [ct.RATE_QUANTUM, 2.0 ** -3, 0.3, 1.0])
def test_quantize_round_trip(quantum):
    rng = np.random.default_rng(0)
    o = np.concatenate([rng.normal(size=500) * 0.7, rng.uniform(-3, 3, 500),
                        (np.arange(-20, 21) + 0.5) * quantum, np.arange(-5, 6) * quantum, [0.0]])
    n = smooth.quantize_rate_offsets(o, quantum)
    assert n.dtype == np.int64
    back = smooth.dequantize_rate_offsets(n, quantum)
    assert np.all(np.abs(back - o) <= quantum / 2 * (1 + 1e-12))
    np.testing.assert_array_equal(n[-12:], np.r_[np.arange(-5, 6), 0])   # exact multiples
    np.testing.assert_array_equal(smooth.quantize_rate_offsets(back, quantum), n)   # idempotent
    big = smooth.quantize_rate_offsets(np.array([1e300, -1e300]), quantum)
    np.testing.assert_array_equal(big, [2 ** 31 - 1, -(2 ** 31 - 1)])


# ---------------------------------------------------------------------------
# 6. the codec: VRAT in the container
# ---------------------------------------------------------------------------

def _synthetic_clip(F=41, J=4, seed=7, const=(2,)):
    return chain_clip(F, J, seed, const=const)         # joint 2: no rotation animation


@pytest.fixture(scope="module")
def encoded():
    clip = _synthetic_clip()
    data, _ = codec.encode_clip(clip, step=4, interp="smooth")
    return clip, data


def test_container_stores_rate_codes(encoded):
    clip, data = encoded
    c = ct.unpack(data)
    J, K = clip.joints, len(c.key_frames)
    assert c.interp == "smooth" and c.version == (1, 2)
    assert c.vrule is not None and c.vrate is not None
    assert c.vrate.shape == (K, J, 3) and c.vrate.dtype == np.int64
    keyed_t = ~np.asarray(c.trans_const, dtype=bool)
    assert c.vrate_quantum == quantize.rate_quanta(c.key_frames, clip, c.translations, keyed_t)[0]
    r2 = (c.vrule == 2) & ~c.rot_const
    assert r2.any() and c.rot_const[2] and not r2[2]
    assert np.all(c.vrate[:, ~r2] == 0)             # other joints read as 0
    assert np.any(c.vrate[:, r2] != 0)
    # pack / unpack round trip, exactly
    c2 = ct.unpack(ct.pack(c))
    np.testing.assert_array_equal(c2.vrate, c.vrate)
    assert c2.vrate_quantum == c.vrate_quantum and c2.version == (1, 2)
    np.testing.assert_array_equal(c2.vrule, c.vrule)
    # the decode is the rule-2 curve with the dequantized offsets
    dec = decode_bytes(data)
    x = np.arange(clip.frames, dtype=float)
    vs = c.vscale if c.vscale is not None else np.ones(J)
    ro = smooth.dequantize_rate_offsets(c.vrate, c.vrate_quantum)
    ref = smooth.smooth_interpolate(c.key_frames.astype(float), c.rotations, x, c.beta, c.gamma,
                                    c.side, scale=vs, rule=c.vrule, rate_offsets=ro)
    assert np.max(qm.angle(dec.rotations, ref)) < 1e-12
    # and the offsets matter: without them the decode differs on the rule-2 joints
    ref0 = smooth.smooth_interpolate(c.key_frames.astype(float), c.rotations, x, c.beta, c.gamma,
                                     c.side, scale=vs, rule=c.vrule)
    assert np.max(qm.angle(dec.rotations[:, r2], ref0[:, r2])) > 1e-4
    # the stored codes are the quantized least-squares offsets of the stored metric, fitted
    # on the decoded keys against the source's in-between frames
    inb = np.setdiff1d(np.arange(clip.frames), c.key_frames)
    jj = np.nonzero(r2)[0]
    o, good = smooth.fit_rate_offsets(c.key_frames.astype(float), c.rotations[:, jj],
                                      inb.astype(float), clip.rotations[inb][:, jj], c.beta[jj],
                                      c.gamma[jj], c.side[jj])
    codes = smooth.quantize_rate_offsets(o, c.vrate_quantum)
    assert np.max(np.abs(codes - c.vrate[:, jj])) <= 1
    assert np.mean(codes == c.vrate[:, jj]) > 0.95


def test_encoding_is_deterministic(encoded):
    clip, data = encoded
    again, _ = codec.encode_clip(clip, step=4, interp="smooth")
    assert again == data


def test_pack_refuses_bad_rate_contents(encoded):
    _, data = encoded
    for change in ({"vrate": None}, {"vrate_quantum": 0.0}, {"vrate_quantum": 1.5},
                   {"vrate_quantum": float("nan")}, {"vrate": np.zeros((1, 1, 3), np.int64)},
                   {"vrate": "vrate_big"}):
        c = ct.unpack(data)
        for k, v in change.items():
            if isinstance(v, str):
                v = c.vrate.copy()
                v[0, np.nonzero(c.vrule == 2)[0][0], 0] = 2 ** 40
            setattr(c, k, v)
        with pytest.raises(GeoanimError):
            ct.pack(c)


@pytest.mark.parametrize("value", [0.7, np.nan, float(np.iinfo(np.int64).min)],
                         ids=["fraction", "nan", "int64-min"])
def test_pack_refuses_non_integer_or_out_of_range_codes(encoded, value):
    _, data = encoded
    c = ct.unpack(data)
    j = np.nonzero((c.vrule == 2) & ~c.rot_const)[0][0]
    v = c.vrate.astype(np.float64)
    v[0, j, 0] = value
    c.vrate = v if np.isnan(value) or value != int(value) else v.astype(np.int64)
    with np.errstate(all="ignore"):
        try:
            out = ct.unpack(ct.pack(c)).vrate[0, j, 0]
        except GeoanimError:
            return                                    # refused: the intended behaviour
    assert out == value, f"pack stored {out} for {value}"


@pytest.mark.parametrize("big", [100, 127, 128, 30000, 40000, 2 ** 31 - 1])
def test_rate_code_widths_round_trip(encoded, big):
    """Codes of any size up to the int32 range survive pack / unpack (width 1, 2 or 4),
    negative ones too."""
    _, data = encoded
    c = ct.unpack(data)
    c.compression = "none"
    j = np.nonzero((c.vrule == 2) & ~c.rot_const)[0][0]
    c.vrate = c.vrate.copy()
    c.vrate[0, j] = [big, -big, 0]
    c.vrate[-1, j, 1] = -big
    p = ct.read_sections(ct.peek(ct.pack(c))[2])
    width = p["VRAT"][1][8]
    assert width == (1 if big <= 127 else 2 if big <= 32767 else 4)
    c2 = ct.unpack(ct.pack(c))
    np.testing.assert_array_equal(c2.vrate, c.vrate)


# ---------------------------------------------------------------------------
# 7. malformed containers
# ---------------------------------------------------------------------------

def _malformed(data):
    """(label, file bytes, message fragment) of VRAT / VRUL damage, each with a valid CRC."""
    p = ct.peek(data)[2]
    secs = ct.read_sections(p)
    vrat, vrul, head = secs["VRAT"][1], secs["VRUL"][1], secs["HEAD"][1]
    assert 2 in vrul
    width = vrat[8]
    no2 = bytes(0 if v == 2 else v for v in vrul)
    three = bytearray(vrul)
    three[vrul.index(2)] = 3
    geo_head = bytearray(head)
    assert geo_head[21] == ct.INTERP_CODES["smooth"]
    geo_head[21] = ct.INTERP_CODES["geodesic"]
    n_codes = (len(vrat) - 9) // width                # K keys x 3 x rule-2 joints
    return [
        ("width 3", with_sections(p, {"VRAT": vrat[:8] + b"\x03" + vrat[9:]}), "width"),
        ("width 3, matching length",
         with_sections(p, {"VRAT": vrat[:8] + b"\x03" + bytes(3 * n_codes)}), "width 3"),
        ("width 8, matching length",
         with_sections(p, {"VRAT": vrat[:8] + b"\x08" + bytes(8 * n_codes)}), "width 8"),
        ("width 0", with_sections(p, {"VRAT": vrat[:8] + b"\x00" + vrat[9:]}), "width"),
        ("width 8", with_sections(p, {"VRAT": vrat[:8] + b"\x08" + vrat[9:]}), "width"),
        ("one byte short", with_sections(p, {"VRAT": vrat[:-1]}), "VRAT has"),
        ("one key short", with_sections(p, {"VRAT": vrat[:-3 * width]}), "VRAT has"),
        ("one byte long", with_sections(p, {"VRAT": vrat + b"\x00"}), "VRAT has"),
        ("head only", with_sections(p, {"VRAT": vrat[:9]}), "VRAT has"),
        ("truncated head", with_sections(p, {"VRAT": vrat[:5]}), "VRAT has"),
        ("quantum 0", with_sections(p, {"VRAT": struct.pack("<d", 0.0) + vrat[8:]}), "quantum"),
        ("quantum -q", with_sections(p, {"VRAT": struct.pack("<d", -ct.RATE_QUANTUM) + vrat[8:]}),
         "quantum"),
        ("quantum nan", with_sections(p, {"VRAT": struct.pack("<d", math.nan) + vrat[8:]}), "quantum"),
        ("quantum inf", with_sections(p, {"VRAT": struct.pack("<d", math.inf) + vrat[8:]}), "quantum"),
        ("quantum 2", with_sections(p, {"VRAT": struct.pack("<d", 2.0) + vrat[8:]}), "quantum"),
        ("VRAT without rule 2", with_sections(p, {"VRUL": no2}), "VRAT without"),
        ("VRAT without VRUL", with_sections(p, drop=("VRUL",)), "VRAT without"),
        ("rule 2 without VRAT", with_sections(p, drop=("VRAT",)), "without its VRAT"),
        ("VRUL 3", with_sections(p, {"VRUL": bytes(three)}), "VRUL"),
        ("VRUL in a geodesic file", with_sections(p, {"HEAD": bytes(geo_head)}), "smooth mode"),
    ]


def test_malformed_rate_sections_are_refused(encoded):
    _, data = encoded
    p = ct.peek(data)[2]
    ok = ct.unpack(rebuild_container(p))                      # the rebuilt control file is fine
    np.testing.assert_array_equal(ok.vrate, ct.unpack(data).vrate)
    cases = _malformed(data)
    for label, payload, msg in cases:
        with pytest.raises(FormatError, match=msg):
            ct.unpack(rebuild_container(payload))
    # the path is named in the message
    with pytest.raises(FormatError, match="bad.geoanim"):
        ct.unpack(rebuild_container(cases[0][1]), "bad.geoanim")


# Every case above is refused by ct.unpack with its own message (test_malformed_rate_sections_are_refused).
# `geoanim info` and `geoanim decode` reach ct.unpack the same way for each of them and turn its
# FormatError into the same one-line refusal, so through the CLI one damaged VRAT and one damaged
# VRUL run that path.
CLI_CASES = ["one byte short", "VRUL 3"]


@pytest.mark.parametrize("label", CLI_CASES)
def test_malformed_rate_sections_cli(encoded, tmp_path, label):
    _, data = encoded
    payload = dict((lab, pl) for lab, pl, _ in _malformed(data))[label]
    bad = tmp_path / "bad.geoanim"
    bad.write_bytes(rebuild_container(payload))
    assert_refused_by_cli(bad, tmp_path)


def test_cli_round_trip_of_a_fitted_rate_file(tmp_path):
    """End to end: encode --interp smooth writes a 1.2 file with VRAT, info and decode read it."""
    from geoanim.io import formats
    clip = _synthetic_clip()
    src = tmp_path / "syn.bvh"
    src.write_bytes(formats.write_clip(clip, "bvh"))
    out = tmp_path / "syn.geoanim"
    run_cli("encode", src, "-o", out, "--interp", "smooth", "--step", "4", check=True)
    data = out.read_bytes()
    assert ct.peek(data)[0] == (1, 2) and "VRAT" in ct.read_sections(ct.peek(data)[2])
    r = run_cli("info", out, check=True)
    assert b"1.2" in r.stdout
    bvh = tmp_path / "back.bvh"
    run_cli("decode", out, "-o", bvh, check=True)
    back = formats.read_clip(str(bvh))
    ref = decode_bytes(data)
    assert back.frames == clip.frames
    assert np.max(qm.angle(back.rotations, ref.rotations)) < 1e-4       # BVH text precision


def test_extreme_but_valid_rate_codes_decode_cleanly(encoded, tmp_path):
    """A well-formed file with the largest codes and quantum 1 (absurd rates): decoding
    either succeeds with unit quaternions or fails with one error line, never a traceback."""
    _, data = encoded
    c = ct.unpack(data)
    r2 = (c.vrule == 2) & ~c.rot_const
    c.vrate = c.vrate.copy()
    c.vrate[:, r2] = 2 ** 31 - 1
    c.vrate_quantum = 1.0
    f = tmp_path / "big.geoanim"
    f.write_bytes(ct.pack(c))
    r = run_cli("decode", f, "-o", tmp_path / "big.bvh")
    assert r.returncode in (0, 2), r.stderr
    assert b"Traceback" not in r.stderr
    if r.returncode == 0:
        dec = decode_bytes(f.read_bytes())
        assert np.all(np.isfinite(dec.rotations))
        np.testing.assert_allclose(np.linalg.norm(dec.rotations, axis=-1), 1.0, atol=1e-9)


# ---------------------------------------------------------------------------
# 8. older versions still read and are still written
# ---------------------------------------------------------------------------

def test_older_versions(encoded):
    clip, data = encoded
    geo, _ = codec.encode_clip(clip, step=4, interp="geodesic")
    cg = ct.unpack(geo)
    assert cg.version == (1, 0) and cg.interp == "geodesic"
    assert cg.vrule is None and cg.vrate is None
    dg = decode_bytes(geo)
    assert dg.rotations.shape == clip.rotations.shape
    assert np.max(qm.angle(dg.rotations[cg.key_frames], cg.rotations)) < 1e-9
    x = np.arange(clip.frames, dtype=float)
    for rule, version in ((0, (1, 0)), (1, (1, 1))):
        c = ct.unpack(data)
        kt = c.key_frames.astype(float)
        c.vrule = np.full(clip.joints, rule)
        c.vrate = None
        c.vscale = None
        c.compression = "none"
        packed = ct.pack(c)
        c2 = ct.unpack(packed)
        assert c2.version == version
        assert c2.vrate is None
        assert (c2.vrule is None) if rule == 0 else np.all(c2.vrule == 1)
        dec = decode_contents(c2)
        ref = smooth.smooth_interpolate(kt, c.rotations, x, c.beta, c.gamma, c.side, rule=rule)
        assert np.max(qm.angle(dec.rotations, ref)) < 1e-12
        # the same payload under the header an older writer put on it reads the same
        c3 = ct.unpack(rebuild_container(ct.peek(packed)[2], minor=version[1]))
        assert c3.version == version
        assert np.max(qm.angle(decode_contents(c3).rotations, ref)) < 1e-12
    # rule 2 on a constant joint only: nothing to store, no VRAT, version 1.1
    c = ct.unpack(data)
    c.vrule = np.where(c.rot_const, 2, 0)
    c.vrate = None
    c3 = ct.unpack(ct.pack(c))
    assert c3.version == (1, 1) and c3.vrate is None


# ---------------------------------------------------------------------------
# 9. the rule-2 metric search
# ---------------------------------------------------------------------------

def _corpus_clip(rel, frames):
    from geoanim.io.formats import read_clip
    path = corpus_dir("bvh") / rel
    if not path.is_file():
        pytest.skip(f"{path} not in the corpus")
    clip = read_clip(str(path))
    F = min(frames, clip.frames)
    return clip.copy_with(rotations=clip.rotations[:F], translations=clip.translations[:F],
                          scales=None if clip.scales is None else clip.scales[:F])


def _search_clip():
    walk = corpus_files("bvh", "walk60.bvh")
    if walk:
        return _corpus_clip(walk[0].relative_to(corpus_dir("bvh")), 120)
    any_bvh = corpus_files("bvh", "*.bvh")
    if not any_bvh:
        corpus_dir("bvh")
        pytest.skip("no BVH file in the corpus")
    return _corpus_clip(any_bvh[0].relative_to(corpus_dir("bvh")), 120)


def test_search_metrics_on_a_corpus_window():
    clip = _search_clip()
    F, J = clip.frames, clip.joints
    # freeze one bone, and declare another constant through rot_const
    rot = clip.rotations.copy()
    rot[:, J - 1] = rot[0, J - 1]
    clip = clip.copy_with(rotations=rot)
    kf = ip.keyframe_indices(F, step=6)
    assert len(kf) - 1 <= smooth_fit.SEARCH_WINDOWS * smooth_fit.SEARCH_RUN     # judged whole
    rc = np.all(rot == rot[:1], axis=(0, 2))
    rc[1] = True
    r = smooth_fit.search_metrics(clip, kf, clip.rotations[kf], rot_const=rc)
    assert np.all(r["rot"] <= r["rot_reference"])
    assert np.all(r["searched"] == ~rc)
    ns = ~r["searched"]
    assert ns[1] and ns[J - 1]
    assert np.all(r["beta"][ns] == 1) and np.all(r["gamma"][ns] == 1) and np.all(r["side"][ns] == 0)
    assert np.all(r["rot"][ns] == 0) and np.all(r["rot_reference"][ns] == 0)
    moved = (r["beta"] != 1) | (r["gamma"] != 1)
    assert np.any(moved)                                # the search moved some bone
    assert r["evaluations"] > 0
    # rot / rot_reference are the mean local angles of the rule-2 curves with offsets fitted
    # on all in-between frames (one window: the clip is short), independently recomputed
    inb = np.setdiff1d(np.arange(F), kf)
    kt, x = kf.astype(float), inb.astype(float)
    jj = np.nonzero(r["searched"])[0]
    kq, tq = clip.rotations[kf][:, jj], clip.rotations[inb][:, jj]
    n = len(jj)
    for key, (b, g, s) in (("rot_reference", (np.ones(n), np.ones(n), np.zeros(n, int))),
                           ("rot", (r["beta"][jj], r["gamma"][jj], r["side"][jj]))):
        o, good = smooth.fit_rate_offsets(kt, kq, x, tq, b, g, s)
        cur = smooth.smooth_interpolate(kt, kq, x, b, g, s, rule=2, rate_offsets=o)
        e = qm.angle(cur, tq).mean(axis=0)
        np.testing.assert_allclose(r[key][jj], e, rtol=1e-9, atol=1e-12)
    # where a bone moved, it is better by the margin
    from geoanim.encoder import fit as ft
    assert np.all(r["rot"][moved] < r["rot_reference"][moved] * (1 - ft.MARGIN))


def test_search_metrics_constant_clip():
    clip = _synthetic_clip(F=31, J=3, const=(0, 1, 2))
    kf = ip.keyframe_indices(clip.frames, step=5)
    r = smooth_fit.search_metrics(clip, kf, clip.rotations[kf])
    assert not r["searched"].any()
    assert np.all(r["beta"] == 1) and np.all(r["gamma"] == 1) and np.all(r["side"] == 0)
    assert r["evaluations"] == 0
    # and through the codec: no VRAT, nothing to store
    data, _ = codec.encode_clip(clip, step=5, interp="smooth")
    c = ct.unpack(data)
    assert c.vrate is None and c.version in ((1, 0), (1, 1))
    assert np.max(qm.angle(decode_bytes(data).rotations, clip.rotations)) < 1e-3


# ---------------------------------------------------------------------------
# 10. corpus property: smooth below squad and spline
# ---------------------------------------------------------------------------

EVAL_FILES = [p for p in corpus_files("bvh", "walk60.bvh", "run_forward.bvh", "01_01.bvh")]


@pytest.mark.parametrize("path", EVAL_FILES or [None],
                         ids=[p.name for p in EVAL_FILES] or ["corpus-absent"])
def test_smooth_beats_squad_and_spline_on_corpus(path):
    from geoanim.evaluate import methods as evaluate
    if path is None:
        corpus_dir("bvh")
        pytest.skip("none of walk60, run_forward, 01_01 in the corpus")
    clip = _corpus_clip(path.relative_to(corpus_dir("bvh")), 150)
    ev = evaluate.evaluate_clip(clip, methods=["slerp", "squad", "spline", "smooth"], steps=(4,))
    q = {row["method"]: row["q_rot_deg"] for row in ev["results"]}
    assert set(q) == {"slerp", "squad", "spline", "smooth"}
    assert q["smooth"] < q["squad"] and q["smooth"] < q["spline"], q
