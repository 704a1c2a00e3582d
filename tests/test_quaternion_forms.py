"""``quaternion.to_rotvec`` and ``quaternion.shortest_log`` computed component by component:
bit for bit the array forms they replace (the references below), on every branch (small
angles, ``w`` negative, zero or ``-0``, the hemisphere flip, any leading shape)."""

import numpy as np

from geoanim.core import quaternion as qm


def to_rotvec_ref(q):
    q = np.asarray(q, dtype=np.float64)
    w, u = q[..., :1], q[..., 1:]
    sign = np.where(w < 0, -1.0, 1.0)
    w, u = w * sign, u * sign
    n = np.linalg.norm(u, axis=-1, keepdims=True)
    th = 2.0 * np.arctan2(n, w)
    small = n < 1e-8
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        ws = np.where(small, w, 1.0)
        f = np.where(small, 2.0 / ws * (1.0 - n * n / (3.0 * ws * ws)), th / np.where(small, 1.0, n))
    return f * u


def shortest_log_ref(p, q):
    q = np.where((np.sum(p * q, axis=-1) < 0)[..., None], -q, q)
    return to_rotvec_ref(qm.mul(qm.conj(p), q))


def same_bits(a, b):
    return a.shape == b.shape and np.array_equal(a.view(np.uint64), b.view(np.uint64))


def test_rotvec_and_shortest_log_equal_the_array_forms_bit_for_bit():
    rng = np.random.default_rng(3)
    for trial in range(600):
        shape = [(1,), (2,), (5,), (17,), (100,), (4, 3)][trial % 6]
        q = qm.from_rotvec(rng.normal(size=shape + (3,)) * rng.choice([1e-12, 1e-9, 1e-7, 1e-3, 0.1, 1.0, 3.0]))
        q *= rng.choice([-1.0, 1.0], size=shape + (1,))
        if trial % 11 == 0:
            q[..., 0] = rng.choice([0.0, -0.0], size=shape)
        q.reshape(-1, 4)[0] = [1.0, 0.0, 0.0, 0.0]
        assert same_bits(qm.to_rotvec(q), to_rotvec_ref(q)), trial
        p = qm.from_rotvec(rng.normal(size=shape + (3,)) * rng.choice([0.01, 1.0, 3.0]))
        p *= rng.choice([-1.0, 1.0], size=shape + (1,))
        for r in (q, qm.mul(p, q), p, -p):
            assert same_bits(qm.shortest_log(p, r), shortest_log_ref(p, r)), trial
    for q in ([1.0, 0.0, 0.0, 0.0], [-0.0, 0.0, 0.0, 1.0], [0.0, 0.0, 0.0, 0.0]):
        q = np.array(q)
        assert same_bits(qm.to_rotvec(q), to_rotvec_ref(q))
