"""The compiled closed-loop velocity codes of version-3 rotation tracks
(``core.top.closed_loop_codes``, ``_ckernel.top_close``) against the NumPy reference
``encoder.v3write.closed_loop_np``: the same arithmetic, so the same codes, on real
motion and on every kind of symmetric-top metric and side."""

from __future__ import annotations

import os

import numpy as np
import pytest

from geoanim.core import quaternion as qm
from geoanim.core import top
from geoanim.core.top import closed_loop_codes, top_exp
from geoanim.encoder.v3write import closed_loop_np

pytestmark = pytest.mark.skipif(
    (top._CK is None or not hasattr(top._CK, "top_close")) and os.environ.get("GEOANIM_REQUIRE_CKERNEL") != "1",
    reason="the compiled kernel is not built (python setup.py build_ext --inplace)")


def _tracks(rng, T, K, spread):
    """T tracks of K keys: a random walk on SO(3) (steps of about ``spread`` rad), random signs."""
    q = np.empty((T, K, 4))
    q[:, 0] = qm.normalize(rng.normal(size=(T, 4)))
    for k in range(1, K):
        step = qm.from_rotvec(rng.normal(size=(T, 3)) * spread)
        q[:, k] = qm.mul(q[:, k - 1], step)
    return q * rng.choice([-1.0, 1.0], size=(T, K, 1))


METRICS = [(1.0, 1.0), (1.7, 1.7), (1.0, 2.5), (0.6, 1.0), (3.0, 1.0), (1.0, 0.4)]


@pytest.mark.parametrize("spread", [1e-4, 0.05, 0.6, 2.0])
def test_codes_equal_numpy_reference(spread):
    rng = np.random.default_rng(int(spread * 1000) + 7)
    T, K = 24, 40
    tgt = _tracks(rng, T, K, spread)
    n = rng.integers(0, K, size=T)
    n[0], n[1] = K - 1, 0
    bg = np.array([METRICS[i % len(METRICS)] for i in range(T)])
    side = np.arange(T) % 2
    vstep = np.float32(spread * 10.0 ** rng.uniform(-4, -0.5, size=T)).astype(np.float64)
    q0 = qm.normalize(tgt[:, 0] + rng.normal(size=(T, 4)) * 1e-4)
    got = closed_loop_codes(q0, tgt, n, bg[:, 0], bg[:, 1], side, vstep)
    assert got is not None, "GEOANIM_REQUIRE_CKERNEL=1 but the kernel has no top_close"
    codes, fail = got
    assert not fail.any()
    ref = closed_loop_np(q0, tgt, n, bg[:, 0], bg[:, 1], side, vstep)
    assert codes.shape == ref.shape == (T, K - 1, 3)
    np.testing.assert_array_equal(codes, ref)
    assert np.all(codes[1] == 0) and np.any(codes[0] != 0)
    for t in range(T):
        assert np.all(codes[t, n[t]:] == 0)


def test_codes_decode_within_the_step():
    """The codes rebuild the targets closed loop: each decoded key lies within the
    quantization error of its source key (the error does not accumulate along the track)."""
    rng = np.random.default_rng(3)
    T, K = 6, 200
    tgt = _tracks(rng, T, K, 0.2)
    n = np.full(T, K - 1)
    beta, gamma, side = np.full(T, 1.0), np.array([1.0, 2.0, 1.0, 0.5, 1.0, 1.0]), np.arange(T) % 2
    vstep = np.full(T, float(np.float32(1e-3)))
    codes, fail = closed_loop_codes(tgt[:, 0], tgt, n, beta, gamma, side, vstep)
    assert not fail.any()
    q = tgt[:, 0].copy()
    worst = 0.0
    for k in range(K - 1):
        e = top_exp(q, vstep[:, None] * codes[:, k], beta, gamma, side)
        q = e / np.linalg.norm(e, axis=-1, keepdims=True)
        worst = max(worst, float(np.max(qm.angle(q, tgt[:, k + 1]))))
    assert worst < 5e-3


def test_bad_segment_counts_are_refused():
    tgt = np.zeros((2, 3, 4))
    tgt[..., 0] = 1.0
    with pytest.raises(ValueError, match="N out of range"):
        closed_loop_codes(tgt[:, 0], tgt, np.array([3, 0]), np.ones(2), np.ones(2), np.zeros(2), np.ones(2))
