"""The version-3 writer's measurement of candidate files (``BoundedWriter.errors``): with a
limit it measures the last worst frames first and stops early only on a true failure, so the
pass / fail answer equals the whole measurement's; the worst frames it keeps are the argmax."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from geoanim.clip import Clip, Skeleton
from geoanim.core import quaternion as qm
from geoanim.core.top import closed_loop_codes
from geoanim.encoder.v3write import MAX_CODE, BoundedWriter, closed_loop_np, shares
from geoanim.errors import GeoanimError
from geoanim.format import v3
from geoanim.io.formats import read_clip
from geoanim.sampler import Animation

from conftest import SAMPLES


def _writer():
    F, J = 240, 4
    sk = Skeleton(names=[f"j{i}" for i in range(J)], parents=np.array([-1, 0, 1, 2]),
                  offsets=np.array([[0.0, 1.0, 0.0]] + [[0.0, 0.5, 0.0]] * (J - 1)))
    t = np.arange(F) / 30.0
    rv = np.stack([np.sin(1.3 * t + j)[:, None] * np.array([0.4, 0.2, 0.1 * j]) for j in range(J)], axis=1)
    rv[150:] *= 1.5                                             # the worst frames lie late
    tra = np.repeat(sk.offsets[None], F, axis=0)
    clip = Clip(sk, 30.0, qm.from_rotvec(rv), tra, None)
    keys = np.arange(0, F, 8)
    keys[-1] = F - 1
    w = BoundedWriter(clip, {j: keys for j in range(J)}, keys, np.ones(J), np.ones(J), np.zeros(J, np.int8),
                      0.05, 0.2, np.zeros(J, bool), np.ones(J, bool), None)
    return clip, w


def test_early_answer_equals_the_whole_measurement():
    clip, w = _writer()
    J = clip.joints
    base = shares(clip.skeleton.parents, np.full(J, 0.05), np.ones(J, bool), np.zeros(J, bool), np.zeros(J, bool))
    files = [v3.pack(w.tracks(*(x * f for x in base))) for f in (0.01, 1.0, 4.0, 30.0)]
    files = [v3.unpack(d) for d in files]
    whole = [w.errors(d) for d in files]                         # no limit: every frame
    assert whole[0].max() < whole[-1].max()
    w.errors(files[0])
    hot = w.hot.copy()
    assert len(hot) >= 1 and np.all(hot >= 0) and np.all(hot < clip.frames)
    for d, e in zip(files, whole):
        for limit in (0.5 * e.max(), e.max(), 2.0 * e.max()):
            w.hot = hot.copy()
            got = w.errors(d, limit)
            assert (got.max() <= limit) == (e.max() <= limit)
            if e.max() <= limit:
                np.testing.assert_array_equal(got, e)          # a pass is the whole measurement


def test_hot_frames_are_each_joints_worst_frame():
    clip, w = _writer()
    J = clip.joints
    base = shares(clip.skeleton.parents, np.full(J, 0.05), np.ones(J, bool), np.zeros(J, bool), np.zeros(J, bool))
    d = v3.unpack(v3.pack(w.tracks(*(x * 10.0 for x in base))))
    e = w.errors(d)
    all_e = w._measure(Animation(d), np.arange(clip.frames))
    np.testing.assert_array_equal(e, all_e.max(axis=0))
    assert set(w.hot.tolist()) == set(np.argmax(all_e, axis=0).tolist())


def test_velocity_codes_fit_their_field():
    """Codes are clipped to ±(2^30 - 1), the widest signed block field (31 bits); pack
    refuses a code outside it instead of writing a truncated width."""
    assert MAX_CODE == 2 ** 30 - 1
    tgt = np.zeros((1, 2, 4))
    tgt[0, 0] = (1.0, 0.0, 0.0, 0.0)
    tgt[0, 1] = qm.from_rotvec(np.array([3.0, 0.0, 0.0]))
    args = (tgt[:, 0], tgt, np.array([1]), np.ones(1), np.ones(1), np.zeros(1, np.int64), np.array([1e-9]))
    ref = closed_loop_np(*args)
    assert ref[0, 0, 0] == MAX_CODE
    got = closed_loop_codes(*args)
    if got is not None:
        np.testing.assert_array_equal(got[0], ref)
    clip, w = _writer()
    t = w.tracks(*shares(clip.skeleton.parents, np.full(clip.joints, 0.05), np.ones(clip.joints, bool),
                         np.zeros(clip.joints, bool), np.zeros(clip.joints, bool)))
    j = next(iter(t.rot_tracks))
    s = np.array(t.rot_tracks[j].s)
    s[0, 0] = MAX_CODE
    t.rot_tracks[j].s = s
    v3.pack(t)
    s[0, 0] = MAX_CODE + 1
    with pytest.raises(GeoanimError, match="31 bits"):
        v3.pack(t)


def test_read_back_equals_unpack_of_pack():
    """BoundedWriter.read_back (v3.as_read after the first candidate) and v3.reread return what
    unpack returns for the packed candidate, field by field (values and dtypes), at every share
    factor tried."""
    clip, w = _writer()
    J = clip.joints
    base = shares(clip.skeleton.parents, np.full(J, 0.05), np.ones(J, bool), np.ones(J, bool), np.zeros(J, bool))
    for f in (1e-4, 0.3, 1.0, 5.0, 50.0):
        tr = w.tracks(*(x * f for x in base))
        want = v3.unpack(v3.pack(tr))
        same_tracks(w.read_back(tr), want)
        same_tracks(v3.reread(tr, w._first), want)
    assert len(w._first.rot_tracks) > 0


def test_as_read_with_scales_rest_modes_and_constants():
    """v3.as_read on a clip with scales, constant and rest-mode tracks of every kind: the values
    unpack(pack(t)) returns."""
    from geoanim.format.v3 import as_read
    clip = read_clip(str(SAMPLES / "walk.bvh")).window(0, 40)
    J = clip.joints
    sc = np.ones((clip.frames, J, 3))
    sc[:, 1] *= np.linspace(1.0, 1.2, clip.frames)[:, None]
    clip.scales = sc
    kf = np.array([0, 7, 20, 39])
    keyed = np.arange(J) % 3 != 0
    w = BoundedWriter(clip, {int(j): kf for j in np.nonzero(keyed)[0]}, kf, np.ones(J), np.ones(J),
                      np.zeros(J, np.int8), 0.05, 0.5, ~keyed, np.arange(J) % 2 == 0, np.arange(J) != 1)
    base = shares(clip.skeleton.parents, np.full(J, 0.05), keyed, np.arange(J) % 2 == 1, np.arange(J) == 1)
    first = None
    for f in (1e-4, 1.0, 30.0):
        tr = w.tracks(*(x * f for x in base))
        want = v3.unpack(v3.pack(tr))
        first = first or want
        same_tracks(as_read(tr, first), want)
    assert want.scale_const is not None and want.rot_rest.any() and (~want.rot_const).any()


def same_value(a, b, what):
    np.testing.assert_array_equal(a, b, err_msg=what)
    assert type(a) is type(b) and getattr(a, "dtype", None) == getattr(b, "dtype", None), what


def same_tracks(got, want):
    """Every field of two Tracks equal, with the same types and dtypes (track fields too)."""
    for fld in dataclasses.fields(v3.Tracks):
        a, b = getattr(got, fld.name), getattr(want, fld.name)
        if fld.name == "stored_compression":
            continue
        if isinstance(a, dict) and fld.name.endswith("_tracks"):
            assert list(a) == list(b), fld.name
            for key in a:
                for g in dataclasses.fields(a[key]):
                    same_value(getattr(a[key], g.name), getattr(b[key], g.name), f"{fld.name}[{key}].{g.name}")
        elif fld.name == "key_lists":
            assert len(a) == len(b)
            for x, y in zip(a, b):
                same_value(x, y, fld.name)
        elif isinstance(a, (np.ndarray, float, int, str)) or a is None:
            same_value(a, b, fld.name)


def test_measure_with_kept_source_points_is_transform_error():
    """BoundedWriter._measure keeps the source's shell points for small clips and measures
    the decoded side against them: the values of metrics.transform_error, bit for bit."""
    from geoanim.metrics import transform_error
    clip, w = _writer()
    J = clip.joints
    base = shares(clip.skeleton.parents, np.full(J, 0.05), np.ones(J, bool), np.zeros(J, bool), np.zeros(J, bool))
    anim = Animation(v3.unpack(v3.pack(w.tracks(*(x * 3.0 for x in base)))))
    frames = np.array([0, 5, 17, 100, 239, 5])
    got = w._measure(anim, frames)
    assert w._ref is not None
    rot, tra, _ = anim.sample_positions(frames.astype(np.float64))
    want = transform_error(clip.skeleton.parents, clip.rotations[frames], clip.translations[frames], None,
                           rot, tra, None, w.shell)
    np.testing.assert_array_equal(got, want)
    assert np.all(got > 0)


def test_pack_refuses_bad_key_lists():
    """pack and as_read check every key list: at least two keys, from frame 0 to the last
    frame, rising strictly; a bad list after good ones is found."""
    clip, w = _writer()
    J = clip.joints
    t = w.tracks(*shares(clip.skeleton.parents, np.full(J, 0.05), np.ones(J, bool), np.zeros(J, bool),
                         np.zeros(J, bool)))
    like = v3.unpack(v3.pack(t))
    good = list(t.key_lists)
    F = clip.frames
    for bad in (np.array([0, 5, 5, F - 1]), np.array([1, 5, F - 1]), np.array([0, 5, F - 2]), np.array([0])):
        t.key_lists = good + [np.array([0, F - 1]), bad]
        for f in (v3.pack, lambda x: v3.as_read(x, like)):
            with pytest.raises(GeoanimError, match="rise strictly"):
                f(t)
    t.key_lists = good + [np.array([0, 3, F - 1])]
    v3.pack(t)


def test_vector_step_widened_to_fit_32_bits():
    """A step too fine for a track's range (a tolerance under a millionth of it) is widened to
    the finest whose codes fit the format's 32 bits, instead of failing."""
    from geoanim.encoder.v3write import vector_tracks
    F = 50
    vals = np.zeros((F, 2, 3))
    vals[:, 1, 0] = np.linspace(-300.0, 400.0, F)            # a 700-unit range
    vals[:, 1, 2] = np.linspace(0.0, 1.0, F)
    keys = np.arange(F)
    fine = vector_tracks(vals, keys, 0, [1], {1: 1e-6})[1]   # 700 / 1e-6 codes: fits
    assert fine.step == pytest.approx(1e-6, rel=1e-6)
    tr = vector_tracks(vals, keys, 0, [1], {1: 1e-9})[1]     # 7e11 codes: does not
    assert tr.u.max() < 2 ** 32 and tr.bits.max() <= 32
    back = tr.base[None] + tr.step * tr.u.astype(np.float64)
    assert np.abs(back - vals[:, 1]).max() <= 700.0 / 2 ** 31


def test_tight_bound_on_a_wide_clip(tmp_path):
    """--max-error far under the translation range's float precision share (test_freebvh: a
    194-unit skeleton at 0.001 units) writes a file within the bound (it raised before)."""
    from conftest import corpus_dir
    from geoanim.decode import decode_bytes
    from geoanim.encoder.encode import encode_clip
    from geoanim.io.formats import read_clip
    from geoanim.metrics import clip_transform_error
    path = corpus_dir("bvh/bvh-python") / "test_freebvh.bvh"
    if not path.exists():
        pytest.skip(f"{path} not in the corpus")
    clip = read_clip(str(path))
    data, rep = encode_clip(clip, max_error=0.001)
    dec = decode_bytes(data, fps=clip.fps)
    err = clip_transform_error(clip, dec)
    assert err["error_max"] <= 0.001 * (1 + 1e-9), err


def test_rotation_step_widened_where_codes_reach_the_widest_field():
    """A rotation tolerance so fine (1e-14 rad) that velocity codes would pass 2^30 - 1 gets a
    coarser step for that track only: no code is clipped, and the keys the reader rebuilds are
    the targets to the step's precision; a track whose codes fit keeps its step."""
    from geoanim.encoder.v3write import rotation_tracks
    F = 5
    angles = np.array([0.0, 2.5, -2.9, 1.0, 3.0])                  # large steps between keys
    ax = np.array([0.3, 0.9, -0.2]) / np.linalg.norm([0.3, 0.9, -0.2])
    rot = np.zeros((F, 2, 4))
    rot[:, 0] = qm.from_rotvec(angles[:, None] * ax)
    rot[:, 1] = qm.from_rotvec(0.01 * angles[:, None] * ax)       # small steps
    rot = qm.make_continuous(rot, axis=0)
    keys = {0: np.arange(F), 1: np.arange(F)}
    tr = rotation_tracks(rot, keys, {0: 0, 1: 0}, np.ones(2), np.ones(2), np.zeros(2, np.int8),
                         np.array([1e-14, 1e-9]))
    assert np.abs(tr[0].s).max() < MAX_CODE and tr[0].vstep > 1e-9
    assert tr[1].vstep == pytest.approx(2e-9 / np.sqrt(3), rel=1e-6)
    q = rot[0, 0]
    for k in range(F - 1):                                         # bi-invariant: q_{k+1} = q_k exp(v)
        q = qm.mul(q, qm.from_rotvec(tr[0].vstep * tr[0].s[k].astype(float)))
        assert qm.angle(q, rot[k + 1, 0]) < 1e-6
