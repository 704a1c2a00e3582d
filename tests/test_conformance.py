"""Version-3 conformance vectors (tests/conformance, ``docs/format.md`` §7) and the reference
decoder's agreement with the specification's formulas written out here."""

import json
import math
import struct
import zlib
from pathlib import Path

import numpy as np
import pytest

import geoanim
from geoanim.errors import FormatError
from geoanim.format import v3
from geoanim.sampler import Animation

HERE = Path(__file__).resolve().parent / "conformance"
VECTORS = sorted(HERE.glob("*.json"))
BAD = sorted((HERE / "bad").glob("*.geoanim"))


def angle(a, b):
    """Rotation angle between quaternions of any norm and sign (atan2 form: exact near 0)."""
    a = np.asarray(a, float) / np.linalg.norm(a, axis=-1, keepdims=True)
    b = np.asarray(b, float) / np.linalg.norm(b, axis=-1, keepdims=True)
    b = np.where((np.sum(a * b, axis=-1) < 0)[..., None], -b, b)
    return 4.0 * np.arctan2(np.linalg.norm(a - b, axis=-1), np.linalg.norm(a + b, axis=-1))


def check_vector(vec, rot, tra, scl):
    tol = vec["tolerance"]
    assert angle(rot, np.array(vec["rotations"])).max() <= tol["rotation_rad"]
    vt = tol["vector"] * max(1.0, tol["height"])
    assert np.abs(tra - np.array(vec["translations"])).max() <= vt
    assert np.abs(scl - np.array(vec["scales"])).max() <= vt


def test_there_are_vectors_and_bad_files():
    assert len(VECTORS) >= 10 and len(BAD) >= 10
    index = json.loads((HERE / "bad" / "index.json").read_text())
    assert sorted(index) == sorted(p.name for p in BAD)


@pytest.mark.parametrize("path", VECTORS, ids=lambda p: p.stem)
def test_reference_decoder_meets_every_vector(path):
    vec = json.loads(path.read_text())
    a = geoanim.open(HERE / vec["file"])
    assert a.joints == vec["joints"]
    check_vector(vec, *a.sample(vec["times"]))


@pytest.mark.parametrize("path", BAD, ids=lambda p: p.stem)
def test_bad_files_are_refused(path):
    with pytest.raises(FormatError):
        v3.unpack(path.read_bytes(), str(path))


def test_vectors_are_reproducible(tmp_path):
    """make_vectors.py regenerates the same containers and the same expected poses, so the
    committed vectors are what the reference implementation produces now (the container made
    by the encoder is checked by decoding it: test_reference_decoder_meets_every_vector)."""
    import importlib.util
    spec = importlib.util.spec_from_file_location("make_vectors", HERE / "make_vectors.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    mod.main(tmp_path)
    for p in sorted(HERE.glob("*.geoanim")) + sorted((HERE / "bad").glob("*")):
        if p.stem == "walk_default_encoder":   # the encoder's output: its log and exp may round
            continue                          # differently without the C kernel (decoded below)
        q = tmp_path / p.relative_to(HERE)
        assert q.read_bytes() == p.read_bytes(), p.name
    for p in VECTORS:
        if p.stem == "walk_default_encoder":
            continue
        a, b = json.loads(p.read_text()), json.loads((tmp_path / p.name).read_text())
        assert a["times"] == b["times"]
        check_vector(a, np.array(b["rotations"]), np.array(b["translations"]), np.array(b["scales"]))


def test_vectors_cover_the_format():
    """Every section, both compressions, both sides, each symmetric-top case with beta or
    gamma far from 1, constant and keyed tracks, scales, a one-frame clip."""
    seen = {"zlib": False, "none": False, "scal": False, "xtra": False, "sides": set(), "axes": set(),
            "far": False, "const": False, "single": False, "zero_width": False, "shared_list": False}
    for p in sorted(HERE.glob("*.geoanim")):
        t = v3.unpack(p.read_bytes())
        seen[t.stored_compression] = True
        seen["scal"] |= t.scale_const is not None and bool(t.scale_tracks)
        seen["xtra"] |= bool(t.extra)
        seen["single"] |= t.frames == 1
        seen["const"] |= bool(t.rot_const.any()) and bool(t.rot_tracks)
        for j, r in t.rot_tracks.items():
            b, g = t.beta[j], t.gamma[j]
            seen["sides"].add(int(t.side[j]))
            seen["axes"].add(0 if b == g else 1 if g == 1 else 2)
            seen["far"] |= max(b, g, 1 / b, 1 / g) >= 20
            seen["zero_width"] |= bool(np.any(r.vbits == 0))
        used = [r.key_list for r in t.rot_tracks.values()] + [r.key_list for r in t.trans_tracks.values()]
        seen["shared_list"] |= len(used) > len(set(used))
    assert seen["sides"] == {0, 1} and seen["axes"] == {0, 1, 2}
    assert all(v for k, v in seen.items() if k not in ("sides", "axes")), seen


# ---------------------------------------------------------------------------
# the specification's formulas, written out independently of geoanim.core.top
# ---------------------------------------------------------------------------

def _qmul(a, b):
    aw, ax, ay, az = a
    bw, bx, by, bz = b
    return (aw * bw - ax * bx - ay * by - az * bz, aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx, aw * bz + ax * by - ay * bx + az * bw)


def _expq(x):
    th = math.sqrt(x[0] ** 2 + x[1] ** 2 + x[2] ** 2)
    if th < 1e-3:
        s, c = 0.5 - th * th / 48 + th ** 4 / 3840, 1 - th * th / 8 + th ** 4 / 384
    else:
        s, c = math.sin(th / 2) / th, math.cos(th / 2)
    return (c, s * x[0], s * x[1], s * x[2])


def _spec_exp(p, v, beta, gamma, side):
    """docs/format.md §5, one scalar operation at a time."""
    if beta == gamma:
        d, ip, idd = 0, beta, 1.0
    elif gamma == 1.0:
        d, ip, idd = 1, 1.0, beta
    else:
        d, ip, idd = 2, 1.0, gamma
    u = [-c for c in v] if side else list(v)
    m = (u[0], beta * u[1], gamma * u[2])
    a = _expq([c / ip for c in m])
    w = (1.0 / idd - 1.0 / ip) * m[d]
    e = [0.0, 0.0, 0.0]
    e[d] = w
    g = _qmul(a, _expq(e))
    if side == 0:
        return _qmul(tuple(p), g)
    return _qmul((g[0], -g[1], -g[2], -g[3]), tuple(p))


def _spec_sample(t: v3.Tracks, j: int, x: float):
    """The rotation of joint ``j`` at frame position ``x`` by §3.5 and §6, key by key."""
    if t.rot_const[j]:
        return t.rot_values[j]
    r = t.rot_tracks[j]
    f = t.key_lists[r.key_list]
    from geoanim.format.quantize import dequantize_quaternions
    q = dequantize_quaternions(np.array([r.q_index]), np.asarray(r.q_codes)[None], r.qbits)[0]
    keys = [tuple(q)]
    for k in range(len(r.s)):
        e = _spec_exp(keys[-1], [r.vstep * float(c) for c in r.s[k]], t.beta[j], t.gamma[j], int(t.side[j]))
        n = math.sqrt(sum(c * c for c in e))
        keys.append(tuple(c / n for c in e))
    x = min(max(x, 0.0), t.frames - 1.0)
    if x >= f[-1]:
        return np.array(keys[-1])
    k = int(np.searchsorted(f, x, side="right") - 1)
    u = (x - f[k]) / (f[k + 1] - f[k])
    return np.array(_spec_exp(keys[k], [u * r.vstep * float(c) for c in r.s[k]], t.beta[j], t.gamma[j],
                              int(t.side[j])))


@pytest.mark.parametrize("name", ["metrics_left", "metrics_right", "large_velocities", "scales_forest"])
def test_sampler_follows_the_written_formulas(name):
    data = (HERE / f"{name}.geoanim").read_bytes()
    t = v3.unpack(data)
    a = Animation(t)
    xs = np.linspace(-3.0, t.frames + 2.0, 37)
    rot = a.sample(xs / t.fps)[0]
    for i, x in enumerate(xs):
        for j in range(t.joints):
            assert angle(rot[i, j], _spec_sample(t, j, float(x))) <= 1e-9


def test_uncompressed_and_zlib_decode_alike():
    t = v3.unpack((HERE / "metrics_mixed_zlib.geoanim").read_bytes())
    t.compression = "none"
    plain = v3.pack(t)
    assert plain[12] == 0
    a, b = Animation(v3.unpack(plain)), geoanim.open(HERE / "metrics_mixed_zlib.geoanim")
    ts = np.linspace(0, a.duration, 11)
    for x, y in zip(a.sample(ts), b.sample(ts)):
        assert np.array_equal(x, y)


def test_open_refuses_version_1_with_a_clear_message(tmp_path):
    from geoanim.encoder.encode import encode_clip
    from geoanim.io.formats import read_clip
    from conftest import SAMPLES
    clip = read_clip(str(SAMPLES / "walk.bvh")).window(0, 20)
    data, _ = encode_clip(clip, step=4)
    with pytest.raises(FormatError, match="version-3"):
        geoanim.open(data)
    p = tmp_path / "x.geoanim"
    p.write_bytes(b"GEOANIM\0" + struct.pack("<HH", 3, 0) + b"\0" * 24)
    with pytest.raises(FormatError) as e:
        geoanim.open(p)
    assert str(p) in str(e.value)


def test_crc_covers_the_whole_file():
    data = bytearray((HERE / "slerp_left.geoanim").read_bytes())
    for i in range(0, len(data) - 4, 7):
        d = bytearray(data)
        d[i] ^= 0x10
        with pytest.raises(FormatError):
            v3.unpack(bytes(d))
    assert zlib.crc32(bytes(data[:-4])) == struct.unpack("<I", data[-4:])[0]


def test_compiled_and_numpy_paths_agree():
    """core.top's C kernel (top_exp, top_chain, top_sample) and its NumPy reference give the
    same numbers (both follow docs/format.md §5 operation by operation)."""
    from geoanim.core import top
    if top._CK is None:
        pytest.skip("the C extension is not built")
    rng = np.random.default_rng(5)
    n = 4000
    p = rng.normal(size=(n, 4))
    p /= np.linalg.norm(p, axis=1, keepdims=True)
    v = rng.normal(size=(n, 3)) * rng.uniform(0, 3, size=(n, 1))
    v[:50] *= 1e-5                                    # the series branch
    grid = [(1.0, 1.0), (20.0, 20.0), (1.0, 0.05), (4.47, 1.0), (0.5, 0.5)]
    bg = np.array([grid[i % len(grid)] for i in range(n)])
    sd = rng.integers(0, 2, n)
    a = top.top_exp(p, v, bg[:, 0], bg[:, 1], sd)
    b = top.top_exp_np(p, v, bg[:, 0], bg[:, 1], sd)
    assert np.abs(a - b).max() <= 1e-15
    t = v3.unpack((HERE / "metrics_mixed_zlib.geoanim").read_bytes())
    anim = Animation(t)
    x = rng.uniform(0, t.frames - 1, 300)
    ra = top.sample_tracks(*anim._rot_args, x)
    rb = top.sample_tracks_np(*anim._rot_args, x)
    assert np.abs(ra - rb).max() <= 1e-15
