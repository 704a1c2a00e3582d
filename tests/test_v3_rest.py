"""Version-3 writer: translation and scale tracks that stay within their share of the rest
value (an exporter's float noise around the node's own transform) are stored as the rest
value, with no bytes; the bound still holds, measured on the decoded file."""

from __future__ import annotations

import numpy as np

from geoanim.clip import Clip, Skeleton
from geoanim.core import quaternion as qm
from geoanim.decode import decode_bytes
from geoanim.encoder.encode import encode_clip
from geoanim.format import v3
from geoanim.metrics import clip_transform_error


def _clip(noise: float, frames: int = 90) -> Clip:
    J = 5
    sk = Skeleton(names=[f"j{i}" for i in range(J)], parents=np.array([-1, 0, 1, 2, 3]),
                  offsets=np.array([[0.0, 1.0, 0.0]] + [[0.1, 0.4, 0.05]] * (J - 1)))
    t = np.arange(frames) / 30.0
    rot = np.empty((frames, J, 4))
    for j in range(J):
        ang = 0.5 * np.sin(2 * np.pi * (0.5 + 0.1 * j) * t + j)
        ax = np.array([0.3, 1.0, 0.2 * j])
        ax /= np.linalg.norm(ax)
        rot[:, j] = np.concatenate([np.cos(ang / 2)[:, None], np.sin(ang / 2)[:, None] * ax], axis=-1)
    rng = np.random.default_rng(3)
    tra = np.repeat(sk.offsets[None], frames, axis=0).copy()
    tra[:, 1] += noise * rng.normal(size=3)                  # constant, off the rest by noise
    tra[:, 2] += noise * rng.normal(size=(frames, 3))        # varying by noise around the rest
    tra[:, 0, 2] += 0.5 * t                                   # the root moves
    scl = np.ones((frames, J, 3))
    scl[:, 3] += noise * rng.normal(size=3)
    return Clip(sk, 30.0, qm.normalize(rot), tra, scl, animated_translation=np.array([True] * 3 + [False] * 2),
                animated_scale=np.array([False, False, False, True, False]))


def test_noise_around_the_rest_is_stored_as_the_rest():
    clip = _clip(1e-7)
    data, rep = encode_clip(clip, max_error="0.1%")
    t = v3.unpack(data)
    assert t.trans_rest[1] and t.trans_rest[2] and t.scale_rest[3]
    assert not t.trans_rest[0]                                # the moving root is keyed
    dec = decode_bytes(data, "x", fps=clip.fps)
    m = clip_transform_error(clip, dec, rep["shell"])
    assert m["error_max"] <= rep["max_error"]
    # farther from the rest than the bound allows: stored as values, not as the rest
    far = _clip(1e-2)
    data2, rep2 = encode_clip(far, max_error="0.1%")
    t2 = v3.unpack(data2)
    assert not t2.trans_rest[1] and not t2.trans_rest[2] and not t2.scale_rest[3]
    m2 = clip_transform_error(far, decode_bytes(data2, "x", fps=far.fps), rep2["shell"])
    assert m2["error_max"] <= rep2["max_error"]
    assert len(data) < len(data2)
