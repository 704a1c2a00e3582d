"""The transform error (metrics.transform_error) and the bound ``--max-error`` guarantees on it.

The guarantee is checked independently of the encoder's own verification: every container is
decoded with ``geoanim.decode.decode_bytes`` at the source rate and its error recomputed here by
a forward kinematics of 4x4 homogeneous matrices written for this test (not
``core.kinematics.forward``), over every frame and joint.
"""

import json

import numpy as np
import pytest

from conftest import SAMPLES, corpus_dir, corpus_files, run_cli
from geoanim import metrics
from geoanim.core import quaternion as qm
from geoanim.core.kinematics import forward
from geoanim.decode import decode_bytes
from geoanim.encoder import encode as codec
from geoanim.encoder import keyselect as ks
from geoanim.io.formats import read_clip

WINDOW = 60
BVH = corpus_files("bvh", "*.bvh")
RIGGED = [p for p in corpus_files("gltf", "RiggedSimple.glb")]


# ---------------------------------------------------------------------------
# an independent reference of the measure
# ---------------------------------------------------------------------------

def _matrix(q):
    """(..., 3, 3) rotation matrix of unit quaternions (w, x, y, z), written out."""
    w, x, y, z = (q[..., i] for i in range(4))
    return np.stack([
        np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
        np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
        np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1)], -2)


def _world(parents, rot, tra, sca):
    """(F, J, 4, 4) world matrices: parent world times local [R diag(s) | t]."""
    F, J = rot.shape[:2]
    loc = np.zeros((F, J, 4, 4))
    m = _matrix(rot)
    if sca is not None:
        m = m * sca[..., None, :]
    loc[..., :3, :3] = m
    loc[..., :3, 3] = tra
    loc[..., 3, 3] = 1.0
    out = np.empty_like(loc)
    for j, p in enumerate(parents):
        out[:, j] = loc[:, j] if p < 0 else out[:, p] @ loc[:, j]
    return out


def reference_error(parents, src, dec, shell):
    """(F, J): max over the origin and the points shell * e_k of |W_src p - W_dec p|."""
    ws = _world(parents, *src)
    wd = _world(parents, *dec)
    pts = np.array([[0, 0, 0, 1], [shell, 0, 0, 1], [0, shell, 0, 1], [0, 0, shell, 1]], float)
    d = np.einsum("fjab,kb->fjka", ws - wd, pts)[..., :3]
    return np.linalg.norm(d, axis=-1).max(axis=-1)


def reference_worst(clip, dec, shell):
    sca = clip.scales
    dsc = dec.scales if dec.scales is not None or sca is None else np.ones(dec.translations.shape)
    e = reference_error(clip.skeleton.parents, (clip.rotations, clip.translations, sca),
                        (dec.rotations, dec.translations, dsc), shell)
    return float(e.max()), e


def _random_pose(rng, F, J, scaled):
    rot = qm.normalize(rng.normal(size=(F, J, 4)))
    tra = rng.normal(size=(F, J, 3))
    sca = rng.uniform(0.5, 2.0, size=(F, J, 3)) if scaled else None
    return rot, tra, sca


@pytest.mark.parametrize("scaled", [False, True])
def test_transform_error_matches_the_matrix_reference(scaled):
    rng = np.random.default_rng(7)
    parents = np.array([-1, 0, 1, 1, 3, -1, 5])
    a = _random_pose(rng, 5, 7, scaled)
    b = _random_pose(rng, 5, 7, scaled)
    got = metrics.transform_error(parents, *a, *b, 0.3)
    assert got.shape == (5, 7)
    np.testing.assert_allclose(got, reference_error(parents, a, b, 0.3), rtol=1e-12, atol=1e-12)
    # per-joint shell distances
    d = np.linspace(0.1, 1.0, 7)
    got = metrics.transform_error(parents, *a, *b, d)
    for j in range(7):
        np.testing.assert_allclose(got[:, j], reference_error(parents, a, b, d[j])[:, j], rtol=1e-12)


def test_transform_error_covers_the_joint_origin():
    """A joint whose translation errs by dp and whose rotation errs by w with every component
    of dp x w negative: each of its three shell points errs by less than its origin, so the
    three-shell-points-only value (ACL's) is below the measure, which takes the origin."""
    parents = np.array([-1])
    rot = np.array([[[1.0, 0, 0, 0]]])
    tra = np.zeros((1, 1, 3))
    dp = 1e-3 * np.array([1.0, 1.0, -2.0])
    w = 1e-3 * np.array([1.0, -1.0, 0.0])
    assert np.all(np.cross(dp, w) < 0)
    th = np.linalg.norm(w)
    rot2 = np.array([[np.r_[np.cos(th / 2), np.sin(th / 2) * w / th]]])
    e = metrics.transform_error(parents, rot, tra, None, rot2, tra + dp, None, 0.5)
    assert e[0, 0] == pytest.approx(np.linalg.norm(dp), rel=1e-12)
    a = metrics.shell_points(*forward(parents, rot, tra)[:2], None, 0.5)
    b = metrics.shell_points(*forward(parents, rot2, tra + dp)[:2], None, 0.5)
    shell_only = np.linalg.norm(a - b, axis=-1)[..., 1:].max()
    assert shell_only < 0.999 * e[0, 0]


def test_clip_transform_error_worst_and_mean():
    clip = read_clip(str(SAMPLES / "walk.bvh"))
    other = clip.window(0, clip.frames)
    rng = np.random.default_rng(3)
    other.rotations = qm.normalize(other.rotations + 1e-3 * rng.normal(size=other.rotations.shape))
    s = metrics.clip_transform_error(clip, other, 2.0)
    worst, e = reference_worst(clip, other, 2.0)
    assert s["error_max"] == pytest.approx(worst, rel=1e-12)
    assert e[s["error_frame"], s["error_joint"]] == pytest.approx(worst, rel=1e-12)
    assert s["error_mean"] == pytest.approx(e.mean(), rel=1e-9)
    assert s["shell"] == 2.0
    # the encoder's per-joint path (vv) is the same arithmetic
    src = metrics.Source(clip, 2.0)
    j = metrics.joint_error_summary(src, other, "vv")
    assert j["error_max"] == pytest.approx(worst, rel=1e-12)
    assert (j["error_frame"], j["error_joint"]) == (s["error_frame"], s["error_joint"])


# ---------------------------------------------------------------------------
# the guarantee on the corpus
# ---------------------------------------------------------------------------

def _windows(clip, n=WINDOW):
    """A window around the middle and, when the source has frame-to-frame jumps over 90
    degrees on some joint (glitches), one around the first of them."""
    if clip.frames <= n:
        return [("all", clip)]
    a = (clip.frames - n) // 2
    out = [("middle", clip.window(a, a + n))]
    jump = np.degrees(qm.angle(clip.rotations[1:], clip.rotations[:-1])).max(axis=1)
    g = np.nonzero(jump > 90.0)[0]
    if len(g):
        s = int(np.clip(g[0] - n // 2, 0, clip.frames - n))
        out.append(("glitch", clip.window(s, s + n)))
    return out


def _check(clip, pct):
    h = clip.skeleton.height()
    E = pct / 100.0 * h
    data, rep = codec.encode_clip(clip, max_error=f"{pct}%")
    dec = decode_bytes(data, "<test>", fps=clip.fps)
    assert dec.frames == clip.frames and dec.joints == clip.joints
    shell = 0.02 * h
    worst, _ = reference_worst(clip, dec, shell)
    assert worst <= E * (1 + 1e-9), (pct, worst, E)
    assert rep["max_error"] == pytest.approx(E)
    assert rep["error_max"] == pytest.approx(worst, rel=1e-9, abs=1e-12 * h)
    assert rep["error_max"] <= rep["max_error"] and rep["error_mean"] <= rep["error_max"]
    assert rep["shell"] == pytest.approx(shell)
    assert rep["error_joint"] in clip.skeleton.names and 0 <= rep["error_frame"] < clip.frames
    return rep


@pytest.mark.parametrize("path", BVH + RIGGED, ids=lambda p: p.name)
def test_bound_holds_on_every_corpus_clip(path):
    """Decoded and measured independently: worst transform error <= E at 1 % and 0.1 % of the
    skeleton height, on a window of every corpus BVH clip (and one around its first
    glitch, if any) and on the linearly sampled RiggedSimple glTF."""
    corpus_dir()
    clip = read_clip(str(path))
    for name, w in _windows(clip):
        for pct in (1.0, 0.1):
            _check(w, pct)


def test_glitch_window_of_01_01_is_bounded():
    """CMU 01_01 has frame-to-frame jumps over 90 degrees (thumb, finger, hips): the bound
    holds across them too (the window is chosen around one)."""
    d = corpus_dir()
    clip = read_clip(str(d / "bvh" / "cmu-cgspeed" / "01_01.bvh"))
    ws = dict(_windows(clip))
    assert "glitch" in ws
    rep = _check(ws["glitch"], 0.1)
    assert rep["keyframes"] >= 2


def test_step_encode_reports_the_worst_error(tmp_path):
    clip = read_clip(str(SAMPLES / "walk.bvh"))
    clip = clip.window(0, 60)
    data, rep = codec.encode_clip(clip, step=8)
    dec = decode_bytes(data, "<test>", fps=clip.fps)
    worst, _ = reference_worst(clip, dec, 0.02 * clip.skeleton.height())
    assert rep["max_error"] is None
    assert rep["error_max"] == pytest.approx(worst, rel=1e-9)
    assert rep["default_bound"] == pytest.approx(codec.DEFAULT_MAX_ERROR_REL * clip.skeleton.height())


def test_cli_json_fields_and_summary(tmp_path):
    src = SAMPLES / "walk.bvh"
    out = tmp_path / "w.geoanim"
    p = run_cli("encode", src, "-o", out, "--max-error", "0.5%", "--shell", "3%", "--json")
    assert p.returncode == 0, p.stderr
    rec = json.loads(p.stdout.decode())
    clip = read_clip(str(src))
    h = clip.skeleton.height()
    assert rec["max_error"] == pytest.approx(0.005 * h) and rec["shell"] == pytest.approx(0.03 * h)
    worst, _ = reference_worst(clip, decode_bytes(out.read_bytes(), "<t>", fps=clip.fps), 0.03 * h)
    assert rec["error_max"] == pytest.approx(worst, rel=1e-9) and worst <= rec["max_error"]
    line = p.stderr.decode()
    assert f"worst vv error {rec['error_max']:.4g} (frame {rec['error_frame']}, {rec['error_joint']})" in line
    assert f"mean {rec['error_mean']:.4g}" in line


def test_cli_step_warns_above_the_default_bound(tmp_path):
    out = tmp_path / "w.geoanim"
    p = run_cli("encode", SAMPLES / "walk.bvh", "-o", out, "--step", "16", "--json")
    assert p.returncode == 0, p.stderr
    rec = json.loads(p.stdout.decode())
    assert rec["error_max"] > rec["default_bound"]
    assert b"warning" in p.stderr and b"exceeds the default bound" in p.stderr


def test_parse_units_and_percent():
    assert ks.parse_max_error("0.1%", "vv", 180.0) == pytest.approx(0.18)
    assert ks.parse_max_error("0.25", "vv", 180.0) == 0.25
    assert ks.parse_shell("3", 180.0) == 3.0
    assert ks.parse_shell("2%", 180.0) == pytest.approx(3.6)


def test_compiled_joint_errors_equal_numpy():
    """The C pass of kinematics.joint_point_errors against its NumPy reference (vv and pos)."""
    from geoanim.core import kinematics as kin
    if kin._CK is None:
        pytest.skip("geoanim.core._ckernel not built (python setup.py build_ext --inplace)")
    rng = np.random.default_rng(11)
    parents = np.array([-1, 0, 1, 2, 1, 4, -1, 6])
    rot, tra, _ = _random_pose(rng, 9, 8, False)
    rot2, tra2, _ = _random_pose(rng, 9, 8, False)
    pos, wrot, _ = forward(parents, rot2, tra2)
    for k in (1, 4):
        ref = kin.points(pos, wrot, None, 0.7, k)
        c = kin.joint_point_errors(parents, rot, tra, None, ref, 0.7)
        n = kin.joint_point_errors(parents, rot, tra, None, ref, 0.7, use_c=False)
        np.testing.assert_allclose(c, n, rtol=1e-13, atol=1e-13)
        assert c.shape == (9, 8)
    # batched over two leading axes
    ref = kin.points(pos, wrot, None, 0.7, 4).reshape(3, 3, 8, 4, 3)
    c = kin.joint_point_errors(parents, rot.reshape(3, 3, 8, 4), tra.reshape(3, 3, 8, 3), None, ref, 0.7)
    n = kin.joint_point_errors(parents, rot.reshape(3, 3, 8, 4), tra.reshape(3, 3, 8, 3), None, ref, 0.7,
                               use_c=False)
    np.testing.assert_allclose(c, n, rtol=1e-13, atol=1e-13)


@pytest.mark.parametrize("metric", ["vv", "pos"])
def test_subtree_removal_equals_the_full_evaluation(metric):
    """The per-bone removal evaluating only the tried bone's subtree takes the same keys as
    the evaluation of every joint."""
    from geoanim.encoder.key_problem import Problem, select_keys
    clip = read_clip(str(SAMPLES / "walk.bvh")).window(0, 90)
    h = clip.skeleton.height()
    prob = Problem(clip, metric, 0.02 * h, 16)
    target = prob.target(0.003 * h)
    keys, _ = select_keys(prob, target)
    assert len(keys) > 4
    c1, o1 = ks.per_bone_removal(prob, keys, target)
    c2, o2 = ks.per_bone_removal(prob, keys, target, subtree=False)
    assert np.array_equal(c1, c2)
    assert all(np.array_equal(o1[j], o2[j]) for j in o1)
    assert c1.sum() < len(keys) * clip.joints         # some bone dropped keys


def test_reach_equals_the_sequential_reach():
    """The block-batched farthest reach takes the same keys as the plain sequential one
    (one batch of candidate ends per key, window doubled while every candidate is within)."""
    from geoanim.encoder import key_problem as kp

    def sequential(prob, target, b, g, s):
        F, keys, a, cap = prob.F, [0], 0, 8
        while a < F - 1:
            while True:
                hi = min(F - 1, a + cap)
                ends = np.arange(a + 1, hi + 1)
                err, _ = prob.segment_errors(np.full(len(ends), a), ends, b, g, s)
                ok = err <= target
                if ok.all() and hi < F - 1:
                    cap *= 2
                    continue
                break
            nxt = int(ends[ok].max()) if ok.any() else a + 1
            keys.append(nxt)
            cap, a = max(8, 2 * (nxt - a)), nxt
        return np.asarray(keys)
    clip = read_clip(str(SAMPLES / "walk.bvh"))
    h = clip.skeleton.height()
    for pct in (1.0, 0.05):
        prob = kp.Problem(clip, "vv", 0.02 * h, 16)
        t = prob.target(pct / 100 * h)
        m = kp.metric_arrays(clip.joints)
        assert np.array_equal(kp.reach(prob, t, *m), sequential(prob, t, *m))
