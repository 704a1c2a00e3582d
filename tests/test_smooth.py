"""Tests of the smooth geodesic-family mode (geoanim.curves.smooth, issue 10)."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation, RotationSpline

from geoanim.core import geodesic as gd
from geoanim.curves import interpolation as ip
from geoanim.core import quaternion as qm
from geoanim.curves import smooth
from geoanim.errors import GeoanimError
from geoanim.decode import decode_bytes, decode_contents
from geoanim.encoder import bone_curves, smooth_fit

from conftest import chain_clip, corpus_dir, one_sided_velocity

METRICS = [  # (beta, gamma, side) per joint
    (1.0, 1.0, 0), (1.0, 1.0, 1), (0.5, 1.7, 0), (2.0, 0.6, 1), (1.3, 0.4, 0), (0.7, 2.5, 1),
]


def _keys(K=9, seed=0, spread=0.35):
    rng = np.random.default_rng(seed)
    J = len(METRICS)
    kt = np.cumsum(np.r_[0.0, rng.uniform(0.04, 0.16, K - 1)])          # non-uniform spacing
    drift = np.linspace(0, 1.2, K)[:, None, None] * rng.normal(size=(1, J, 3))
    kq = qm.make_continuous(qm.from_rotvec(drift + spread * rng.normal(size=(K, J, 3))), axis=0)
    b, g, s = (np.array(c) for c in zip(*METRICS))
    return kt, kq, b, g, s


def test_passes_through_keyframes():
    kt, kq, b, g, s = _keys()
    out = smooth.smooth_interpolate(kt, kq, kt, b, g, s)
    assert np.max(qm.angle(out, kq)) < 1e-9
    # and just next to the keys (the telescoped end of each segment, not the exact copy)
    eps = 1e-9
    near = smooth.smooth_interpolate(kt, kq, np.r_[kt[1:] - eps], b, g, s)
    assert np.max(qm.angle(near, kq[1:])) < 1e-6


def test_registry_and_interpolate():
    kt, kq, b, g, s = _keys(K=5)
    assert "smooth" in ip.GEODESIC_MODES
    t = np.linspace(kt[0] - 0.1, kt[-1] + 0.1, 37)
    a = ip.interpolate("smooth", kt, kq, t, beta=b, gamma=g, side=s)
    c = smooth.smooth_interpolate(kt, kq, t, b, g, s)
    assert a.shape == (37, len(METRICS), 4)
    np.testing.assert_allclose(a, c, atol=0)
    assert np.all(np.sum(a[1:] * a[:-1], axis=-1) >= 0)            # hemisphere-continuous


@pytest.mark.parametrize("scale", [1.0, np.array([0.5, 1.25, 0.875, 1.5, 0.25, 1.0])])
def test_c1_at_keyframes(scale, h_big=1e-3, h_small=1e-4):
    """Angular velocity from the left and from the right of every inner key agree; the
    difference shrinks like h² with the FD step (O(h²) one-sided differences), and is
    below 1e-4 of the speed at h = 1e-4.  The piecewise geodesic fails the same check."""
    kt, kq, b, g, s = _keys()
    fn = lambda T: smooth.smooth_interpolate(kt, kq, T, b, g, s, scale=scale)
    inner = kt[1:-1]
    jumps = []
    for h in (h_big, h_small):
        wl, wr, _ = one_sided_velocity(fn, inner, h)
        jumps.append(np.max(np.linalg.norm(wl - wr, axis=-1)))
        speed = np.max(np.linalg.norm(wl, axis=-1))
    assert jumps[1] < 1e-4 * speed
    assert jumps[1] < 0.05 * jumps[0]
    geo = lambda T: ip.geodesic_interpolate(kt, kq, T, b, g, s)
    wl, wr, _ = one_sided_velocity(geo, inner, h_small)
    assert np.max(np.linalg.norm(wl - wr, axis=-1)) > 0.1 * speed     # corners


def test_key_velocity_is_the_spline_velocity():
    """The curve's velocity at key k (body frame for left, spatial for right) is m_k."""
    kt, kq, b, g, s = _keys(K=6)
    _, _, _, m, ok = smooth.smooth_controls(kt, kq, b, g, s.astype(bool))
    assert ok.all()
    h = 1e-5
    fn = lambda T: smooth.smooth_interpolate(kt, kq, T, b, g, s)
    wl, wr, _ = one_sided_velocity(fn, kt[1:-1], h)
    q0 = kq[1:-1]
    # body velocity -> spatial for right-invariant joints
    spatial = qm.rotate(q0, wr)
    w = np.where(s.astype(bool)[None, :, None], spatial, wr)
    np.testing.assert_allclose(w, m[1:-1], atol=1e-4 * np.abs(m).max())


def test_biinvariant_equals_exponential_chart_spline_reference():
    """beta = gamma = 1: independent implementation with scipy Rotation of the curve
    q_k · Exp(Hermite(0, X_k, Δ m_k, Δ J_r⁻¹(X_k) m_{k+1})) with the key rates of the
    linear exponential-chart spline system (natural ends)."""
    kt, kq, _, _, _ = _keys(K=8, seed=3)
    J = kq.shape[1]
    t = np.linspace(kt[0], kt[-1], 101)
    got = smooth.smooth_interpolate(kt, kq, t, np.ones(J), np.ones(J), np.zeros(J, int))

    def jr_inv(x):  # (3,) -> (3, 3), inverse right Jacobian of SO(3)
        th = np.linalg.norm(x)
        H = np.array([[0, -x[2], x[1]], [x[2], 0, -x[0]], [-x[1], x[0], 0]])
        c = 1 / 12 if th < 1e-6 else 1 / th**2 - (1 + np.cos(th)) / (2 * th * np.sin(th))
        return np.eye(3) + 0.5 * H + c * H @ H

    K = len(kt)
    dt = np.diff(kt)
    ref = np.empty((len(t), J, 4))
    for j in range(J):
        R = Rotation.from_quat(np.roll(kq[:, j], -1, axis=-1))
        X = [(R[k].inv() * R[k + 1]).as_rotvec() for k in range(K - 1)]
        Y = [(R[k + 1].inv() * R[k]).as_rotvec() for k in range(K - 1)]
        A = np.zeros((3 * K, 3 * K))
        rhs = np.zeros(3 * K)
        for k in range(K):
            sl = slice(3 * k, 3 * k + 3)
            if k == 0:
                A[sl, sl] = 2 * np.eye(3)
                A[sl, 3:6] = jr_inv(X[0])
                rhs[sl] = 3 * X[0] / dt[0]
            elif k == K - 1:
                A[sl, sl] = 2 * np.eye(3)
                A[sl, 3 * k - 3:3 * k] = jr_inv(Y[-1])
                rhs[sl] = -3 * Y[-1] / dt[-1]
            else:
                A[sl, sl] = 2 * (dt[k - 1] + dt[k]) * np.eye(3)
                A[sl, 3 * k - 3:3 * k] = dt[k] * jr_inv(Y[k - 1])
                A[sl, 3 * k + 3:3 * k + 6] = dt[k - 1] * jr_inv(X[k])
                rhs[sl] = 3 * (-dt[k] / dt[k - 1] * Y[k - 1] + dt[k - 1] / dt[k] * X[k])
        m = np.linalg.solve(A, rhs).reshape(K, 3)
        for i, ti in enumerate(t):
            k = min(np.searchsorted(kt, ti, side="right") - 1, K - 2)
            u = (ti - kt[k]) / dt[k]
            x = ((u**3 - 2 * u**2 + u) * dt[k] * m[k] + (3 * u**2 - 2 * u**3) * X[k]
                 + (u**3 - u**2) * dt[k] * jr_inv(X[k]) @ m[k + 1])
            ref[i, j] = np.roll((R[k] * Rotation.from_rotvec(x)).as_quat(), 1)
    assert np.max(qm.angle(got, ref)) < 1e-12


def test_biinvariant_with_rotationspline_rates_is_rotationspline():
    """Given scipy RotationSpline's key rates, the beta = gamma = 1 curve is RotationSpline."""
    kt, kq, _, _, _ = _keys(K=7, seed=5)
    J = kq.shape[1]
    t = np.linspace(kt[0], kt[-1], 83)
    rates = np.empty((len(kt), J, 3))
    ref = np.empty((len(t), J, 4))
    for j in range(J):
        spl = RotationSpline(kt, qm.to_scipy(kq[:, j]))
        rates[:, j] = spl(kt, 1)
        ref[:, j] = qm.from_scipy(spl(t))
    got = smooth.smooth_interpolate(kt, kq, t, np.ones(J), np.ones(J), np.zeros(J, int),
                                    key_velocities=rates)
    assert np.max(qm.angle(got, ref)) < 1e-12


def test_two_keys_biinvariant_is_slerp():
    kt, kq, _, _, _ = _keys(K=2)
    J = kq.shape[1]
    t = np.linspace(kt[0], kt[-1], 11)
    for side in (0, 1):
        got = smooth.smooth_interpolate(kt, kq, t, np.ones(J), np.ones(J), np.full(J, side))
        ref = ip.interpolate("slerp", kt, kq, t)
        assert np.max(qm.angle(got, ref)) < 1e-12


def test_left_right_consistency():
    """Inversion maps the right-invariant metric to the left-invariant one: the right
    curve through q_k is the inverse of the left curve through q_k⁻¹."""
    kt, kq, b, g, _ = _keys(K=7, seed=2)
    J = kq.shape[1]
    t = np.linspace(kt[0], kt[-1], 57)
    right = smooth.smooth_interpolate(kt, kq, t, b, g, np.ones(J, int))
    left = smooth.smooth_interpolate(kt, qm.conj(kq), t, b, g, np.zeros(J, int))
    assert np.max(qm.angle(right, qm.conj(left))) < 1e-9
    # and the two sides differ for a non-bi-invariant metric
    other = smooth.smooth_interpolate(kt, kq, t, b, g, np.zeros(J, int))
    assert np.max(qm.angle(right[:, 2:], other[:, 2:])) > 1e-4


def test_fourth_order_convergence():
    """On a smooth curve the error falls at least ~h⁴ (halving h: factor >= 10),
    for bi-invariant and fitted-like metrics (the piecewise geodesic falls ~h²)."""
    def curve(t):
        a = np.stack([np.sin(1.3 * t), 0.7 * np.cos(0.9 * t), 0.5 * t], -1)
        c = np.stack([0.3 * t**2, np.sin(2.1 * t + 0.3), 0.2 * np.cos(t)], -1)
        return qm.mul(qm.from_rotvec(a), qm.from_rotvec(c))
    tt = np.linspace(1.0, 3.0, 401)
    ref = curve(tt)[:, None]
    for b, g, s in [(1, 1, 0), (1.5, 0.7, 1)]:
        errs = []
        for h in (0.2, 0.1):
            kt = np.arange(0, 4 + 1e-9, h)
            kq = qm.make_continuous(curve(kt)[:, None], axis=0)
            out = smooth.smooth_interpolate(kt, kq, tt, b, g, s)
            errs.append(np.max(qm.angle(out, ref)))
        assert errs[1] < errs[0] / 10


# ---------------------------------------------------------------------------
# ingredients
# ---------------------------------------------------------------------------

def test_terminal_velocity_is_minus_back_log():
    kt, kq, b, g, s = _keys(K=5)
    a, ok = gd.log(kq[:-1], kq[1:], b, g, s)
    back, ok2 = gd.log(kq[1:], kq[:-1], b, g, s)
    assert ok.all() and ok2.all()
    rel = np.where(s.astype(bool)[None, :, None], qm.mul(kq[1:], qm.conj(kq[:-1])),
                   qm.mul(qm.conj(kq[:-1]), kq[1:]))
    tv = smooth.terminal_velocity(a, rel, b, g, s)
    np.testing.assert_allclose(tv, -back, atol=1e-9)


def test_exp_differential_matches_closed_form_and_exp():
    rng = np.random.default_rng(4)
    x = rng.normal(size=(8, 3)) * 0.6
    right = np.arange(8) % 2 == 1
    one = np.ones(8)
    closed = smooth.exp_differential(x, one, one, right, inverse=False)
    fd = smooth.exp_differential(x, one + 1e-15, one, right, inverse=False)   # FD path
    np.testing.assert_allclose(fd, closed, atol=1e-8)
    # general metric: D(x) ξ is the velocity of exp(p, x + tξ) at t = 0
    b, g = np.full(8, 1.8), np.full(8, 0.6)
    D = smooth.exp_differential(x, b, g, right, inverse=False)
    xi = rng.normal(size=(8, 3))
    h = 1e-6
    p = qm.from_rotvec(rng.normal(size=(8, 3)))
    e0 = gd.exp(p, x, b, g, right.astype(int))
    e1 = gd.exp(p, x + h * xi, b, g, right.astype(int))
    rel = np.where(right[:, None], qm.mul(e1, qm.conj(e0)), qm.mul(qm.conj(e0), e1))
    np.testing.assert_allclose(qm.to_rotvec(rel) / h, np.einsum("nab,nb->na", D, xi), atol=1e-4)


def test_log_failure_falls_back_to_biinvariant(monkeypatch):
    kt, kq, b, g, s = _keys(K=5)
    real = gd.log

    def failing(p, q, beta, gamma, side, **kw):
        v, ok = real(p, q, beta, gamma, side, **kw)
        ok = np.array(ok, copy=True)
        if ok.shape[-1] == len(METRICS):
            ok[..., 2] = False                   # joint 2 never converges
        return v, ok
    monkeypatch.setattr(gd, "log", failing)
    t = np.linspace(kt[0], kt[-1], 31)
    out, good = smooth.smooth_interpolate(kt, kq, t, b, g, s, return_ok=True)
    monkeypatch.setattr(gd, "log", real)
    assert list(np.nonzero(~good)[0]) == [2]
    ref = smooth.smooth_interpolate(kt, kq[:, 2:3], t, 1.0, 1.0, s[2:3])
    assert np.max(qm.angle(out[:, 2:3], ref)) < 1e-12


def test_bad_input():
    kt, kq, b, g, s = _keys(K=4)
    with pytest.raises(GeoanimError):
        smooth.smooth_interpolate(kt, kq, kt, b, g, s, scale=-1.0)
    with pytest.raises(GeoanimError):
        smooth.smooth_interpolate(kt, kq, kt, b, g, s, scale=np.ones(2))
    with pytest.raises(GeoanimError):
        smooth.smooth_interpolate(kt, kq, kt, -b, g, s)
    with pytest.raises(GeoanimError):
        smooth.smooth_interpolate(kt[::-1], kq, kt, b, g, s)
    with pytest.raises(GeoanimError):
        smooth.smooth_interpolate(kt, kq, kt, b, g, s, key_velocities=np.zeros((2, 2, 3)))
    one = smooth.smooth_interpolate(kt[:1], kq[:1], np.array([0.0, 1.0]), b, g, s)
    assert np.max(qm.angle(one, kq[:1])) < 1e-15


# ---------------------------------------------------------------------------
# fitting on a real clip
# ---------------------------------------------------------------------------

def _corpus_window(frames=120):
    from geoanim.io.formats import read_clip
    path = corpus_dir("bvh") / "games-105" / "walk60.bvh"
    if not path.is_file():
        pytest.skip(f"{path} not in the corpus")
    clip = read_clip(str(path))
    F = min(frames, clip.frames)
    return clip, F


def test_fitted_metric_never_worse_than_its_biinvariant_case():
    """The codec's per-bone fit with the smooth mode (the fitted-rate metric search, then
    the choice on all in-between frames): bone by bone, the stored curve's objective is at
    most that of the mode's own beta = gamma = 1 case ((1, 1, left), fitted rates)."""
    fit = pytest.importorskip("geoanim.encoder.fit")
    clip, F = _corpus_window(90)
    clip = clip.copy_with(rotations=clip.rotations[:F], translations=clip.translations[:F],
                          scales=None if clip.scales is None else clip.scales[:F])
    ki = ip.keyframe_indices(F, step=6)
    fr = smooth_fit.fit_clip_smooth(clip, ki, objective="rot")
    assert np.all(fr.score <= fr.score_slerp)
    assert np.any(fr.beta != 1.0) or np.any(fr.gamma != 1.0)     # the search moved some bone
    J = clip.joints
    kq = clip.rotations[ki]
    ch = bone_curves.choose_bone_curves(clip, ki, kq, fr.beta, fr.gamma, fr.side, objective="rot")
    x = np.arange(F, dtype=float)
    mask = np.ones(F, dtype=bool)
    mask[ki] = False
    kt = ki.astype(float)
    fitted = smooth.smooth_interpolate(kt, kq, x, ch["beta"], ch["gamma"], ch["side"],
                                       scale=ch["scale"], rule=ch["rule"],
                                       rate_offsets=ch["rate_offsets"])
    one, zero = np.ones(J), np.zeros(J, int)
    o1, _ = smooth.fit_rate_offsets(kt, kq, x[mask], clip.rotations[mask], one, one, zero)
    base = smooth.smooth_interpolate(kt, kq, x, one, one, zero, rule=2, rate_offsets=o1)
    e_fit = qm.angle(fitted[mask], clip.rotations[mask]).mean(axis=0)
    e_one = qm.angle(base[mask], clip.rotations[mask]).mean(axis=0)
    assert np.all(e_fit <= e_one * (1 + 1e-9) + 1e-12)


# ---------------------------------------------------------------------------
# the codec path: fitted scale stored in the container (section VSCL)
# ---------------------------------------------------------------------------

def _synthetic_clip(F=41, J=3, seed=7):
    return chain_clip(F, J, seed)


def test_container_stores_scale():
    from geoanim.encoder import encode as codec
    from geoanim.format import container
    clip = _synthetic_clip()
    data, rep = codec.encode_clip(clip, step=4, interp="smooth", objective="rot")
    c = container.unpack(data)
    assert c.interp == "smooth"
    dec = decode_bytes(data)
    kf = c.key_frames
    x = np.arange(clip.frames, dtype=np.float64)
    vs = c.vscale if c.vscale is not None else np.ones(clip.joints)
    vr = c.vrule if c.vrule is not None else np.zeros(clip.joints, int)
    ro = None if c.vrate is None else smooth.dequantize_rate_offsets(c.vrate, c.vrate_quantum)
    ref = smooth.smooth_interpolate(kf.astype(float), c.rotations, x, c.beta, c.gamma, c.side, scale=vs,
                                    rule=vr, rate_offsets=ro)
    assert np.max(qm.angle(dec.rotations, ref)) < 1e-12
    assert np.max(qm.angle(dec.rotations[kf], c.rotations)) < 1e-9
    # round trip of the sections, and a file without them reads as scale 1, rule 0
    if c.vscale is not None:
        assert np.all(np.round(c.vscale * 8) == c.vscale * 8)
        c2 = container.unpack(container.pack(c))
        np.testing.assert_array_equal(c2.vscale, c.vscale)
    c.vrule = np.arange(clip.joints) % 2
    c2 = container.unpack(container.pack(c))
    np.testing.assert_array_equal(c2.vrule, c.vrule)
    assert c2.version == (1, 1)                       # VRUL is a 1.1 section
    d2 = decode_contents(c2)
    ref2 = smooth.smooth_interpolate(kf.astype(float), c.rotations, x, c.beta, c.gamma, c.side,
                                     scale=vs, rule=c.vrule)
    assert np.max(qm.angle(d2.rotations, ref2)) < 1e-12
    c.vscale = None
    c.vrule = np.zeros(clip.joints, int)
    c3 = container.unpack(container.pack(c))
    assert c3.vscale is None and c3.vrule is None
    assert c3.version == (1, 0)
    c.vscale = np.full(clip.joints, 0.3)
    with pytest.raises(GeoanimError):
        container.pack(c)
    c.vscale = None
    c.vrule = np.full(clip.joints, 3)
    with pytest.raises(GeoanimError):
        container.pack(c)


def test_encoded_scale_never_worse_than_scale_one():
    from geoanim.encoder import encode as codec
    from geoanim.format import container
    clip = _synthetic_clip(seed=11)
    data, _ = codec.encode_clip(clip, step=5, interp="smooth", objective="rot")
    c = container.unpack(data)
    inb = np.setdiff1d(np.arange(clip.frames), c.key_frames)
    dec = decode_bytes(data)
    one = decode_bytes(data, metric=(1.0, 1.0, "left"))      # the beta = gamma = 1 case
    e_fit = qm.angle(dec.rotations[inb], clip.rotations[inb]).mean(axis=0)
    e_one = qm.angle(one.rotations[inb], clip.rotations[inb]).mean(axis=0)
    assert np.all(e_fit <= e_one * (1 + 1e-9) + 1e-15)


def test_extreme_metrics_stay_finite():
    """Strongly anisotropic metrics (the fit's grid corners) with large key steps: the
    differential can be near-singular; those joints fall back to beta = gamma = 1."""
    rng = np.random.default_rng(0)
    K, J = 12, 6
    kt = np.arange(K) / 10.0
    kq = qm.make_continuous(qm.from_rotvec(rng.normal(size=(K, J, 3)) * 0.8), axis=0)
    b = np.array([20, 1 / 20, 20, 1 / 20, 1, 4.47])
    g = np.array([1 / 20, 20, 20, 1 / 20, 1, 1 / 4.47])
    s = np.array([0, 1, 0, 1, 0, 1])
    t = np.linspace(0, 1.1, 50)
    out, good = smooth.smooth_interpolate(kt, kq, t, b, g, s, return_ok=True)
    assert np.all(np.isfinite(out)) and good[4]
    assert np.max(qm.angle(smooth.smooth_interpolate(kt, kq, kt, b, g, s), kq)) < 1e-9
    ref = smooth.smooth_interpolate(kt, kq[:, ~good], t, 1.0, 1.0, s[~good])
    assert np.max(qm.angle(out[:, ~good], ref)) < 1e-12


# ---------------------------------------------------------------------------
# the pose-context choice of choose_bone_curves
# ---------------------------------------------------------------------------

def _clip_q(clip, rot_hat, kf):
    """Independent clip-level (q_rot [rad], q_loc_rel) on the in-between frames."""
    from geoanim.core.kinematics import forward
    inb = np.setdiff1d(np.arange(clip.frames), kf)
    x = np.arange(clip.frames, dtype=float)
    tra = ip.interpolate_vectors(kf.astype(float), clip.translations[kf], x)
    src, _, _ = forward(clip.skeleton.parents, clip.rotations, clip.translations)
    pos, _, _ = forward(clip.skeleton.parents, rot_hat, tra)
    anim = clip.animated_rotation
    r = qm.angle(clip.rotations[inb][:, anim], rot_hat[inb][:, anim]).mean()
    l = np.linalg.norm(pos[inb] - src[inb], axis=-1).mean() / clip.skeleton.height()
    return r, l


def _decode_choice(clip, kf, ch):
    x = np.arange(clip.frames, dtype=float)
    return smooth.smooth_interpolate(kf.astype(float), clip.rotations[kf], x, ch["beta"], ch["gamma"],
                                     ch["side"], scale=ch["scale"], rule=ch.get("rule", 0),
                                     rate_offsets=ch.get("rate_offsets"))


@pytest.mark.parametrize("seed", [3, 11])
def test_pose_choice_lowers_the_clip_objective(seed):
    """Bone by bone the score is at most the reference's ((1, 1, left), scale 1),
    the clip-level q_rot/R0 + q_loc_rel/L0 is at most the reference's (2), and each moved bone's
    score difference is exactly the change of that clip-level objective in its context
    (ancestors at their choice, subtree at the reference): one root-down pass, spline rule."""
    clip = _synthetic_clip(F=49, J=4, seed=seed)
    kf = ip.keyframe_indices(clip.frames, step=4)
    J = clip.joints
    b, g, sd = np.full(J, 1.6), np.full(J, 0.7), np.arange(J) % 2
    ch = bone_curves.choose_bone_curves(clip, kf, clip.rotations[kf], b, g, sd, objective="hybrid",
                               rules=(0,), passes=1)
    assert np.all(ch["score"] <= ch["score_reference"])
    ref = {"beta": np.ones(J), "gamma": np.ones(J), "side": np.zeros(J, int), "scale": np.ones(J)}
    r0, l0 = _clip_q(clip, _decode_choice(clip, kf, ref), kf)
    r1, l1 = _clip_q(clip, _decode_choice(clip, kf, ch), kf)
    moved = ch["score"] < ch["score_reference"]
    assert moved.any()                         # the test clip is not a trivial case
    assert r1 / r0 + l1 / l0 < 2.0
    parents = clip.skeleton.parents
    for j in np.nonzero(moved)[0]:
        anc, p = [], parents[j]
        while p >= 0:
            anc.append(p)
            p = parents[p]
        ctx = {k: v.copy() for k, v in ref.items()}
        for k in ctx:
            ctx[k][anc] = ch[k][anc]
        qa = _clip_q(clip, _decode_choice(clip, kf, ctx), kf)
        for k in ctx:
            ctx[k][j] = ch[k][j]
        qb = _clip_q(clip, _decode_choice(clip, kf, ctx), kf)
        np.testing.assert_allclose((qb[0] - qa[0]) / r0 + (qb[1] - qa[1]) / l0,
                                   ch["score"][j] - ch["score_reference"][j], rtol=1e-6, atol=1e-12)


@pytest.mark.parametrize("seed", [3, 11, 19])
def test_pose_choice_default_never_above_reference(seed):
    """Default choice (spline and fitted rules, two passes): bone by bone the score is at most
    the reference's ((1, 1, left) with fitted rates) in its context, and the returned clip-level
    objective is the independently computed q_rot/R0 + q_loc_rel/L0, at most the reference's 2."""
    clip = _synthetic_clip(F=49, J=4, seed=seed)
    kf = ip.keyframe_indices(clip.frames, step=4)
    J = clip.joints
    b, g, sd = np.full(J, 0.6), np.full(J, 1.8), np.arange(J) % 2
    ch = bone_curves.choose_bone_curves(clip, kf, clip.rotations[kf], b, g, sd, objective="hybrid")
    assert set(np.unique(ch["rule"])) <= {0, 2}
    assert np.all(ch["score"] <= ch["score_reference"])
    inb = np.setdiff1d(np.arange(clip.frames), kf)
    one, zero = np.ones(J), np.zeros(J, int)
    o1, _ = smooth.fit_rate_offsets(kf.astype(float), clip.rotations[kf], inb.astype(float),
                                    clip.rotations[inb], one, one, zero)
    ref = {"beta": one, "gamma": one, "side": zero, "scale": one, "rule": np.full(J, 2),
           "rate_offsets": o1}
    r0, l0 = _clip_q(clip, _decode_choice(clip, kf, ref), kf)
    r1, l1 = _clip_q(clip, _decode_choice(clip, kf, ch), kf)
    np.testing.assert_allclose(ch["objective_reference"], 2.0, rtol=1e-9)
    np.testing.assert_allclose(r1 / r0 + l1 / l0, ch["objective"], rtol=1e-9)
    assert ch["objective"] <= 2.0


def test_bessel_rule_is_squad_tangent_hermite():
    """Rule 1 at beta = gamma = 1 on uniform keys: the key velocities are Catmull-Rom's
    (Squad's) tangents, the curve is C1 and passes through the keys."""
    kt, kq, _, _, _ = _keys(K=8, seed=2)
    kt = np.arange(len(kt)) * 0.1
    J = kq.shape[1]
    one = np.ones(J)
    X, V0, V1, m, ok = smooth.smooth_controls(kt, kq, one, one, np.zeros(J, bool), rule=1)
    r = np.stack([qm.to_rotvec(qm.mul(qm.conj(kq[k]), kq[k + 1])) for k in range(len(kt) - 1)])
    cr = (r[1:] + r[:-1]) / (2 * 0.1)                 # Catmull-Rom: mean of the two chords
    np.testing.assert_allclose(m[1:-1], cr, atol=1e-12)
    np.testing.assert_allclose(m[0], r[0] / 0.1, atol=1e-12)
    out = smooth.smooth_interpolate(kt, kq, kt, one, one, 0, rule=1)
    assert np.max(qm.angle(out, kq)) < 1e-9
    b, g, s = (np.array(c) for c in zip(*METRICS))
    fn = lambda t: smooth.smooth_interpolate(kt, kq, t, b, g, s, rule=1)
    t0 = kt[1:-1]
    wl, wr, _ = one_sided_velocity(fn, t0, 1e-4)
    sp = np.linalg.norm(wl, axis=-1)
    assert np.all(np.linalg.norm(wl - wr, axis=-1) <= 1e-4 * np.maximum(sp, 1e-3))
    with pytest.raises(GeoanimError):
        smooth.smooth_interpolate(kt, kq, kt, one, one, 0, rule=3)


def test_pose_choice_zero_scale_is_handled():
    """A zero scale above a bone makes its parent map singular: no error, still <= reference."""
    from geoanim.clip import Clip
    base = _synthetic_clip(F=41, J=4, seed=3)
    sc = np.ones((41, 4, 3))
    sc[:, 1] = 0.0
    clip = Clip(skeleton=base.skeleton, fps=30.0, rotations=base.rotations,
                translations=base.translations, scales=sc)
    kf = ip.keyframe_indices(clip.frames, step=4)
    ch = bone_curves.choose_bone_curves(clip, kf, clip.rotations[kf], np.full(4, 1.5), np.full(4, 0.7),
                               np.zeros(4, int))
    assert np.all(np.isfinite(ch["score"])) and ch["objective"] <= ch["objective_reference"]
