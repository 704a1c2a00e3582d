"""The memory-saving paths of the error-bounded encoder give the values of the whole-array ones
bit for bit: the source's world transforms computed per request (``Source.keep(False)``), the
ROTS reader's blocks of tracks, and the in-place fill of masked keys (``ContainerRows(own=True)``)."""

import numpy as np

from conftest import SAMPLES
from geoanim import metrics
from geoanim.encoder.keyselect import encode_bounded
from geoanim.encoder.rows import ContainerRows
from geoanim.format import container as ct
from geoanim.io.formats import read_clip


def _clip():
    return read_clip(str(SAMPLES / "walk.bvh"))


def test_source_per_request_equals_whole_clip():
    clip = _clip()
    whole, lean = metrics.Source(clip, 2.0), metrics.Source(clip, 2.0)
    lean.keep(False)
    fr = np.array([3, 0, clip.frames - 1, 3, 7])
    J = clip.joints
    for joints in (None, [J - 1], [1, J - 1, 2], list(range(J))):
        a, b = whole.points(fr, joints), lean.points(fr, joints)
        assert a.tobytes() == b.tobytes()
        assert whole.positions(fr, joints).tobytes() == lean.positions(fr, joints).tobytes()
    assert lean._world is None                 # nothing of the clip's size kept
    assert whole.jerk == lean.jerk and lean.pos.shape == (clip.frames, J, 3)


def test_rots_reader_blocks_and_in_place_fill(monkeypatch):
    clip = _clip()
    for per_bone in (False, True):
        data, rep = encode_bounded(clip, "1%", bits=16, per_bone=per_bone)
        ref = ct.unpack(data)
        assert (ref.key_mask is not None) == per_bone == (rep["bounded"]["key_times"] == "per-bone")
        monkeypatch.setattr(ct, "ROT_READ_BLOCK", 7)
        small = ct.unpack(data)
        monkeypatch.undo()
        assert ref.rotations.tobytes() == small.rotations.tobytes()
        for metric in (None, (1.0, 1.0, 0)):
            a = ContainerRows(ct.unpack(data), metric=metric)
            b = ContainerRows(ct.unpack(data), metric=metric, own=True)
            for lo in range(0, clip.frames, 50):
                hi = min(clip.frames, lo + 50)
                ra, rb = a(lo, hi), b(lo, hi)
                assert ra[0].tobytes() == rb[0].tobytes() and ra[1].tobytes() == rb[1].tobytes()


def test_quantized_keys_kept_dequantized_are_the_same_values():
    """key_problem.QuantizedKeys: the values kept dequantized for small clips are those
    dequantized per request, for every kind of index."""
    import numpy as np

    from geoanim.core import quaternion as qm
    from geoanim.encoder import key_problem as kp
    rng = np.random.default_rng(4)
    rot = qm.normalize(rng.normal(size=(50, 6, 4)))
    keyed = np.array([0, 2, 3, 5])
    qk = kp.QuantizedKeys(rot, keyed, 16)
    assert qk.values is not None
    for index in (np.array([0, 7, 49, 7]), (np.array([3, 4]), 2), (slice(None), 1),
                  (np.arange(50)[:, None], np.array([0, 3]))):
        np.testing.assert_array_equal(qk[index], qk._dequantized(index))
    big = kp.QuantizedKeys(qm.normalize(rng.normal(size=(kp.DEQUANTIZED_KEEP // 4 + 1, 6, 4))), keyed, 16)
    assert big.values is None
