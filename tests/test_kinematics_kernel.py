"""The compiled forward kinematics and shell points (``_ckernel.forward`` /
``_ckernel.shell_points``) against kinematics.py's NumPy reference: the same
arithmetic, so equal to the last bit, on batched, odd-shaped and forest inputs."""

from __future__ import annotations

import os

import numpy as np
import pytest

from geoanim.core import kinematics as kin
from geoanim.core import quaternion as qm

pytestmark = pytest.mark.skipif(
    kin._load_ckernel() is None and os.environ.get("GEOANIM_REQUIRE_CKERNEL") != "1",
    reason="the compiled kernel is not built (python setup.py build_ext --inplace)")


def _pose(rng, lead, parents):
    J = len(parents)
    q = rng.normal(size=lead + (J, 4))
    q /= np.linalg.norm(q, axis=-1, keepdims=True)
    t = rng.normal(size=lead + (J, 3)) * 3.0
    return q, t


PARENTS = [np.array([-1, 0, 1, 2, 1, 4, 0, 6]), np.array([-1, 0, -1, 2, 3, 0]), np.array([-1])]


@pytest.mark.parametrize("parents", PARENTS)
@pytest.mark.parametrize("lead", [(1,), (17,), (3, 5), ()])
def test_forward_c_equals_numpy_bit_for_bit(parents, lead):
    assert kin._CK is not None, "GEOANIM_REQUIRE_CKERNEL=1 but the kernel is not built"
    rng = np.random.default_rng(len(parents) * 10 + len(lead))
    q, t = _pose(rng, lead, parents)
    pc, rc, lc = kin.forward(parents, q, t)
    pn, rn, ln = kin.forward(parents, q, t, use_c=False)
    assert lc is None and ln is None
    assert pc.shape == pn.shape and rc.shape == rn.shape
    assert np.array_equal(pc, pn) and np.array_equal(rc, rn)
    # the C pass really ran: a non-contiguous view gives the same again
    pv, rv, _ = kin.forward(parents, np.asfortranarray(q), t)
    assert np.array_equal(pv, pn) and np.array_equal(rv, rn)


@pytest.mark.parametrize("shell", [0.7, "per joint"])
@pytest.mark.parametrize("lead", [(1,), (9,), (2, 4)])
def test_shell_points_c_equals_numpy_bit_for_bit(shell, lead):
    parents = PARENTS[0]
    rng = np.random.default_rng(7)
    q, t = _pose(rng, lead, parents)
    pos, wrot, _ = kin.forward(parents, q, t, use_c=False)
    d = rng.uniform(0.5, 3.0, len(parents)) if shell == "per joint" else shell
    c = kin.points(pos, wrot, None, d, 4)
    n = kin.points(pos, wrot, None, d, 4, use_c=False)
    assert c.shape == lead + (len(parents), 4, 3)
    assert np.array_equal(c, n)
    # the points are where they should be: origin, then shell along the world axes
    m = qm.to_matrix(wrot)
    dd = np.broadcast_to(np.asarray(d, dtype=float), (len(parents),))
    for k in range(3):
        assert np.allclose(c[..., k + 1, :] - c[..., 0, :], dd[:, None] * m[..., :, k], atol=1e-12)


def test_forward_refuses_children_before_parents():
    q, t = _pose(np.random.default_rng(0), (2,), [0, 1])
    with pytest.raises(ValueError, match="parents must come first"):
        kin._CK.forward(np.array([1, -1], dtype=np.int64), q, t, np.empty((2, 2, 4)), np.empty((2, 2, 3)))


def _clip(rng, F, parents):
    from geoanim.clip import Clip, Skeleton
    J = len(parents)
    off = rng.normal(size=(J, 3))
    sk = Skeleton(names=[f"j{i}" for i in range(J)], parents=np.asarray(parents), offsets=off)
    t = np.arange(F)[:, None, None] / 30.0
    rv = np.sin(t * rng.uniform(0.5, 3.0, size=(1, J, 3)) + rng.uniform(0, 6, size=(1, J, 3))) * 0.7
    rv[:, 2] = 0.0                                             # a constant (unkeyed) joint
    tra = np.repeat(off[None], F, axis=0) + 0.05 * np.sin(t * rng.uniform(1, 2, size=(1, J, 3)))
    return Clip(sk, 30.0, qm.from_rotvec(rv), tra, None)


@pytest.mark.parametrize("metric", ["vv", "pos"])
@pytest.mark.parametrize("parents", PARENTS[:2])
def test_segment_errors_c_equals_numpy_bit_for_bit(metric, parents):
    """key_problem.Problem.segment_errors by the compiled kernel (seg_errors) and by NumPy."""
    from geoanim.encoder.key_problem import Problem, metric_arrays
    assert kin.has_segment_kernel(), "GEOANIM_REQUIRE_CKERNEL=1 but the kernel has no seg_errors"
    rng = np.random.default_rng(len(parents) + len(metric))
    clip = _clip(rng, 200, parents)
    prob = Problem(clip, metric, 0.3, 16)
    b, g, s = metric_arrays(clip.joints)
    a = rng.integers(0, 190, 500)
    e = np.minimum(a + rng.integers(1, 30, 500), 199)
    e[:3] = a[:3] + 1                                          # segments without frames inside
    assert prob._compiled(b, g)
    ec, wc = prob.segment_errors(a, e, b, g, s)
    n_c = prob.evaluations
    prob.use_c = False
    en, wn = prob.segment_errors(a, e, b, g, s)
    np.testing.assert_array_equal(ec, en)
    np.testing.assert_array_equal(wc, wn)
    assert prob.evaluations == 2 * n_c and np.all(wc[:3] == -1) and np.all(ec[:3] == 0.0)
    inner = e - a > 1
    assert inner.sum() > 400 and np.all(ec[inner] > 0) and np.all((wc[inner] > a[inner]) & (wc[inner] < e[inner]))
    assert np.all(wc[~inner] == -1)
    g2 = g.copy()
    g2[prob.keyed[0]] = 2.0                                    # a fitted metric: the NumPy path
    prob.use_c = True
    assert not prob._compiled(b, g2)


@pytest.mark.parametrize("k", [1, 4])
@pytest.mark.parametrize("root", [False, True])
@pytest.mark.parametrize("nkeys", [0, 2, 9])
def test_subtree_errors_c_equals_numpy_bit_for_bit(k, root, nkeys):
    """kinematics.subtree_point_errors against the NumPy composition it replaces in
    per_bone._subtree_removal: the sub-skeleton's rotations and linearly keyed translations,
    joint_point_errors against the source's points."""
    rng = np.random.default_rng(k * 7 + root + nkeys)
    par = np.array([-1, 0, 1, 2, 1, 4, 0, 6])
    J, F = len(par), 60
    rot, tra = _pose(rng, (F,), par)
    src_pos, src_wrot, _ = kin.forward(par, *_pose(rng, (F,), par))
    sub = np.array([1, 2, 3, 4, 5]) if not root else np.arange(J)
    where = {int(x): i + 1 for i, x in enumerate(sub)}
    spar = np.array([-1] + [where.get(int(par[x]), 0) for x in sub], dtype=np.int64)
    if root:
        spar[1] = -1
    wp, wr = (None, None) if root else (rng.normal(size=(F, 3)), qm.normalize(rng.normal(size=(F, 4))))
    held = rng.random(J) < 0.3
    keys = np.sort(rng.choice(F, nkeys, replace=False)) if nkeys else np.zeros(0, np.int64)
    if nkeys == 2:
        keys = np.array([0, F - 1])
    frames = rng.integers(0, F, 40)
    rj = qm.normalize(rng.normal(size=(40, 4)))
    got = kin.subtree_point_errors(sub, spar, wp, wr, rot, rj, frames, tra, held, keys, src_pos, src_wrot, 0.7, k)
    assert got is not None, "GEOANIM_REQUIRE_CKERNEL=1 but the kernel has no sub_errors"
    # the NumPy composition
    hv = np.where(held[None, :, None], tra[0][None], tra)
    if len(keys) >= 2:
        i = np.clip(np.searchsorted(keys, frames, side="right") - 1, 0, len(keys) - 2)
        w = ((frames - keys[i]) / (keys[i + 1] - keys[i]))[:, None, None]
        a, c = hv[keys[i][:, None], sub], hv[keys[i + 1][:, None], sub]
        ts_sub = a + w * (c - a)
    else:
        ts_sub = hv[frames[:, None], sub]
    n = len(frames)
    rs = np.empty((n, len(sub) + 1, 4))
    ts = np.empty((n, len(sub) + 1, 3))
    if root:
        rs[:, 0], ts[:, 0] = (1.0, 0.0, 0.0, 0.0), 0.0
    else:
        rs[:, 0], ts[:, 0] = wr[frames], wp[frames]
    rs[:, 1:], ts[:, 1:] = rot[frames[:, None], sub], ts_sub
    rs[:, 1] = rj
    ref = np.zeros((n, len(sub) + 1, k, 3))
    ix = (frames[:, None], sub)
    ref[:, 1:] = kin.points(src_pos[ix], src_wrot[ix], None, 0.7, 4)[..., :k, :] if k == 4 else src_pos[ix][..., None, :]
    want = kin.joint_point_errors(spar, rs, ts, None, ref, 0.7, use_c=False)[:, 1:]
    np.testing.assert_array_equal(got, want)
    assert np.all(got > 0)


@pytest.mark.parametrize("held_root", [False, True])
def test_per_bone_removal_c_equals_numpy(held_root):
    """per_bone.per_bone_removal with the compiled segment and subtree passes and without:
    the same key sets (bit-for-bit errors make the same decisions)."""
    from geoanim.encoder.key_problem import Problem, select_keys
    from geoanim.encoder.per_bone import per_bone_removal
    rng = np.random.default_rng(5 + held_root)
    clip = _clip(rng, 240, PARENTS[0])
    if held_root:
        clip.translations[:, 0] = clip.translations[0, 0]
    prob = Problem(clip, "vv", 0.3, 16)
    assert prob.src.kept and kin.has_subtree_kernel()
    target = 0.01
    keys, _ = select_keys(prob, target)
    counts_c, own_c = per_bone_removal(prob, keys, target)
    prob.use_c = False
    keys_n, _ = select_keys(prob, target)
    counts_n, own_n = per_bone_removal(prob, keys, target)
    np.testing.assert_array_equal(keys, keys_n)
    np.testing.assert_array_equal(counts_c, counts_n)
    assert own_c.keys() == own_n.keys()
    for j in own_c:
        np.testing.assert_array_equal(own_c[j], own_n[j])
    assert 2 < len(keys) < clip.frames and counts_c.sum() < len(keys) * clip.joints


def test_bone_track_is_slerp_of_its_keys():
    """per_bone.bone_track (SLERP, the logarithm once per segment) equals quaternion.slerp of
    the quantized keys frame by frame, bit for bit, and the key values at key frames."""
    from geoanim.encoder.key_problem import Problem
    from geoanim.encoder.per_bone import bone_track
    rng = np.random.default_rng(11)
    clip = _clip(rng, 120, PARENTS[0])
    prob = Problem(clip, "vv", 0.3, 16)
    keys = np.array([0, 7, 8, 30, 61, 90, 119])
    frames = np.arange(120)
    for t in range(len(prob.keyed)):
        got = bone_track(prob, t, keys, 1.0, 1.0, 0, frames)
        i = np.clip(np.searchsorted(keys, frames, side="right") - 1, 0, len(keys) - 2)
        p0, p1 = prob.qk[keys[i], t], prob.qk[keys[i + 1], t]
        p1 = np.where((np.sum(p0 * p1, axis=-1) < 0)[:, None], -p1, p1)
        want = qm.slerp(p0, p1, (frames - keys[i]) / (keys[i + 1] - keys[i]))
        at = frames == keys[i]                        # the last key frame is slerp at u = 1
        want[at] = prob.qk[frames[at], t]
        np.testing.assert_array_equal(got, want)


def test_segment_errors_with_a_limit_answer_the_same_question():
    """key_problem.Problem.segment_errors(limit=L) (the compiled pass stops a segment at its
    first frame over L): err <= L exactly where the whole segment's error is; there the
    value is the whole segment's, elsewhere a frame's error over L."""
    from geoanim.encoder.key_problem import Problem, metric_arrays
    rng = np.random.default_rng(21)
    clip = _clip(rng, 300, PARENTS[0])
    prob = Problem(clip, "vv", 0.3, 16)
    b, g, s = metric_arrays(clip.joints)
    a = rng.integers(0, 280, 400)
    e = np.minimum(a + rng.integers(2, 60, 400), 299)
    full, _ = prob.segment_errors(a, e, b, g, s)
    for L in np.quantile(full, [0.1, 0.5, 0.9]):
        got, worst = prob.segment_errors(a, e, b, g, s, limit=L)
        np.testing.assert_array_equal(got <= L, full <= L)
        np.testing.assert_array_equal(got[full <= L], full[full <= L])
        over = full > L
        assert np.all(got[over] > L) and np.all(got[over] <= full[over])
        assert np.all((worst[over] > a[over]) & (worst[over] < e[over]))


@pytest.mark.parametrize("table", [True, False])
def test_slerp_logs_equal_the_per_pass_logarithms(monkeypatch, table):
    """per_bone.SlerpLogs: the first key and SLERP logarithm of merged segments, from its table
    (segments up to LOG_GAP common keys wide) or computed when asked, equal prob.qk and
    quaternion.shortest_log of the segments asked, bit for bit; the removal's key sets are the
    same with the table and without."""
    from geoanim.core import quaternion as qm
    from geoanim.encoder import per_bone
    from geoanim.encoder.key_problem import Problem, select_keys
    if not table:
        monkeypatch.setattr(per_bone, "LOG_TABLE", 0)
    rng = np.random.default_rng(17)
    clip = _clip(rng, 240, PARENTS[0])
    prob = Problem(clip, "vv", 0.3, 16)
    keys, _ = select_keys(prob, 0.004)
    logs = per_bone.SlerpLogs(prob, keys)
    assert (logs.row is not None) == table and len(keys) > 12
    for trial in range(40):
        i = np.sort(rng.choice(len(keys), size=rng.integers(2, 8), replace=False))
        wide = rng.random() < 0.3
        ia = i[:-1:2] if len(i) > 2 else i[:1]
        ic = np.minimum(ia + (rng.integers(2, 3 * per_bone.LOG_GAP if wide else per_bone.LOG_GAP + 1, len(ia))),
                        len(keys) - 1)
        keep = ic > ia + 1
        if not keep.any():
            continue
        a, c = keys[ia[keep]], keys[ic[keep]]
        t = int(rng.integers(len(prob.keyed)))
        pa, lv = logs.get(t, a, c)
        want = qm.shortest_log(prob.qk[a, t], prob.qk[c, t])
        assert np.array_equal(pa.view(np.uint64), prob.qk[a, t].view(np.uint64))
        assert np.array_equal(lv.view(np.uint64), want.view(np.uint64))
    counts, own = per_bone.per_bone_removal(prob, keys, 0.004)
    monkeypatch.setattr(per_bone, "LOG_TABLE", 0 if table else 1 << 17)
    counts2, own2 = per_bone.per_bone_removal(prob, keys, 0.004)
    np.testing.assert_array_equal(counts, counts2)
    for j in own:
        np.testing.assert_array_equal(own[j], own2[j])
