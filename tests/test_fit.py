"""The per-bone metric fit (geoanim.encoder.fit)."""

import numpy as np
import pytest

from geoanim.encoder import fit
from geoanim.core import geodesic as gd
from geoanim.curves import interpolation as ip
from geoanim.core import quaternion as qm
from geoanim.clip import Clip, Skeleton
from geoanim.core.kinematics import forward


def _chain_clip(F=41, J=3, metrics=None, seed=0, scales=False, end_site=True):
    """A chain whose bones each follow one geodesic of a given metric."""
    rng = np.random.default_rng(seed)
    if metrics is None:
        metrics = [(6.0, 0.2, 1), (0.1, 8.0, 0), (1.0, 1.0, 0)][:J]
    t = np.linspace(0.0, 1.0, F)
    rot = np.empty((F, J, 4))
    for j, (b, g, s) in enumerate(metrics):
        p = qm.normalize(rng.normal(size=4))
        v = rng.normal(size=3)
        v *= 1.6 / np.linalg.norm(v)
        rot[:, j] = gd.sample(np.broadcast_to(p, (F, 4)), np.broadcast_to(v, (F, 3)), b, g, s, t)
    offsets = np.array([[0.0, 0.0, 0.0]] + [[0.0, 1.0 + 0.3 * j, 0.2] for j in range(1, J)])
    tr = np.broadcast_to(offsets, (F, J, 3)).copy()
    tr[:, 0] = rng.normal(size=3) + t[:, None] * np.array([1.0, 0.0, 0.5])
    sc = None
    if scales:
        sc = np.ones((F, J, 3))
        sc[:, 1] = 1.0 + 0.3 * t[:, None] * np.array([1.0, 0.5, 2.0])
    sk = Skeleton(names=[f"b{j}" for j in range(J)], parents=[-1] + list(range(J - 1)),
                  offsets=offsets, end_sites=[None] * (J - 1) + ([np.array([0.0, 0.7, 0.1])] if end_site else [None]))
    return Clip(skeleton=sk, fps=30.0, rotations=rot, translations=tr, scales=sc,
                animated_translation=np.array([True] + [False] * (J - 1)), source_format="bvh")


def test_recovers_a_known_metric():
    clip = _chain_clip()
    kf = ip.keyframe_indices(clip.frames, step=8)
    r = fit.fit_clip(clip, kf, objective="rot")
    # the first two bones move along non-SLERP geodesics: the fit beats SLERP clearly
    assert np.all(r.rot[:2] < 0.25 * r.rot_slerp[:2])
    assert r.side[0] == 1 and r.side[1] == 0
    # on the right side of 1 (the valleys of the objective are long and narrow)
    assert r.beta[0] > 1 and r.gamma[0] < 1 and r.gamma[1] > 1 and r.beta[1] < 1
    # the third is SLERP already: ties go to (1, 1, left)
    assert (r.beta[2], r.gamma[2], r.side[2]) == (1.0, 1.0, 0)
    assert np.all(r.score <= r.score_slerp)
    assert np.all((r.beta >= fit.BOUNDS[0]) & (r.beta <= fit.BOUNDS[1]))


@pytest.mark.parametrize("objective", ["rot", "pos", "hybrid"])
def test_never_worse_than_slerp_and_deterministic(objective):
    clip = _chain_clip(F=33, seed=3)
    kf = ip.keyframe_indices(clip.frames, step=4)
    a = fit.fit_clip(clip, kf, objective=objective)
    b = fit.fit_clip(clip, kf, objective=objective)
    assert np.all(a.score <= a.score_slerp)
    for k in ("beta", "gamma", "side", "score"):
        assert np.array_equal(getattr(a, k), getattr(b, k))
    # the result is what bone_objectives measures on the decoded keys
    x = np.arange(clip.frames)
    qf = fit.sample_rotations("geodesic", kf, clip.rotations[kf], x, a.beta, a.gamma, a.side)
    one = np.ones(clip.joints)
    qs = fit.sample_rotations("geodesic", kf, clip.rotations[kf], x, one, one, np.zeros(clip.joints))
    s_fit, _, _ = fit.bone_objectives(clip, kf, qf, qf, objective=objective)
    s_sl, _, _ = fit.bone_objectives(clip, kf, qs, qf, objective=objective)
    assert np.allclose(s_fit, a.score, rtol=1e-9, atol=1e-15)
    assert np.all(s_fit <= s_sl * (1 + 1e-9))


def test_objective_matches_brute_force_kinematics():
    """pos part of bone j: ancestors from q_context, j from q_self, subtree at the source."""
    clip = _chain_clip(F=21, J=3, scales=True, seed=5)
    kf = np.array([0, 10, 20])
    rng = np.random.default_rng(1)
    q_self = qm.normalize(clip.rotations + 0.05 * rng.normal(size=clip.rotations.shape))
    q_ctx = qm.normalize(clip.rotations + 0.05 * rng.normal(size=clip.rotations.shape))
    t_hat = clip.translations + 0.01 * rng.normal(size=clip.translations.shape)
    s_hat = clip.scales * (1 + 0.01 * rng.normal(size=clip.scales.shape))
    s, r, p = fit.bone_objectives(clip, kf, q_self, q_ctx, t_hat, s_hat, objective="hybrid")
    inb = np.setdiff1d(np.arange(clip.frames), kf)
    sk = clip.skeleton
    pos_src, _, lin_src = forward(sk.parents, clip.rotations, clip.translations, clip.scales)
    end_src = pos_src[:, 2] + np.einsum("fab,b->fa", lin_src[:, 2], sk.end_sites[2])
    for j in range(3):
        rot = clip.rotations.copy()
        tr = clip.translations.copy()
        sc = clip.scales.copy()
        rot[:, :j] = q_ctx[:, :j]
        tr[:, :j + 1] = t_hat[:, :j + 1]
        sc[:, :j + 1] = s_hat[:, :j + 1]
        rot[:, j] = q_self[:, j]
        pos, _, lin = forward(sk.parents, rot, tr, sc)
        end = pos[:, 2] + np.einsum("fab,b->fa", lin[:, 2], sk.end_sites[2])
        errs = [np.linalg.norm(pos[inb, d] - pos_src[inb, d], axis=-1) for d in range(j + 1, 3)]
        errs.append(np.linalg.norm(end[inb] - end_src[inb], axis=-1))
        expect_pos = np.mean(errs)
        expect_rot = np.mean(qm.angle(q_self[inb, j], clip.rotations[inb, j]))
        assert np.isclose(p[j], expect_pos, rtol=1e-10), j
        assert np.isclose(r[j], expect_rot, rtol=1e-10), j
        assert np.isclose(s[j], 0.5 * (expect_rot + expect_pos / sk.height()), rtol=1e-10)


def test_trivial_cases_keep_slerp():
    clip = _chain_clip(F=9)
    # every frame a key: nothing to fit
    r = fit.fit_clip(clip, np.arange(9))
    assert np.all(r.beta == 1) and np.all(r.gamma == 1) and np.all(r.side == 0)
    assert not r.searched.any()
    # constant tracks are not searched
    still = clip.copy_with(rotations=np.broadcast_to(clip.rotations[:1], clip.rotations.shape).copy())
    r = fit.fit_clip(still, np.array([0, 4, 8]))
    assert not r.searched.any() and np.all(r.beta == 1)


def test_search_frames_subset():
    kf = np.arange(0, 2001, 8)
    inb = np.setdiff1d(np.arange(2001), kf)
    xs = fit.search_frames(kf, inb)
    assert len(np.unique(np.searchsorted(kf, xs, side="right"))) == fit.COARSE_SEGMENTS
    assert np.all(np.isin(xs, inb)) and np.all(np.diff(xs) > 0)


def test_candidates_contain_slerp_first():
    b, g, s = fit.candidates()
    assert (b[0], g[0], s[0]) == (1.0, 1.0, 0)
    assert len(b) == 2 * len(fit.COARSE_GRID) ** 2 - 1
    assert b.min() == pytest.approx(fit.BOUNDS[0]) and b.max() == pytest.approx(fit.BOUNDS[1])
    assert len(set(zip(b, g, s))) == len(b)


def test_bad_arguments():
    from geoanim.errors import GeoanimError
    clip = _chain_clip(F=9)
    with pytest.raises(GeoanimError, match="objective"):
        fit.fit_clip(clip, np.array([0, 8]), objective="speed")
    with pytest.raises(GeoanimError, match="interpolation"):
        fit.fit_clip(clip, np.array([0, 8]), interp="nope")


def test_validation_in_frame_chunks_is_the_same(monkeypatch):
    clip = _chain_clip(F=41, seed=7, scales=True)
    kf = ip.keyframe_indices(clip.frames, step=4)
    a = fit.fit_clip(clip, kf, objective="hybrid")
    monkeypatch.setattr(fit, "VALIDATION_CHUNK", 7)
    b = fit.fit_clip(clip, kf, objective="hybrid")
    assert np.array_equal(a.beta, b.beta) and np.array_equal(a.side, b.side)
    assert np.allclose(a.score, b.score, rtol=1e-12) and np.allclose(a.score_slerp, b.score_slerp, rtol=1e-12)
    x = np.arange(clip.frames)
    q = fit.sample_rotations("geodesic", kf, clip.rotations[kf], x, a.beta, a.gamma, a.side)
    s1 = fit.bone_objectives(clip, kf, q, q)[0]
    monkeypatch.setattr(fit, "VALIDATION_CHUNK", 4096)
    s2 = fit.bone_objectives(clip, kf, q, q)[0]
    assert np.allclose(s1, s2, rtol=1e-12)


def test_search_on_the_keys_it_needs_is_the_same(monkeypatch):
    """The coarse / refinement stages give the piecewise sampler only the keys around
    the search frames (memory); a sampler given every key finds exactly the same."""
    clip = _chain_clip(F=81)
    kf = np.arange(0, 81, 4)
    a = fit.fit_clip(clip, kf)
    full = fit._geodesic_segments
    monkeypatch.setitem(fit.SEGMENT_SAMPLERS, "geodesic", lambda *args: full(*args))
    b = fit.fit_clip(clip, kf)
    for k in ("beta", "gamma", "side", "score", "score_slerp"):
        assert np.array_equal(getattr(a, k), getattr(b, k)), k


def test_keep_samples_are_the_decoders_rotations():
    clip = _chain_clip(F=41)
    kf = np.arange(0, 41, 4)
    r = fit.fit_metrics(clip, kf, clip.rotations[kf], keep_samples=True)
    s = r.info["samples"]
    inb = np.setdiff1d(np.arange(41), kf)
    assert np.array_equal(s["frames"], inb)
    q = fit.sample_rotations("geodesic", kf, clip.rotations[kf], inb.astype(float), r.beta, r.gamma, r.side)
    assert np.array_equal(s["final"], q)
    one = np.ones(clip.joints)
    q1 = fit.sample_rotations("geodesic", kf, clip.rotations[kf], inb.astype(float), one, one,
                              np.zeros(clip.joints, dtype=np.int8))
    assert np.array_equal(s["slerp"], q1)
    assert "samples" not in fit.fit_metrics(clip, kf, clip.rotations[kf]).info


def test_constant_tracks_tolerance():
    v = np.zeros((5, 4, 3))
    v[:] = [0.5, -0.2, 1.0]
    v[2, 1, 0] += 1e-7          # relative 1e-7 of |v| = 1: constant at rel_tol 7.6e-6
    v[3, 2, 1] += 1e-4          # too much
    v[:, 3] = 0.0
    v[1, 3, 2] = 1e-9           # magnitude ~0: only constant relative to a given size
    assert list(fit.constant_tracks(v)) == [True, False, False, False]
    assert list(fit.constant_tracks(v, 7.6e-6)) == [True, True, False, False]
    assert list(fit.constant_tracks(v, 7.6e-6, size=1.0)) == [True, True, False, True]
    assert list(fit.constant_tracks(v, 1e-10, size=1.0)) == [True, False, False, False]
