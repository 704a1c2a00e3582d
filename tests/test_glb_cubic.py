"""CUBICSPLINE samplers in compact glTF output (``encode_model(..., cubic=True)``,
``geoanim.io.gltf_cubic``).

CUBICSPLINE is picked on a smooth generated animation and takes fewer bytes than LINEAR there;
the file read back with geoanim's reader (the specification's Hermite, ``gltf_times``) is
within the bound at every frame, and the same tangents read as if they were not scaled by the
key interval are not (so the writer's scaling is the one the specification and the reader use);
the Khronos glTF-Validator reports no error; three.js (headless Chromium) plays every animation
within the bound at times between frames.  The default output has no CUBICSPLINE sampler:
Blender 3.4's importer drops CUBICSPLINE tangents (``values[1::3]``, AUTO_CLAMPED Bézier handles
of its own), so the default stays one Blender plays.
"""

from __future__ import annotations

import copy
import json
import sys

import numpy as np
import pytest

from conftest import SAMPLES, corpus_dir

sys.path.insert(0, str(SAMPLES))

from geoanim.clip import Clip, Skeleton  # noqa: E402
from geoanim.core import quaternion as qm  # noqa: E402
from geoanim.io.gltf import read_gltf  # noqa: E402
from geoanim.io.gltf_write import write_gltf  # noqa: E402
from geoanim.io.gltf_compact import DEFAULT_BOUND_REL, achieved, fit_clip, halves  # noqa: E402
from geoanim.io.gltf_cubic import play_cubic  # noqa: E402
from geoanim.io.gltf_times import evaluate_sampler  # noqa: E402
from geoanim.io.gltf_model import clip_times, encode_model, skeletal_animations  # noqa: E402
from geoanim.metrics import SHELL_FRACTION, Source, compare_clips  # noqa: E402


def gltf_json(data: bytes) -> dict:
    n = int.from_bytes(data[12:16], "little")
    return json.loads(data[20:20 + n])


def smooth_clip(frames=181, fps=60.0) -> Clip:
    """A three-joint chain swinging on smooth sines (rotations about changing axes, a moving root)."""
    sk = Skeleton(names=["root", "mid", "tip"], parents=np.array([-1, 0, 1]),
                  offsets=np.array([[0.0, 1.0, 0.0], [0.0, 0.5, 0.0], [0.0, 0.5, 0.0]]))
    t = np.arange(frames) / fps
    rot = np.empty((frames, 3, 4))
    for j in range(3):
        ang = 0.6 * np.sin(2 * np.pi * (0.7 + 0.2 * j) * t + j)
        ax = np.stack([np.cos(0.5 * t + j), np.ones_like(t), np.sin(0.3 * t)], axis=-1)
        ax /= np.linalg.norm(ax, axis=-1, keepdims=True)
        rot[:, j] = np.concatenate([np.cos(ang / 2)[:, None], np.sin(ang / 2)[:, None] * ax], axis=-1)
    tra = np.repeat(sk.offsets[None], frames, axis=0).copy()
    tra[:, 0] += np.stack([0.3 * np.sin(2 * np.pi * 0.5 * t), 0.05 * np.cos(2 * np.pi * t), 0.2 * t], axis=-1)
    anim_t = np.array([True, False, False])
    return Clip(sk, fps, qm.normalize(rot), tra, animated_translation=anim_t, name="Swing")


@pytest.fixture(scope="module")
def smooth_glb(tmp_path_factory):
    p = tmp_path_factory.mktemp("cubic") / "smooth.glb"
    p.write_bytes(write_gltf(smooth_clip(), binary=True))
    return p


def _interps(data: bytes) -> list:
    d = gltf_json(data)
    return [s["interpolation"] for a in d["animations"] for s in a["samplers"]]


def test_cubic_picked_and_within_bound(smooth_glb):
    data = smooth_glb.read_bytes()
    lin, _ = encode_model(data, str(smooth_glb))
    cub, rep = encode_model(data, str(smooth_glb), cubic=True)
    assert "CUBICSPLINE" not in _interps(lin)
    assert "CUBICSPLINE" in _interps(cub)
    ref = skeletal_animations(data, str(smooth_glb))[0][1]
    bound = DEFAULT_BOUND_REL * ref.skeleton.height()
    a_lin = encode_model(data, str(smooth_glb))[1]["animations"][0]["animation_bytes"]
    assert rep["animations"][0]["animation_bytes"] < a_lin
    # read back by geoanim's reader: the specification's Hermite, tangents x key interval
    back = read_gltf(cub, "cub.glb", animation=0, fps=ref.fps).window(0, ref.frames)
    vv = compare_clips(ref, back)["vv_max"]
    assert vv <= bound * (1 + 1e-6), (vv, bound)


def test_tangent_scaling_matters(smooth_glb):
    """The fitted channels as the specification plays them (tangents per second, times the key
    interval) are within the bound, and geoanim's reader evaluates them the same way; the
    tangents a writer would store if it left out that factor (per-interval values) are not."""
    data = smooth_glb.read_bytes()
    clip = skeletal_animations(data, str(smooth_glb))[0][1]
    h = clip.skeleton.height()
    bound = DEFAULT_BOUND_REL * h
    chans, rep = fit_clip(clip, bound, times=clip_times(clip), cubic=True)
    cubic = [c for c in chans if c.interp == "CUBICSPLINE"]
    assert cubic and rep["achieved"] <= bound
    clip2, _ = halves(clip, clip_times(clip))
    src = Source(clip2, SHELL_FRACTION * h)
    assert achieved(clip2, chans, "vv", src) <= bound
    wrong = []
    for c in chans:
        if c.interp == "CUBICSPLINE":
            rot = c.path == "rotation"
            mine = play_cubic(c.kt, c.decoded, c.tin, c.tout, c.xs, rot)
            reader = evaluate_sampler(c.xs, c.kt, c.decoded, c.tin, c.tout, "CUBICSPLINE", rot)
            assert np.abs(mine - reader).max() <= 1e-9
            td = np.diff(c.kt)[:, None]
            c = copy.copy(c)
            c.tin = np.concatenate([c.tin[:1], c.tin[1:] * td])
            c.tout = np.concatenate([c.tout[:-1] * td, c.tout[-1:]])
        wrong.append(c)
    assert achieved(clip2, wrong, "vv", src) > 2 * bound


@pytest.fixture(scope="module")
def cubic_models(tmp_path_factory, smooth_glb):
    """{stem: (X path, Y path)}, Y = ``encode_model(X, cubic=True)``."""
    import make_samples
    tmp = tmp_path_factory.mktemp("cubic_models")
    three = tmp / "ThreeAnimations.glb"
    three.write_bytes(make_samples.three_animation_model())
    xs = [smooth_glb, SAMPLES / "walk.glb", three]
    cm = corpus_dir("gltf/khronos") / "CesiumMan/glTF-Binary/CesiumMan.glb"
    if cm.exists():
        xs.append(cm)
    res = {}
    for x in xs:
        out, _ = encode_model(x.read_bytes(), str(x), cubic=True)
        y = tmp / f"{x.stem}.cubic.glb"
        y.write_bytes(out)
        res[x.stem] = (x, y)
    return res


def test_cubic_models_valid_and_within_bound(cubic_models):
    import validator
    names = sorted(cubic_models)
    for n in names:
        x, y = cubic_models[n]
        xd, yd = x.read_bytes(), y.read_bytes()
        if n in ("smooth", "walk"):          # elsewhere LINEAR may take fewer bytes
            assert "CUBICSPLINE" in _interps(yd), n
        assert len(yd) <= len(encode_model(xd, str(x))[0]), n
        for i, ref in skeletal_animations(xd, str(x), base_dir=str(x.parent)):
            back = read_gltf(yd, str(y), animation=i, fps=ref.fps).window(0, ref.frames)
            bound = DEFAULT_BOUND_REL * ref.skeleton.height()
            vv = compare_clips(ref, back)["vv_max"] or 0.0
            assert vv <= bound * (1 + 1e-6) + 1e-9, f"{n} animation {i}: vv {vv} > {bound}"
    reason = validator.available()
    if reason:
        pytest.skip(reason)
    reports = validator.validate_many([cubic_models[n][1].read_bytes() for n in names])
    for n, r in zip(names, reports):
        assert r["issues"]["numErrors"] == 0, (n, validator.errors(r)[:5])


def test_cubic_in_browser(cubic_models, tmp_path):
    """three.js (GLTFCubicSplineInterpolant / ...QuaternionInterpolant) plays every animation
    within the bound at times between frames (``test_glb_out.check_in_browser``)."""
    from test_glb_out import check_in_browser
    check_in_browser(cubic_models, tmp_path)


def test_cubic_flag_on_the_command_line(smooth_glb, tmp_path):
    """``geoanim encode X.glb -o Y.glb --cubic`` writes CUBICSPLINE samplers (the default does
    not), the same bytes as ``encode_model(..., cubic=True)``; ``--cubic`` with a .geoanim
    output is a usage error."""
    from conftest import run_cli
    out, plain = tmp_path / "c.glb", tmp_path / "p.glb"
    run_cli("-q", "encode", smooth_glb, "-o", out, "--cubic", check=True)
    run_cli("-q", "encode", smooth_glb, "-o", plain, check=True)
    assert "CUBICSPLINE" in _interps(out.read_bytes())
    assert "CUBICSPLINE" not in _interps(plain.read_bytes())
    want, _ = encode_model(smooth_glb.read_bytes(), str(smooth_glb), cubic=True)
    assert out.read_bytes() == want
    p = run_cli("encode", smooth_glb, "-o", tmp_path / "x.geoanim", "--cubic")
    assert p.returncode == 2 and "--cubic applies to .glb / .gltf output" in p.stderr.decode()
    assert not (tmp_path / "x.geoanim").exists()
