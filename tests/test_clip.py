"""Clip.window: a frame range with its per-frame extras sliced along."""

import numpy as np

from geoanim.core import quaternion as qm
from geoanim.clip import Clip, Skeleton


def test_window_slices_tracks_and_per_frame_extras():
    rng = np.random.default_rng(3)
    F, J = 10, 3
    sk = Skeleton(names=["a", "b", "c"], parents=[-1, 0, 1], offsets=rng.normal(size=(J, 3)))
    rot = qm.normalize(rng.normal(size=(F, J, 4)))
    clip = Clip(sk, 30.0, rot, rng.normal(size=(F, J, 3)), scales=1 + rng.random((F, J, 3)),
                extra={"bvh_euler_deg": rng.normal(size=(F, J, 3)), "tag": "x"})
    w = clip.window(2, 7)
    assert w.frames == 5 and w.fps == clip.fps and w.skeleton is clip.skeleton
    np.testing.assert_array_equal(w.rotations, clip.rotations[2:7])
    np.testing.assert_array_equal(w.translations, clip.translations[2:7])
    np.testing.assert_array_equal(w.scales, clip.scales[2:7])
    np.testing.assert_array_equal(w.extra["bvh_euler_deg"], clip.extra["bvh_euler_deg"][2:7])
    assert w.extra["tag"] == "x"


def test_height_is_kept_with_its_rest_pose():
    """Skeleton.height() is computed once per rest pose: a changed offset gives the new value."""
    import numpy as np

    from geoanim.clip import Skeleton
    sk = Skeleton(names=["a", "b", "c"], parents=np.array([-1, 0, 1]),
                  offsets=np.array([[0.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 2.0, 0.0]]))
    assert sk.height() == 3.0 and sk.height() == 3.0
    sk.offsets[2, 1] = 5.0                      # changed in place: recomputed
    assert sk.height() == 6.0
    sk.offsets = sk.offsets * 2.0
    assert sk.height() == 12.0
