"""``curves.sampling.sample_own_keys`` (every joint between its own keys in one pass) and
``decode.fill_masked_keys`` built on it: bit for bit the per-joint ``sample_rotations`` calls."""

import importlib
from types import SimpleNamespace

import numpy as np
import pytest

from geoanim.core import quaternion as qm
from geoanim.curves.sampling import sample_own_keys, sample_rotations
from geoanim.decode import fill_masked_keys
from geoanim.errors import GeoanimError


def per_joint(kf, rot, m, beta, gamma, side):
    """The reference: one ``sample_rotations`` call per joint with dropped keys."""
    rot = np.array(rot, dtype=np.float64)
    for j in np.nonzero(~m.all(axis=0))[0]:
        kk = m[:, j]
        rot[~kk, j] = sample_rotations("geodesic", kf[kk], rot[kk, j:j + 1], kf[~kk].astype(np.float64),
                                       beta[j:j + 1], gamma[j:j + 1], side[j:j + 1])[:, 0]
    return rot


def case(rng, trial):
    K, J = int(rng.integers(2, 40)), int(rng.integers(1, 12))
    kf = np.sort(rng.choice(np.arange(5 * K), K, replace=False))
    kf -= kf[0]
    rot = qm.from_rotvec(np.cumsum(rng.normal(size=(K, J, 3)) * rng.choice([0.05, 0.5, 2.0]), axis=0))
    rot *= rng.choice([-1.0, 1.0], size=(K, J, 1))
    if trial % 3 == 0:                                     # keys off unit norm: normalized first
        rot *= 1.0 + 1e-9 * rng.normal(size=(K, J, 1))
    m = rng.random((K, J)) < rng.uniform(0.2, 0.9)
    m[0] = m[-1] = True
    if trial % 4 == 0:
        beta, gamma, side = np.ones(J), np.ones(J), np.zeros(J, np.int8)
    else:
        beta = rng.choice([1.0, 0.3, 2.0, 5.0], J)
        gamma = np.where(rng.random(J) < 0.5, beta, 1.0)
        side = rng.integers(0, 2, J).astype(np.int8)
    return kf, rot, m, beta, gamma, side


def test_sample_own_keys_equals_the_per_joint_calls_bit_for_bit():
    rng = np.random.default_rng(0)
    for trial in range(120):
        kf, rot, m, beta, gamma, side = case(rng, trial)
        want = per_joint(kf, rot, m, beta, gamma, side)
        jd, idd = np.nonzero(~m.T)
        got = sample_own_keys(kf, rot, m, beta, gamma, side)
        assert got.shape == (len(jd), 4)
        assert np.array_equal(got.view(np.uint64), want[idd, jd].view(np.uint64)), trial


def test_sample_own_keys_checks_the_kept_keys():
    rng = np.random.default_rng(1)
    kf, rot, m, beta, gamma, side = case(rng, 1)
    m[:, 0] = True
    m[1:-1, 0] = False
    bad = rot.copy()
    bad[0, 0] = 0.0
    with pytest.raises(GeoanimError, match="zero quaternion"):
        sample_own_keys(kf, bad, m, beta, gamma, side)
    bad[0, 0] = np.nan
    with pytest.raises(GeoanimError, match="not finite"):
        sample_own_keys(kf, bad, m, beta, gamma, side)
    m2 = m.copy()
    m2[0, 0] = False
    with pytest.raises(GeoanimError, match="first or last key"):
        sample_own_keys(kf, rot, m2, beta, gamma, side)
    with pytest.raises(GeoanimError, match="beta"):
        sample_own_keys(kf, rot, m, -beta, gamma, side)
    assert sample_own_keys(kf, rot, np.ones_like(m), beta, gamma, side).shape == (0, 4)


def test_fill_masked_keys_equals_the_per_joint_calls(monkeypatch):
    """Joints grouped (here 7 entries at most per pass), joints missing an end key and joints
    over the group size (the per-joint path) all give the per-joint values."""
    dec = importlib.import_module("geoanim.decode")     # (geoanim.decode is also a function)
    rng = np.random.default_rng(2)
    for trial in range(40):
        kf, rot, m, beta, gamma, side = case(rng, trial)
        J = m.shape[1]
        if trial % 5 == 1 and m.shape[0] > 2:
            m[0, 0] = False                                 # an end key masked: per joint
        c = SimpleNamespace(key_frames=kf, rotations=rot.copy(), rot_const=np.arange(J) % 4 == 3, key_mask=m,
                            beta=beta, gamma=gamma, side=side)
        want = per_joint(kf, rot, m | c.rot_const[None], beta, gamma, side)
        monkeypatch.setattr(dec, "CHUNK_SAMPLES", 7 if trial % 2 else dec.CHUNK_SAMPLES)
        got = fill_masked_keys(c)
        assert np.array_equal(got.view(np.uint64), want.view(np.uint64)), trial
        assert np.array_equal(c.rotations, rot)             # a copy unless in_place
