"""glTF key times: offsets (negative or not), keys on one grid, one off-grid last key,
STEP samplers on the key grid, non-uniform keys, and ``eval --against`` with decoded
frame counts that differ.  Every file is generated here (tests/test_gltf.py's Builder).

The resampling error is checked independently of geoanim's own measure: the clip's
frames are interpolated back at the file's key times with scipy (slerp) / numpy (lerp)
and compared with the key values."""

from __future__ import annotations

import json
import struct

import numpy as np
import pytest
from scipy.spatial.transform import Rotation, Slerp

from conftest import run_cli
from geoanim.io import gltf_times as G
from geoanim.io.gltf import read_gltf
from geoanim.io.gltf_write import write_gltf
from test_gltf import Builder, deg

BOUND_DEG, BOUND_REL = G.RESAMPLE_MAX_ROT_DEG, G.RESAMPLE_MAX_REL


def _xyzw(angles_deg, axis=(0.0, 0.0, 1.0)):
    """(K, 4) glTF quaternions for rotations by ``angles_deg`` about ``axis``."""
    ax = np.asarray(axis, dtype=float) / np.linalg.norm(axis)
    return Rotation.from_rotvec(np.radians(np.asarray(angles_deg))[:, None] * ax).as_quat()


def _two_joints(channels_of):
    """A 2-joint chain (root, child 1 unit up) with a skin; ``channels_of(builder)``
    returns the channel list."""
    b = Builder()
    b.node(name="root", children=[1])
    b.node(name="tip", translation=[0.0, 1.0, 0.0])
    b.skin([0, 1])
    b.animation(channels_of(b), name="A")
    return b


def _glb_doc(data: bytes) -> dict:
    return json.loads(data[20:20 + struct.unpack_from("<I", data, 12)[0]])


def _input_times(data: bytes) -> list:
    """Every sampler input accessor's (min, max) in a GLB we wrote."""
    doc = _glb_doc(data)
    return [(doc["accessors"][s["input"]]["min"][0], doc["accessors"][s["input"]]["max"][0])
            for a in doc["animations"] for s in a["samplers"]]


def _back_at_keys(clip, joint, path, key_times):
    """The clip's track of ``joint`` interpolated (slerp / lerp between frames) at
    file times ``key_times``: what a LINEAR-sampled output shows at those times."""
    off = clip.extra["gltf_time_offset"]
    ft = clip.times + off
    t = np.clip(key_times, ft[0], ft[-1])
    if path == "rotation":
        q = clip.rotations[:, joint][:, [1, 2, 3, 0]]
        return Slerp(ft, Rotation.from_quat(q))(t).as_quat()
    arr = clip.translations[:, joint]
    return np.stack([np.interp(t, ft, arr[:, k]) for k in range(3)], axis=1)


def _key_error(clip, joint, path, times, values):
    """(rotation degrees or translation / height) max error at the file's keys."""
    got = _back_at_keys(clip, joint, path, np.asarray(times, dtype=np.float32).astype(float))
    if path == "rotation":
        r = Rotation.from_quat(got).inv() * Rotation.from_quat(values)
        return float(np.degrees(np.max(r.magnitude())))
    return float(np.max(np.linalg.norm(got - values, axis=1))) / clip.skeleton.height()


# ---------------------------------------------------------------------------
# time offsets
# ---------------------------------------------------------------------------

@pytest.mark.parametrize("out", ["x.geoanim", "x.glb", "x.bvh"])
def test_a_warning_is_printed_once_per_input(tmp_path, out):
    """The reader runs more than once on one input (every animation listed, then the one
    encoded): its warning is printed once, and once again for the same file in a batch."""
    k = np.arange(25)
    b = _two_joints(lambda b: [(0, "rotation", -0.5 + k / 24, _xyzw(k * 3.0), "LINEAR")])
    src = tmp_path / "neg.glb"
    src.write_bytes(b.glb())
    line = "keyframe times start at -0.5 s (negative)"
    err = run_cli("encode", src, "-o", tmp_path / out, check=True).stderr.decode()
    assert err.count(line) == 1, err
    (tmp_path / "again.glb").write_bytes(b.glb())
    err = run_cli("encode", src, tmp_path / "again.glb", "-o", tmp_path / "batch/", check=True).stderr.decode()
    assert err.count(line) == 2, err


def test_negative_key_times_are_shifted_with_a_warning(capsys):
    k = np.arange(25)
    times = -0.5 + k / 24
    q = _xyzw(k * 3.0)
    b = _two_joints(lambda b: [(0, "rotation", times, q, "LINEAR")])
    clip = read_gltf(b.glb(), "neg.glb")
    err = capsys.readouterr().err
    assert "keyframe times start at -0.5 s (negative); shifted to start at 0" in err
    assert clip.fps == 24 and clip.frames == 25
    assert clip.extra["gltf_time_offset"] == pytest.approx(-0.5)
    assert clip.extra["gltf_time_grid"]["mode"] == "keys"
    assert np.max(deg(clip.rotations[:, 0], q[:, [3, 0, 1, 2]])) < 1e-5
    # glTF output cannot hold negative times: written from 0, with a warning
    out = write_gltf(clip)
    assert "must not be negative" in capsys.readouterr().err
    assert _input_times(out) == [(0.0, pytest.approx(1.0, abs=1e-6))]
    back = read_gltf(out, "back.glb")
    assert back.frames == 25 and back.extra["gltf_time_offset"] == 0.0
    assert np.max(deg(back.rotations, clip.rotations)) < 1e-5


def test_positive_offset_restored_through_the_container(tmp_path):
    k = np.arange(13)
    times = 0.75 + k / 24
    q = _xyzw(k * 5.0)
    src = tmp_path / "late.glb"
    src.write_bytes(_two_joints(lambda b: [(0, "rotation", times, q, "LINEAR")]).glb())
    clip = read_gltf(src.read_bytes(), str(src))
    assert clip.extra["gltf_time_offset"] == pytest.approx(0.75) and clip.frames == 13
    # skeleton-only output keeps the source's times
    assert _input_times(write_gltf(clip)) == [(pytest.approx(0.75), pytest.approx(1.25))]
    # and so does a decode of the encoded file
    run_cli("encode", src, "-o", tmp_path / "late.geoanim", check=True)
    run_cli("decode", tmp_path / "late.geoanim", "-o", tmp_path / "back.glb", check=True)
    out = (tmp_path / "back.glb").read_bytes()
    lo, hi = _input_times(out)[0]
    assert lo == pytest.approx(0.75, abs=1e-6) and hi == pytest.approx(1.25, abs=1e-6)
    info = run_cli("info", src, check=True).stdout.decode()
    assert "keys on a 24 fps grid; first key at 0.75 s, shifted to 0 (restored on glTF output)" in info


# ---------------------------------------------------------------------------
# the frame rate
# ---------------------------------------------------------------------------

def _off_grid_last_key(last_value_moves: bool):
    k = np.arange(24)
    times = np.concatenate([k / 24, [23 / 24 + 0.025]])      # 0.025 s = 0.6 frame after key 23
    ang = np.concatenate([k * 2.0, [46.0 + (20.0 if last_value_moves else 0.0)]])
    q = _xyzw(ang)
    tr = np.column_stack([np.sin(np.arange(25) / 5), np.zeros(25), np.zeros(25)]) * 0.1
    if not last_value_moves:
        tr[-1] = tr[-2]
    b = _two_joints(lambda b: [(0, "rotation", times, q, "LINEAR"), (1, "translation", times, tr, "LINEAR")])
    return b, times, q, tr


def test_one_off_grid_last_key_keeps_the_key_rate():
    """24 keys on a 1/24 s grid and a last key 0.025 s after key 23 holding the same pose
    (a Blender end-of-range key).  The only grid holding every key is 120 fps (the old
    reading: 120 fps, 119 frames); at 24 fps the resampling error is 0, so the clip is
    24 fps, 25 frames."""
    b, times, q, tr = _off_grid_last_key(False)
    clip = read_gltf(b.glb(), "t")
    info = clip.extra["gltf_time_grid"]
    assert clip.fps == 24 and clip.frames == 25, (clip.fps, clip.frames)
    assert info["mode"] == "resampled" and info["key_grid_fps"] == pytest.approx(120)
    assert info["max_rot_deg"] <= BOUND_DEG and info["max_rel"] <= BOUND_REL
    assert _key_error(clip, 0, "rotation", times, q) <= BOUND_DEG
    assert _key_error(clip, 1, "translation", times, tr) <= BOUND_REL


def test_one_off_grid_last_key_that_moves_takes_a_finer_grid_within_the_bound():
    b, times, q, tr = _off_grid_last_key(True)
    clip = read_gltf(b.glb(), "t")
    info = clip.extra["gltf_time_grid"]
    # a 20 deg move in 0.025 s cannot be held at 24..60 fps within 0.01 deg: the keys' own grid
    assert info["mode"] == "keys" and clip.fps == pytest.approx(120) and clip.frames == 119
    assert _key_error(clip, 0, "rotation", times, q) <= 1e-4
    assert _key_error(clip, 1, "translation", times, tr) <= 1e-6


def test_24fps_keys_with_two_key_step_samplers_stay_24fps():
    """49 LINEAR keys at 24 fps and four 2-key STEP samplers whose value changes at a key
    (frames 24 and 48): 24 fps, 49 frames, every STEP value exact on its frames."""
    k = np.arange(49)
    t = k / 24
    q = _xyzw(np.sin(k / 6) * 30)
    steps = [(np.array([0.0, 1.0]), np.array([[0, 0, 0], [0.2, 0, 0]])),
             (np.array([0.0, 2.0]), np.array([[0, 1, 0], [0, 1.5, 0]])),
             (np.array([0.0, 1.0]), np.array([[1, 1, 1], [2, 2, 2]])),
             (np.array([0.0, 2.0]), np.array([[1, 1, 1], [0.5, 0.5, 0.5]]))]
    b = _two_joints(lambda b: [(0, "rotation", t, q, "LINEAR"),
                               (0, "translation", *steps[0], "STEP"),
                               (1, "translation", *steps[1], "STEP"),
                               (0, "scale", *steps[2], "STEP"),
                               (1, "scale", *steps[3], "STEP")])
    clip = read_gltf(b.glb(), "t")
    assert clip.fps == 24 and clip.frames == 49, (clip.fps, clip.frames)
    assert clip.extra["gltf_time_grid"]["mode"] == "keys"
    f = np.arange(49)
    for (times, vals), (j, arr) in zip(steps, [(0, clip.translations), (1, clip.translations),
                                               (0, clip.scales), (1, clip.scales)]):
        change = int(round(times[1] * 24))
        want = np.where((f >= change)[:, None], vals[1], vals[0])
        np.testing.assert_allclose(arr[:, j], want, atol=1e-6)
    assert np.max(deg(clip.rotations[:, 0], q[:, [3, 0, 1, 2]])) < 1e-5


def _non_uniform(seed=7):
    rng = np.random.default_rng(seed)
    t = np.cumsum(np.concatenate([[0.0], rng.uniform(0.02, 0.07, 40)]))
    ang = 1.0 * np.sin(2 * np.pi * t / t[-1])
    q = _xyzw(ang, axis=(1.0, 0.3, 0.0))
    tr = np.column_stack([1e-3 * np.cos(3 * t), 1e-4 * t, np.zeros_like(t)])
    return t, q, tr


def test_non_uniform_keys_take_the_coarsest_rate_within_the_bound():
    t, q, tr = _non_uniform()
    data = _two_joints(lambda b: [(0, "rotation", t, q, "LINEAR"), (1, "translation", t, tr, "LINEAR")]).glb()
    clip = read_gltf(data, "t")
    info = clip.extra["gltf_time_grid"]
    assert info["mode"] == "resampled" and info["key_grid_fps"] is None
    assert clip.fps in G.RESAMPLE_RATES and clip.fps != 30.0  # not the old fixed 30 fps
    # within the bound, measured here independently of geoanim ...
    assert _key_error(clip, 0, "rotation", t, q) <= BOUND_DEG * 1.01
    assert _key_error(clip, 1, "translation", t, tr) <= BOUND_REL * 1.01
    assert info["max_rot_deg"] <= BOUND_DEG and info["max_rel"] <= BOUND_REL
    # ... and the next coarser rate tried is over it
    i = G.RESAMPLE_RATES.index(clip.fps)
    assert i > 0, "a coarser rate would do: the test file is too easy"
    coarser = read_gltf(data, "t", fps=G.RESAMPLE_RATES[i - 1])
    over = (_key_error(coarser, 0, "rotation", t, q) > BOUND_DEG
            or _key_error(coarser, 1, "translation", t, tr) > BOUND_REL)
    assert over
    # info says what was done
    p = run_cli("info", "-", input=data, check=True)
    assert (f"non-uniform keys resampled at {clip.fps:g} fps, max resampling error"
            in p.stdout.decode()), p.stdout.decode()


def test_non_uniform_keys_at_the_cap_warn():
    """Keys 1-7 ms apart with fast motion: over the bound even at the highest rate."""
    rng = np.random.default_rng(3)
    t = np.cumsum(np.concatenate([[0.0], rng.uniform(0.001, 0.007, 60)]))
    q = _xyzw(rng.uniform(-90, 90, len(t)))
    data = _two_joints(lambda b: [(0, "rotation", t, q, "LINEAR")]).glb()
    p = run_cli("info", "-", input=data, check=True)
    assert f"resampled at {G.RESAMPLE_RATES[-1]:g} fps (the highest rate tried)" in p.stderr.decode()
    assert f"non-uniform keys resampled at {G.RESAMPLE_RATES[-1]:g} fps" in p.stdout.decode()


# ---------------------------------------------------------------------------
# eval --against with frame counts that differ
# ---------------------------------------------------------------------------

def test_eval_against_with_a_different_frame_count(tmp_path):
    """The off-grid file is 24 fps, 25 frames (1.0 s) in the container; read at
    --fps 120 it has 0.98333 * 120 + 1 = 119 frames, the container decodes at
    120 fps to 121: compared on the 119 common frames, with a warning."""
    b, *_ = _off_grid_last_key(False)
    src = tmp_path / "off.glb"
    src.write_bytes(b.glb())
    run_cli("encode", src, "-o", tmp_path / "off.geoanim", check=True)
    p = run_cli("eval", src, "--fps", "120", "--against", tmp_path / "off.geoanim", "--json")
    err = p.stderr.decode()
    assert p.returncode == 0, err
    assert "the container decodes to 121 frames at 120 fps, the input has 119: compared on the 119" in err
    rows = [json.loads(line) for line in p.stdout.decode().splitlines() if line.strip()]
    (row,) = [r for rec in rows for r in rec.get("results", []) if r.get("method") == "container"]
    assert row["max_rot_deg"] is not None and row["max_rot_deg"] < 1.0, row
