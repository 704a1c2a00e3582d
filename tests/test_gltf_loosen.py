"""Compact glTF output: the per-channel loosening and the rest tracks left out within the bound.

``fit_clip`` first scales every channel's tolerance by one common factor, then loosens one
channel at a time (``LOOSEN``) while the whole animation stays within the bound; a track within
``REST_SHARE`` of its channel's tolerance of its rest value is not written.  Both must take fewer
bytes than without them, and the written model, read back by geoanim's glTF reader, must stay
within the bound at every source frame (measured here by ``compare_clips``, not by the fit).
"""

from __future__ import annotations

import numpy as np
import pytest

from conftest import corpus_dir

from geoanim.clip import Clip, Skeleton
from geoanim.io import gltf_compact as gc
from geoanim.io.gltf import read_gltf
from geoanim.io.gltf_model import encode_model, skeletal_animations
from geoanim.metrics import compare_clips


def _bytes(chans) -> int:
    """Output bytes plus 4 per key time of every distinct input."""
    times = {tuple(c.keys.tolist()) for c in chans}
    return sum(c.values.nbytes for c in chans) + 4 * sum(len(t) for t in times)


def _wavy_clip(frames=90, joints=6, seed=3) -> Clip:
    """A chain whose joints move by different amounts (slack differs along the chain)."""
    rng = np.random.default_rng(seed)
    parents = np.arange(-1, joints - 1)
    offsets = np.zeros((joints, 3))
    offsets[1:, 1] = 0.3
    sk = Skeleton([f"j{i}" for i in range(joints)], parents, offsets)
    t = np.linspace(0.0, 3.0, frames)[:, None]
    amp = rng.uniform(0.05, 0.6, joints)
    freq = rng.uniform(0.5, 2.5, joints)
    ang = amp * np.sin(2 * np.pi * freq * t + rng.uniform(0, 6, joints))
    axis = rng.normal(size=(joints, 3))
    axis /= np.linalg.norm(axis, axis=1, keepdims=True)
    rot = np.concatenate([np.cos(ang / 2)[..., None], np.sin(ang / 2)[..., None] * axis], axis=-1)
    tra = np.broadcast_to(offsets, (frames, joints, 3)).copy()
    tra[:, 0, 0] = 0.4 * np.sin(t[:, 0])
    moved = np.zeros(joints, dtype=bool)
    moved[0] = True
    return Clip(sk, 30.0, rot, tra, animated_translation=moved)


def test_loosening_takes_fewer_bytes_within_the_bound(monkeypatch):
    clip = _wavy_clip()
    bound = 0.002 * clip.skeleton.height()
    chans, rep = gc.fit_clip(clip, bound, keep=())
    monkeypatch.setattr(gc, "LOOSEN", ())
    plain, rep0 = gc.fit_clip(clip, bound, keep=())
    assert rep["achieved"] <= bound and rep0["achieved"] <= bound
    assert _bytes(chans) < _bytes(plain), (_bytes(chans), _bytes(plain))
    assert rep["achieved"] >= rep0["achieved"]          # the bound's slack is what was spent


def test_rest_tracks_within_the_tolerance_are_left_out():
    clip = _wavy_clip(frames=40, joints=4)
    sk = clip.skeleton
    scales = np.ones((clip.frames, clip.joints, 3))
    noise = np.random.default_rng(0).uniform(-1, 1, scales.shape)
    scales[:, 2] += 3e-6 * noise[:, 2]                  # an exporter's float32 noise: left out
    scales[:, 3] += 0.02 * noise[:, 3]                  # a real scale track: written
    clip = clip.copy_with(scales=scales, animated_scale=np.array([False, False, True, True]))
    chans, rep = gc.fit_clip(clip, 0.002 * sk.height(), keep=())     # no other animation
    assert (2, "scale") in {(c.joint, c.path) for c in gc.fit_clip(clip, 0.002 * sk.height())[0]}
    written = {(c.joint, c.path) for c in chans}
    assert (2, "scale") not in written and (3, "scale") in written
    assert rep["achieved"] <= rep["bound"]
    # the threshold follows the bound: at a bound a thousand times tighter the noise is written
    tight, _ = gc.fit_clip(clip, 2e-6 * sk.height(), keep=())
    assert (2, "scale") in {(c.joint, c.path) for c in tight}


def test_corpus_model_within_the_bound_and_smaller(monkeypatch, tmp_path):
    path = corpus_dir("gltf/khronos") / "CesiumMan" / "glTF-Binary" / "CesiumMan.glb"
    if not path.exists():
        pytest.skip(f"{path} not in the corpus")
    data = path.read_bytes()
    refs = skeletal_animations(data, str(path), base_dir=str(path.parent))
    bound = 0.004
    out, _ = encode_model(data, str(path), max_error=bound)
    monkeypatch.setattr(gc, "LOOSEN", ())
    monkeypatch.setattr(gc, "REST_SHARE", 0.0)
    before, _ = encode_model(data, str(path), max_error=bound)
    assert len(out) < len(before)
    y = tmp_path / "y.glb"
    y.write_bytes(out)
    for i, ref in refs:
        back = read_gltf(out, str(y), animation=i, fps=ref.fps).window(0, ref.frames)
        vv = compare_clips(ref, back)["vv_max"]
        assert vv <= bound * (1 + 1e-6), (i, vv)


def test_trial_playback_matches_the_reference_measure():
    """The loosening's trials update the played arrays one channel at a time and measure them
    with the compiled kernel; that is the reference measure of the same channels."""
    from geoanim.metrics import SHELL_FRACTION, Source
    clip = _wavy_clip(frames=60, joints=5)
    src = Source(clip, SHELL_FRACTION * clip.skeleton.height())
    bound = 0.004 * clip.skeleton.height()
    chans, _ = gc.fit_clip(clip, bound, keep=())
    looser, _ = gc.fit_clip(clip, 4 * bound, keep=())
    played = gc._played(clip, chans)
    assert gc._played_error(played, "vv", src) == pytest.approx(gc.achieved(clip, chans, "vv", src), rel=1e-12)
    i = max(range(len(chans)), key=lambda i: len(chans[i].keys))
    cand = next(c for c in looser if (c.joint, c.path) == (chans[i].joint, chans[i].path))
    old = gc._put(played, cand, clip.frames)
    trial = chans[:i] + [cand] + chans[i + 1:]
    assert gc._played_error(played, "vv", src) == pytest.approx(gc.achieved(clip, trial, "vv", src), rel=1e-12)
    gc._restore(played, cand, old)
    assert gc._played_error(played, "vv", src) == pytest.approx(gc.achieved(clip, chans, "vv", src), rel=1e-12)
