"""benchmarks/transform_error.py: the batched object-space shell error against an
independent per-joint loop (4x4 matrices from scipy rotations), zero for equal
poses, and analytic values for known displacements."""

import importlib.util
import pathlib
import sys

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

ROOT = pathlib.Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "benchmarks"))
_spec = importlib.util.spec_from_file_location("transform_error", ROOT / "benchmarks" / "transform_error.py")
te = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(te)


def random_pose(rng, F, J, scaled):
    """Random local rotations (w, x, y, z), translations and (optionally) scales."""
    q = rng.normal(size=(F, J, 4))
    q /= np.linalg.norm(q, axis=-1, keepdims=True)
    t = rng.normal(size=(F, J, 3)) * 10.0
    s = rng.uniform(0.5, 1.5, size=(F, J, 3)) if scaled else None
    return q, t, s


def random_parents(rng, J):
    return np.array([-1] + [int(rng.integers(0, j)) for j in range(1, J)])


def loop_error(parents, rs, ts, ss, rd, td, sd, shell):
    """Per frame and joint, by explicit 4x4 world matrices, joint by joint."""
    F, J = rs.shape[:2]
    out = np.zeros((F, J))
    pts = np.array([[0, 0, 0, 1], [shell, 0, 0, 1], [0, shell, 0, 1], [0, 0, shell, 1]], float)

    def local(q, t, s):
        m = np.eye(4)
        r = Rotation.from_quat([q[1], q[2], q[3], q[0]]).as_matrix()
        m[:3, :3] = r @ np.diag(np.ones(3) if s is None else s)
        m[:3, 3] = t
        return m

    for f in range(F):
        ws, wd = [None] * J, [None] * J
        for j in range(J):
            a = local(rs[f, j], ts[f, j], None if ss is None else ss[f, j])
            b = local(rd[f, j], td[f, j], None if sd is None else sd[f, j])
            p = parents[j]
            ws[j] = a if p < 0 else ws[p] @ a
            wd[j] = b if p < 0 else wd[p] @ b
            out[f, j] = max(np.linalg.norm((ws[j] @ x - wd[j] @ x)[:3]) for x in pts)
    return out


@pytest.mark.parametrize("scaled", [False, True])
def test_matches_independent_loop(scaled):
    rng = np.random.default_rng(3 + scaled)
    F, J, shell = 5, 7, 2.5
    parents = random_parents(rng, J)
    rs, ts, ss = random_pose(rng, F, J, scaled)
    rd = rs + rng.normal(size=rs.shape) * 0.05
    rd /= np.linalg.norm(rd, axis=-1, keepdims=True)
    td = ts + rng.normal(size=ts.shape) * 0.1
    sd = None if ss is None else ss * rng.uniform(0.95, 1.05, size=ss.shape)
    got = te.transform_error(parents, rs, ts, ss, rd, td, sd, shell)
    want = loop_error(parents, rs, ts, ss, rd, td, sd, shell)
    assert got.shape == (F, J)
    np.testing.assert_allclose(got, want, rtol=1e-10, atol=1e-10)
    v, f, j = te.worst(got)
    assert v == got.max() and got[f, j] == v


def test_zero_for_identical_poses_and_sign_of_quaternion():
    rng = np.random.default_rng(5)
    parents = random_parents(rng, 6)
    q, t, s = random_pose(rng, 4, 6, True)
    assert np.all(te.transform_error(parents, q, t, s, q, t, s, 3.0) == 0.0)
    np.testing.assert_allclose(te.transform_error(parents, q, t, None, -q, t, None, 3.0), 0.0, atol=1e-12)


def test_root_translation_moves_every_point_by_the_offset():
    rng = np.random.default_rng(9)
    parents = random_parents(rng, 5)
    q, t, _ = random_pose(rng, 3, 5, False)
    d = np.array([0.3, -0.4, 1.2])
    t2 = t.copy()
    t2[:, 0] += d
    np.testing.assert_allclose(te.transform_error(parents, q, t, None, q, t2, None, 3.0),
                               np.linalg.norm(d), rtol=1e-12)


def test_leaf_rotation_about_its_z_axis():
    """Turning a leaf by theta about its own z axis moves its x and y shell points by
    2 D sin(theta / 2) and leaves its origin and z point, and every other joint, in place."""
    parents = np.array([-1, 0, 1])
    F, J, D, theta = 1, 3, 3.0, 0.7
    q = np.tile([1.0, 0, 0, 0], (F, J, 1))
    q[:, 1] = [np.cos(0.2), np.sin(0.2), 0, 0]
    t = np.tile([0.0, 1.0, 0.0], (F, J, 1))
    q2 = q.copy()
    q2[:, 2] = [np.cos(theta / 2), 0, 0, np.sin(theta / 2)]
    pe = te.point_errors(parents, q, t, None, q2, t, None, D)
    np.testing.assert_allclose(pe[0, 2], [0, 2 * D * np.sin(theta / 2), 2 * D * np.sin(theta / 2), 0],
                               atol=1e-12)
    np.testing.assert_allclose(pe[0, :2], 0, atol=1e-12)
    assert te.transform_error(parents, q, t, None, q2, t, None, D)[0, 2] == pytest.approx(
        2 * D * np.sin(theta / 2), rel=1e-12)


def test_per_joint_shell_distance():
    parents = np.array([-1, 0])
    q = np.tile([1.0, 0, 0, 0], (1, 2, 1))
    q2 = q.copy()
    q2[:, 1] = [np.cos(0.5), np.sin(0.5), 0, 0]       # 1 rad about x on joint 1
    t = np.zeros((1, 2, 3))
    e = te.transform_error(parents, q, t, None, q2, t, None, np.array([1.0, 4.0]))
    assert e[0, 1] == pytest.approx(2 * 4.0 * np.sin(0.5), rel=1e-12)
