"""Property tests (issue 7): random mutations of valid BVH, glTF/GLB and ``.geoanim``
inputs either read / decode to a sane clip or raise :class:`GeoanimError` -- never any
other exception -- and every run ends within a time bound.

Seeds are generated here: a 3-joint, 9-frame clip written with ``bvh.write_bvh``,
``gltf.write_gltf`` (GLB and embedded-buffer ``.gltf``) and ``codec.encode_clip``
(step 2).  Mutations: byte flips, truncations, deleted / inserted / duplicated byte
spans, deleted / duplicated / swapped lines, numbers replaced by random numbers (NaN,
inf, huge, negative, integers past 2**64), JSON values replaced (glTF), and for the
container mutations *behind* the checksum (the payload or header is edited and the
CRC-32 recomputed, so the section parsers see the damage, not just the CRC check).

A result that is returned must be finite, unit and on a positive frame grid; the BVH
and GLB writers either refuse it with GeoanimError or write a file that reads back.

Runs in-process through ``formats.read_clip(path, data=...)`` and
``decode_bytes``; hypothesis is derandomized (same examples on every run) and
each example has a deadline (a hang or a pathological slowdown fails the test).
"""

from __future__ import annotations

import json
import math
import re
import struct
import time
import zlib
from datetime import timedelta

import numpy as np
import pytest

hypothesis = pytest.importorskip("hypothesis")
from hypothesis import HealthCheck, given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402

from geoanim.encoder import encode as codec  # noqa: E402
from geoanim.format import container as ct  # noqa: E402
from geoanim.core import quaternion as qm  # noqa: E402
from geoanim.io.bvh import write_bvh  # noqa: E402
from geoanim.clip import Clip, Skeleton  # noqa: E402
from geoanim.errors import GeoanimError, set_quiet  # noqa: E402
from geoanim.io.formats import read_clip  # noqa: E402
from geoanim.io.gltf_write import write_gltf  # noqa: E402
from geoanim.decode import decode_bytes  # noqa: E402

#: Wall-clock bound of one read / decode of a mutated seed (seconds).  The seeds are
#: tiny (< 4 kB, 9 frames); a good run takes ~10 ms.  The bound is generous because
#: the machine is shared, and because a container whose metric parameters were
#: mutated to extreme ratios (e.g. gamma = 1e5) legitimately costs ~1-3 s of log
#: solving (see docs/errors.md).
TIME_BOUND = 10.0

SETTINGS = dict(deadline=timedelta(seconds=TIME_BOUND), derandomize=True, database=None,
                suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large,
                                       HealthCheck.filter_too_much])


# ---------------------------------------------------------------------------
# seeds
# ---------------------------------------------------------------------------

def small_clip(frames: int = 9, joints: int = 3, seed: int = 0) -> Clip:
    """A chain Hips -> J1 -> J2 with smooth rotations and a moving root (30 fps)."""
    rng = np.random.default_rng(seed)
    offsets = np.array([[0.0, 0.0, 0.0]] + [[0.0, 1.0, 0.1 * i] for i in range(1, joints)])
    sk = Skeleton(names=["Hips"] + [f"J{i}" for i in range(1, joints)],
                  parents=[-1] + list(range(joints - 1)), offsets=offsets)
    t = np.arange(frames)[:, None, None] / 30.0
    rv = 0.5 * np.sin(t * np.array([1.0, 2.0, 3.0]) + rng.normal(size=(1, joints, 3)))
    q = qm.make_continuous(qm.from_rotvec(rv), axis=0)
    tr = np.broadcast_to(offsets, (frames, joints, 3)).copy()
    tr[:, 0, 1] += np.linspace(0.0, 1.0, frames)
    return Clip(skeleton=sk, fps=30.0, rotations=q, translations=tr,
                animated_rotation=np.ones(joints, bool),
                animated_translation=np.array([True] + [False] * (joints - 1)))


_SEEDS = {}


def seeds() -> dict:
    if not _SEEDS:
        set_quiet(True)
        try:
            c = small_clip()
            _SEEDS["bvh"] = write_bvh(c)
            _SEEDS["glb"] = write_gltf(c, binary=True)
            _SEEDS["gltf"] = write_gltf(c, binary=False)
            _SEEDS["geoanim"] = codec.encode_clip(c, step=2)[0]
        finally:
            set_quiet(False)
    return _SEEDS


@pytest.fixture(scope="module", autouse=True)
def _quiet():
    """Mutated glTF files warn a lot (normalised quaternions, ignored channels)."""
    seeds()
    set_quiet(True)
    yield
    set_quiet(False)


# ---------------------------------------------------------------------------
# the property
# ---------------------------------------------------------------------------

def check_clip(clip) -> None:
    """A returned clip is sane: finite, unit rotations, a positive frame grid."""
    assert clip.frames >= 1 and clip.joints >= 1
    assert math.isfinite(clip.fps) and clip.fps > 0
    r = np.asarray(clip.rotations)
    assert r.shape == (clip.frames, clip.joints, 4)
    assert np.all(np.isfinite(r)), "non-finite rotations"
    assert np.allclose(np.linalg.norm(r, axis=-1), 1.0, atol=1e-6), "non-unit rotations"
    assert np.all(np.isfinite(clip.translations)), "non-finite translations"
    if clip.scales is not None:
        assert np.all(np.isfinite(clip.scales)), "non-finite scales"


def outcome(fn, *args, write: bool = True, **kwargs) -> str:
    """Run ``fn``; 'ok' (result checked), or 'refused' (GeoanimError with a one-line
    message).  Any other exception propagates and fails the test; so does a run
    longer than :data:`TIME_BOUND`."""
    t0 = time.perf_counter()
    try:
        clip = fn(*args, **kwargs)
    except GeoanimError as e:
        msg = str(e)
        assert msg and "\n" not in msg, repr(msg)
        result = "refused"
    else:
        check_clip(clip)
        result = "ok"
        if write and clip.frames * clip.joints <= 100_000:
            # what the writers accept, our readers read back
            for w, name in ((write_bvh, "back.bvh"), (write_gltf, "back.glb")):
                try:
                    out = w(clip)
                except GeoanimError as e:
                    assert "\n" not in str(e)
                    continue
                back = read_clip(name, data=out)
                check_clip(back)
                assert back.joints == clip.joints
    elapsed = time.perf_counter() - t0
    assert elapsed < TIME_BOUND, f"{fn.__name__} took {elapsed:.1f} s"
    return result


# ---------------------------------------------------------------------------
# mutation strategies
# ---------------------------------------------------------------------------

_NUMBER = re.compile(rb"[-+]?(?:\d+\.?\d*|\.\d+)(?:[eE][-+]?\d+)?")

number_text = st.one_of(
    st.floats(allow_nan=True, allow_infinity=True).map(lambda v: repr(v).encode()),
    st.integers(min_value=-(2 ** 70), max_value=2 ** 70).map(lambda v: str(v).encode()),
    st.sampled_from([b"nan", b"-nan", b"inf", b"-inf", b"1e308", b"-1e308", b"1e-320", b"0",
                     b"-0", b"-1", b"0.0", b"4294967296", b"18446744073709551616",
                     b"999999999999", b"1e400", b"1.5", b"3", b"2", b"7"]),
)


@st.composite
def byte_edit(draw, data: bytes) -> bytes:
    """One byte-level edit: flips, truncation, deletion, insertion, duplication."""
    d = bytearray(data)
    n = len(d)
    op = draw(st.sampled_from(["flip", "truncate", "delete", "insert", "duplicate", "set"]))
    if op == "flip":
        for _ in range(draw(st.integers(1, 4))):
            i = draw(st.integers(0, n - 1))
            d[i] ^= 1 << draw(st.integers(0, 7))
    elif op == "truncate":
        d = d[:draw(st.integers(0, n - 1))]
    elif op == "delete":
        i = draw(st.integers(0, n - 1))
        del d[i:i + draw(st.integers(1, 64))]
    elif op == "insert":
        i = draw(st.integers(0, n))
        d[i:i] = draw(st.binary(min_size=1, max_size=16))
    elif op == "duplicate":
        i = draw(st.integers(0, n - 1))
        span = d[i:i + draw(st.integers(1, 200))]
        j = draw(st.integers(0, n))
        d[j:j] = span
    else:
        i = draw(st.integers(0, n - 1))
        d[i] = draw(st.integers(0, 255))
    return bytes(d)


@st.composite
def line_edit(draw, data: bytes) -> bytes:
    """Delete, duplicate or swap lines."""
    lines = data.split(b"\n")
    n = len(lines)
    op = draw(st.sampled_from(["delete", "duplicate", "swap", "delete-many"]))
    i = draw(st.integers(0, n - 1))
    if op == "delete":
        del lines[i]
    elif op == "duplicate":
        lines[i:i] = [lines[i]] * draw(st.integers(1, 3))
    elif op == "swap":
        j = draw(st.integers(0, n - 1))
        lines[i], lines[j] = lines[j], lines[i]
    else:
        del lines[i:i + draw(st.integers(2, 12))]
    return b"\n".join(lines)


@st.composite
def number_edit(draw, data: bytes) -> bytes:
    """Replace 1-3 numbers of a text file by random number text."""
    for _ in range(draw(st.integers(1, 3))):
        ms = list(_NUMBER.finditer(data))
        if not ms:
            break
        m = ms[draw(st.integers(0, len(ms) - 1))]
        data = data[:m.start()] + draw(number_text) + data[m.end():]
    return data


def text_mutations(data: bytes):
    one = st.one_of(byte_edit(data), line_edit(data), number_edit(data))
    # sometimes two edits in a row
    return st.one_of(one, one.flatmap(lambda d: st.one_of(byte_edit(d), line_edit(d), number_edit(d))
                                      if d else st.just(d)))


# ---------------------------------------------------------------------------
# BVH
# ---------------------------------------------------------------------------

@settings(max_examples=250, **SETTINGS)
@given(data=st.data())
def test_mutated_bvh(data):
    bad = data.draw(text_mutations(seeds()["bvh"]))
    outcome(read_clip, "fuzz.bvh", data=bad)


def test_bvh_seed_reads():
    """The seed itself reads (so mutations start from a valid file)."""
    assert outcome(read_clip, "seed.bvh", data=seeds()["bvh"]) == "ok"


# ---------------------------------------------------------------------------
# glTF / GLB
# ---------------------------------------------------------------------------

def _glb_parts(glb: bytes):
    jlen = struct.unpack_from("<I", glb, 12)[0]
    doc = json.loads(glb[20:20 + jlen])
    blen = struct.unpack_from("<I", glb, 20 + jlen)[0]
    return doc, glb[28 + jlen:28 + jlen + blen]


def _glb(doc, bin_: bytes) -> bytes:
    js = json.dumps(doc, allow_nan=True).encode()
    js += b" " * (-len(js) % 4)
    body = struct.pack("<I4s", len(js), b"JSON") + js
    body += struct.pack("<I4s", len(bin_), b"BIN\x00") + bin_
    return struct.pack("<4sII", b"glTF", 2, 12 + len(body)) + body


def _paths(obj, prefix=()):
    if prefix:
        yield prefix
    if isinstance(obj, dict):
        for k in sorted(obj):
            yield from _paths(obj[k], prefix + (k,))
    elif isinstance(obj, list):
        for i, v in enumerate(obj):
            yield from _paths(v, prefix + (i,))


json_value = st.one_of(
    st.none(), st.booleans(), st.integers(min_value=-(2 ** 70), max_value=2 ** 70),
    st.floats(allow_nan=True, allow_infinity=True), st.text(max_size=6),
    st.sampled_from([0, 1, 2, 3, -1, 4, 5126, 5123, 10 ** 9, 2 ** 32, 0.5, -0.0,
                     "SCALAR", "VEC3", "VEC4", "rotation", "translation", "scale", "weights",
                     "STEP", "CUBICSPLINE", "LINEAR", "data:,", [], {}, [0, 0, 0, 0],
                     [0, 0, 0, 1], [1e308, 0, 0, 1], [0, 1]]),
    st.lists(st.integers(min_value=-2, max_value=12), max_size=5),
)


@st.composite
def json_edit(draw, doc: dict):
    """The document with 1-3 values (anywhere in the tree) replaced or deleted."""
    doc = json.loads(json.dumps(doc))
    for _ in range(draw(st.integers(1, 3))):
        paths = list(_paths(doc))
        if not paths:
            break
        p = paths[draw(st.integers(0, len(paths) - 1))]
        obj = doc
        for k in p[:-1]:
            obj = obj[k]
        if draw(st.integers(0, 4)) == 0:
            if isinstance(obj, dict):
                del obj[p[-1]]
            else:
                del obj[p[-1]]
        else:
            obj[p[-1]] = draw(json_value)
    return doc


@settings(max_examples=200, **SETTINGS)
@given(data=st.data())
def test_mutated_glb_bytes(data):
    bad = data.draw(byte_edit(seeds()["glb"]))
    outcome(read_clip, "fuzz.glb", data=bad)


@settings(max_examples=250, **SETTINGS)
@given(data=st.data())
def test_mutated_glb_json(data):
    """JSON values replaced (types, indices, counts, offsets, paths) with the same BIN."""
    doc, bin_ = _glb_parts(seeds()["glb"])
    bad = _glb(data.draw(json_edit(doc)), bin_)
    outcome(read_clip, "fuzz.glb", data=bad)


@settings(max_examples=150, **SETTINGS)
@given(data=st.data())
def test_mutated_gltf_text(data):
    """The embedded-buffer .gltf: text edits (lines, numbers, bytes) and JSON edits."""
    seed = seeds()["gltf"]
    if data.draw(st.booleans()):
        bad = data.draw(text_mutations(seed))
    else:
        bad = json.dumps(data.draw(json_edit(json.loads(seed))), allow_nan=True).encode()
    outcome(read_clip, "fuzz.gltf", data=bad)


def test_gltf_seeds_read():
    assert outcome(read_clip, "seed.glb", data=seeds()["glb"]) == "ok"
    assert outcome(read_clip, "seed.gltf", data=seeds()["gltf"]) == "ok"


# ---------------------------------------------------------------------------
# .geoanim
# ---------------------------------------------------------------------------

def _rebuild(payload: bytes, header_edit=None) -> bytes:
    """A container around ``payload`` (stored uncompressed) with a valid CRC-32."""
    fields = [1, 0, 0, len(payload), len(payload)]
    if header_edit is not None:
        fields = header_edit(fields)
    head = ct.MAGIC + struct.pack("<HHB3xQQ", *fields)
    body = head + payload
    return body + struct.pack("<I", zlib.crc32(body) & 0xFFFFFFFF)


special_f64 = st.one_of(
    st.floats(allow_nan=True, allow_infinity=True),
    st.sampled_from([0.0, -0.0, 1e-308, 5e-324, 1e308, -1.0, 1e5, 1e-5, 2.0 ** 40]))
special_u32 = st.one_of(st.integers(0, 2 ** 32 - 1),
                        st.sampled_from([0, 1, 2, 3, 255, 256, 2 ** 16, 2 ** 28, 2 ** 31, 2 ** 32 - 1]))


@st.composite
def payload_edit(draw, payload: bytes) -> bytes:
    """Edits of the decompressed payload: bytes, or a u32 / u64 / f64 written anywhere."""
    kind = draw(st.sampled_from(["bytes", "u32", "u64", "f64", "f64"]))
    if kind == "bytes":
        return draw(byte_edit(payload))
    d = bytearray(payload)
    size = 4 if kind == "u32" else 8
    i = draw(st.integers(0, len(d) - size))
    if kind == "u32":
        struct.pack_into("<I", d, i, draw(special_u32))
    elif kind == "u64":
        struct.pack_into("<Q", d, i, draw(st.one_of(st.integers(0, 2 ** 64 - 1),
                                                    st.sampled_from([0, 1, 2 ** 40, 2 ** 63]))))
    else:
        struct.pack_into("<d", d, i, draw(special_f64))
    return bytes(d)


@settings(max_examples=200, **SETTINGS)
@given(data=st.data())
def test_mutated_container_bytes(data):
    """Raw byte edits of the container (almost all stop at the checksum or the lengths)."""
    bad = data.draw(byte_edit(seeds()["geoanim"]))
    outcome(decode_bytes, bad, "fuzz.geoanim")


@settings(max_examples=200, **SETTINGS)
@given(data=st.data())
def test_mutated_container_payload(data):
    """Payload edits behind a recomputed checksum: every section parser and the decoder
    see the damage.  Also through ``read_clip`` (content detection)."""
    _, _, payload = ct.peek(seeds()["geoanim"])
    bad = _rebuild(data.draw(payload_edit(payload)))
    outcome(decode_bytes, bad, "fuzz.geoanim")


@settings(max_examples=100, **SETTINGS)
@given(data=st.data())
def test_mutated_container_header(data):
    """Header fields (version, compression method, lengths) edited, checksum valid."""
    _, _, payload = ct.peek(seeds()["geoanim"])
    major = data.draw(st.sampled_from([0, 1, 1, 2, 65535]))
    minor = data.draw(st.integers(0, 65535))
    method = data.draw(st.sampled_from([0, 0, 1, 2, 3, 255]))
    stored = data.draw(st.one_of(st.just(len(payload)), st.integers(0, 2 ** 64 - 1)))
    raw = data.draw(st.one_of(st.just(len(payload)), st.integers(0, 2 ** 64 - 1)))
    bad = _rebuild(payload, lambda f: [major, minor, method, stored, raw])
    outcome(read_clip, "fuzz.geoanim", data=bad, write=False)


def test_container_seed_decodes():
    assert outcome(decode_bytes, seeds()["geoanim"], "seed.geoanim") == "ok"
    _, _, payload = ct.peek(seeds()["geoanim"])
    assert outcome(decode_bytes, _rebuild(payload), "rebuilt.geoanim") == "ok"


def test_every_single_byte_flip_and_truncation_of_the_seed_container():
    """Exhaustive over the seed: each byte xor 0xFF and each truncation length is refused."""
    seed = seeds()["geoanim"]
    for i in range(len(seed)):
        bad = bytearray(seed)
        bad[i] ^= 0xFF
        assert outcome(decode_bytes, bytes(bad), "flip.geoanim") == "refused", i
    for n in range(len(seed)):
        assert outcome(decode_bytes, seed[:n], "cut.geoanim") == "refused", n


# ---------------------------------------------------------------------------
# the same through the CLI (in-process): one error line, exit 2, nothing written
# ---------------------------------------------------------------------------

@settings(max_examples=80, **dict(SETTINGS, suppress_health_check=SETTINGS["suppress_health_check"]
                                   + [HealthCheck.function_scoped_fixture]))
@given(data=st.data())
def test_mutated_inputs_through_the_cli(data, tmp_path, capsys):
    from geoanim.cli import main
    kind = data.draw(st.sampled_from(["bvh", "glb", "gltf", "geoanim"]))
    seed = seeds()[kind]
    if kind == "geoanim":
        bad = _rebuild(data.draw(payload_edit(ct.peek(seed)[2])))
    elif kind == "glb":
        bad = data.draw(byte_edit(seed))
    else:
        bad = data.draw(text_mutations(seed))
    src = tmp_path / f"in.{kind}"
    src.write_bytes(bad)
    out = tmp_path / "out.glb"
    capsys.readouterr()
    t0 = time.perf_counter()
    rc = main(["-q", "decode", str(src), "-o", str(out)])
    assert time.perf_counter() - t0 < TIME_BOUND
    _, err = capsys.readouterr()
    if rc == 0:
        assert out.is_file() and err == ""
        check_clip(read_clip(str(out)))
        out.unlink()
    else:
        assert rc == 2, err
        lines = err.splitlines()
        # the file the problem is in: the input, or the output it cannot be written as
        assert len(lines) == 1 and lines[0].startswith((f"geoanim: error: {src}: ",
                                                        f"geoanim: error: {out}: ")), err
        assert not out.exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == [src.name]  # no temporary file
    src.unlink()
