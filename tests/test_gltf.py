"""glTF 2.0 / GLB reading and writing (geoanim.io.gltf).

Checks against the corpus models (every model reads, .gltf == .glb, write-back
into the same model reproduces the keys), against small glTF files built here
with known keys (LINEAR / STEP / CUBICSPLINE, normalized-integer quaternions,
hierarchy rules), and the Khronos glTF-Validator on everything we write.
"""

from __future__ import annotations

import base64
import json
import pathlib
import struct

import numpy as np
import pytest
from scipy.interpolate import CubicHermiteSpline
from scipy.spatial.transform import Rotation, Slerp

from conftest import corpus_dir, corpus_files
from geoanim import __version__
from geoanim.core import quaternion as qm
from geoanim.clip import Clip, Skeleton
from geoanim.errors import GeoanimError
from geoanim.io.formats import read_clip
from geoanim.io.gltf import DEFAULT_FPS, read_gltf
from geoanim.io.gltf_write import write_gltf

import validator

MODELS = corpus_files("gltf", "*.gltf", "*.glb")


# ---------------------------------------------------------------------------
# a small glTF builder (hand JSON + bytes), independent of geoanim.io.gltf
# ---------------------------------------------------------------------------

class Builder:
    """Build a glTF document with one binary buffer."""

    def __init__(self):
        self.doc = {"asset": {"version": "2.0"}, "nodes": [], "accessors": [], "bufferViews": [],
                    "animations": []}
        self.bin = bytearray()

    def node(self, **fields) -> int:
        self.doc["nodes"].append(fields)
        return len(self.doc["nodes"]) - 1

    def accessor(self, arr, ctype=5126, atype=None, normalized=False, minmax=False) -> int:
        dt = {5120: "<i1", 5121: "<u1", 5122: "<i2", 5123: "<u2", 5125: "<u4", 5126: "<f4"}[ctype]
        arr = np.asarray(arr)
        if arr.ndim == 1:
            arr = arr[:, None]
        atype = atype or {1: "SCALAR", 3: "VEC3", 4: "VEC4"}[arr.shape[1]]
        raw = np.ascontiguousarray(arr.astype(dt)).tobytes()
        self.bin += b"\x00" * (-len(self.bin) % 4)
        self.doc["bufferViews"].append({"buffer": 0, "byteOffset": len(self.bin), "byteLength": len(raw)})
        self.bin += raw
        acc = {"bufferView": len(self.doc["bufferViews"]) - 1, "componentType": ctype,
               "count": int(arr.shape[0]), "type": atype}
        if normalized:
            acc["normalized"] = True
        if minmax:
            a32 = arr.astype(dt).astype(np.float64)
            acc["min"] = [float(x) for x in np.nan_to_num(np.nanmin(a32, axis=0))]
            acc["max"] = [float(x) for x in np.nan_to_num(np.nanmax(a32, axis=0))]
        self.doc["accessors"].append(acc)
        return len(self.doc["accessors"]) - 1

    def animation(self, channels, name=None) -> int:
        """channels: [(node, path, times, values, interpolation[, ctype, normalized])]."""
        anim = {"channels": [], "samplers": []}
        if name is not None:
            anim["name"] = name
        for ch in channels:
            node, path, times, values, interp = ch[:5]
            ctype = ch[5] if len(ch) > 5 else 5126
            norm = ch[6] if len(ch) > 6 else False
            i = self.accessor(np.asarray(times, dtype=np.float64), minmax=True)
            o = self.accessor(values, ctype=ctype, normalized=norm)
            anim["samplers"].append({"input": i, "output": o, "interpolation": interp})
            anim["channels"].append({"sampler": len(anim["samplers"]) - 1,
                                     "target": {"node": node, "path": path}})
        self.doc["animations"].append(anim)
        return len(self.doc["animations"]) - 1

    def skin(self, joints, skeleton=None) -> int:
        sk = {"joints": list(joints)}
        if skeleton is not None:
            sk["skeleton"] = skeleton
        self.doc.setdefault("skins", []).append(sk)
        return len(self.doc["skins"]) - 1

    def _finish_doc(self, uri):
        doc = json.loads(json.dumps(self.doc))
        if not doc["animations"]:
            del doc["animations"]
        if self.bin:
            buf = {"byteLength": len(self.bin)}
            if uri is not None:
                buf["uri"] = uri
            doc["buffers"] = [buf]
        return doc

    def gltf(self) -> bytes:
        uri = "data:application/octet-stream;base64," + base64.b64encode(bytes(self.bin)).decode()
        return json.dumps(self._finish_doc(uri)).encode()

    def glb(self) -> bytes:
        js = json.dumps(self._finish_doc(None)).encode()
        js += b" " * (-len(js) % 4)
        body = struct.pack("<I4s", len(js), b"JSON") + js
        binp = bytes(self.bin) + b"\x00" * (-len(self.bin) % 4)
        if binp:
            body += struct.pack("<I4s", len(binp), b"BIN\x00") + binp
        return struct.pack("<4sII", b"glTF", 2, 12 + len(body)) + body


def xyzw(q_wxyz):
    return np.asarray(q_wxyz)[..., [1, 2, 3, 0]]


def random_quats(n, seed=0):
    return Rotation.random(n, random_state=seed).as_quat()  # xyzw


def deg(a, b):
    return np.degrees(qm.angle(np.asarray(a), np.asarray(b)))


# ---------------------------------------------------------------------------
# an independent reader of the raw keys of float animation samplers
# ---------------------------------------------------------------------------

def raw_channels(path: pathlib.Path, anim_index=0):
    """{(node, path): (times, values, interpolation)} straight from the file bytes
    (float accessors only, values as stored: rotations xyzw, CUBICSPLINE: the
    middle element of each key triple)."""
    data = path.read_bytes()
    bins = {}
    if data[:4] == b"glTF":
        jlen = struct.unpack_from("<I", data, 12)[0]
        doc = json.loads(data[20:20 + jlen])
        if len(data) > 20 + jlen:
            blen = struct.unpack_from("<I", data, 20 + jlen)[0]
            bins[0] = data[28 + jlen:28 + jlen + blen]
    else:
        doc = json.loads(data)
    for i, b in enumerate(doc.get("buffers", [])):
        uri = b.get("uri")
        if uri is None:
            continue
        if uri.startswith("data:"):
            bins[i] = base64.b64decode(uri.split(",", 1)[1])
        else:
            bins[i] = (path.parent / uri).read_bytes()

    def acc(k):
        a = doc["accessors"][k]
        assert a["componentType"] == 5126
        bv = doc["bufferViews"][a["bufferView"]]
        n = {"SCALAR": 1, "VEC3": 3, "VEC4": 4}[a["type"]]
        start = bv.get("byteOffset", 0) + a.get("byteOffset", 0)
        stride = bv.get("byteStride", 4 * n)
        buf = bins[bv["buffer"]]
        out = np.array([np.frombuffer(buf, "<f4", n, start + i * stride) for i in range(a["count"])])
        return out.astype(np.float64)

    anim = doc["animations"][anim_index]
    out = {}
    for ch in anim["channels"]:
        s = anim["samplers"][ch["sampler"]]
        interp = s.get("interpolation", "LINEAR")
        t = acc(s["input"])[:, 0]
        v = acc(s["output"])
        if interp == "CUBICSPLINE":
            v = v.reshape(len(t), 3, -1)[:, 1]
        out[(ch["target"]["node"], ch["target"]["path"])] = (t, v, interp)
    return out


# ---------------------------------------------------------------------------
# corpus
# ---------------------------------------------------------------------------

@pytest.mark.parametrize("path", MODELS, ids=lambda p: p.name + "-" + p.parent.name)
def test_corpus_model_reads(path):
    corpus_dir("gltf")
    clip = read_clip(str(path))
    sk = clip.skeleton
    assert clip.source_format == "gltf"
    assert clip.frames >= 2 and clip.fps > 0
    assert np.all(sk.parents < np.arange(sk.joints))
    assert len(sk.gltf_nodes) == sk.joints == len(set(sk.gltf_nodes))
    assert np.allclose(np.linalg.norm(clip.rotations, axis=-1), 1.0)
    assert np.all(np.sum(clip.rotations[1:] * clip.rotations[:-1], axis=-1) >= 0)
    assert clip.animated_rotation.any() or clip.animated_translation.any() or clip.animated_scale.any()
    assert clip.extra["gltf_animation_index"] == 0
    assert clip.extra["gltf_time_offset"] >= 0
    # every joint of the chosen skin is in the skeleton, with its node parent
    doc_nodes = _doc(path)["nodes"]
    parent = {c: n for n, nd in enumerate(doc_nodes) for c in nd.get("children", [])}
    for j, n in enumerate(sk.gltf_nodes):
        if sk.parents[j] >= 0:
            assert parent[n] == sk.gltf_nodes[sk.parents[j]]
    skin = clip.extra["gltf_skin"]
    if skin is not None:
        assert set(_doc(path)["skins"][skin]["joints"]) <= set(sk.gltf_nodes)
    # the frame grid covers the keys
    keys = np.concatenate([c["times"] for c in clip.extra["gltf_channels"]])
    assert clip.extra["gltf_time_offset"] == pytest.approx(keys.min())
    assert clip.duration >= keys.max() - keys.min() - 1e-6


def _doc(path):
    data = pathlib.Path(path).read_bytes()
    if data[:4] == b"glTF":
        return json.loads(data[20:20 + struct.unpack_from("<I", data, 12)[0]])
    return json.loads(data)


def _variants():
    groups = {}
    for p in MODELS:
        groups.setdefault(p.parent.parent, []).append(p)
    return [sorted(v) for v in groups.values() if len(v) > 1]


@pytest.mark.parametrize("paths", _variants(), ids=lambda v: v[0].parent.parent.name)
def test_gltf_and_glb_give_the_same_clip(paths):
    corpus_dir("gltf")
    clips = [read_clip(str(p)) for p in paths]
    a = clips[0]
    for b in clips[1:]:
        assert b.skeleton.names == a.skeleton.names
        assert b.skeleton.gltf_nodes == a.skeleton.gltf_nodes
        assert np.array_equal(b.skeleton.parents, a.skeleton.parents)
        assert b.fps == a.fps and b.frames == a.frames
        # the JSON of the variants may print node matrices differently: last-bit differences
        np.testing.assert_allclose(b.rotations, a.rotations, rtol=0, atol=1e-12)
        np.testing.assert_allclose(b.translations, a.translations, rtol=1e-12, atol=1e-12)
        assert (a.scales is None) == (b.scales is None)
        if a.scales is not None:
            np.testing.assert_allclose(b.scales, a.scales, rtol=1e-12, atol=1e-12)


def test_interpolation_test_all_animations():
    """InterpolationTest: no skin, 9 one-channel animations (STEP/LINEAR/CUBICSPLINE)."""
    d = corpus_dir("gltf")
    path = next(iter(d.rglob("InterpolationTest.glb")), None)
    if path is None:
        pytest.skip("InterpolationTest.glb not in the corpus")
    names = [a["name"] for a in _doc(path)["animations"]]
    for i, name in enumerate(names):
        clip = read_clip(str(path), animation=name)
        assert clip.name == name and clip.extra["gltf_animation_index"] == i
        assert clip.joints >= 1
        raw = raw_channels(path, i)
        (node, p), (t, v, interp) = next(iter(raw.items()))
        j = clip.skeleton.gltf_nodes.index(node)
        # every key lies on a frame and is reproduced there
        f = np.round((t - clip.extra["gltf_time_offset"]) * clip.fps).astype(int)
        np.testing.assert_allclose(f / clip.fps + clip.extra["gltf_time_offset"], t, atol=1e-6)
        if p == "rotation":
            assert np.max(deg(clip.rotations[f, j], qm.normalize(v[:, [3, 0, 1, 2]]))) < 1e-6
        else:
            got = clip.translations if p == "translation" else clip.scales
            np.testing.assert_allclose(got[f, j], v, atol=1e-6)
        if interp == "CUBICSPLINE":
            assert clip.fps >= DEFAULT_FPS  # the curve between keys is sampled densely
        # written back into the model: that animation replaced (by name), the others kept
        out = write_gltf(clip, base=str(path))
        doc = _doc_bytes(out)
        assert [a["name"] for a in doc["animations"]] == names
        back = read_gltf(out, "w", animation=name)
        assert back.frames == clip.frames
        assert np.max(deg(back.rotations, clip.rotations)) < 1e-5
        np.testing.assert_allclose(back.scales_or_ones(), clip.scales_or_ones(), atol=1e-6)
        np.testing.assert_allclose(back.translations, clip.translations, atol=1e-6)
        other = (i + 1) % len(names)
        before, after = read_gltf(path.read_bytes(), "o", animation=other), read_gltf(out, "w", animation=other)
        np.testing.assert_array_equal(before.rotations, after.rotations)
        np.testing.assert_array_equal(before.scales_or_ones(), after.scales_or_ones())


# ---------------------------------------------------------------------------
# write back into the same model
# ---------------------------------------------------------------------------

@pytest.fixture(scope="module")
def written():
    """{(model path, mode, binary): (clip, bytes)} for every corpus model."""
    corpus_dir("gltf")
    out = {}
    for p in MODELS:
        clip = read_clip(str(p))
        for binary in (True, False):
            out[(p, "skeleton", binary)] = (clip, write_gltf(clip, binary=binary))
            out[(p, "base", binary)] = (clip, write_gltf(clip, binary=binary, base=str(p)))
    return out


@pytest.mark.parametrize("path", MODELS, ids=lambda p: p.name + "-" + p.parent.name)
@pytest.mark.parametrize("binary", [True, False], ids=["glb", "gltf"])
def test_write_back_into_base_reproduces_keys(path, binary, written):
    clip, data = written[(path, "base", binary)]
    assert data[:4] == b"glTF" if binary else data.lstrip()[:1] == b"{"
    back = read_gltf(data, "written", base_dir=None)
    assert back.skeleton.gltf_nodes == clip.skeleton.gltf_nodes
    assert back.name == clip.name
    assert back.extra["gltf_time_offset"] == pytest.approx(clip.extra["gltf_time_offset"], abs=1e-6)
    raw = raw_channels(path, clip.extra["gltf_animation_index"])
    off = back.extra["gltf_time_offset"]
    checked = 0
    for (node, p), (t, v, interp) in raw.items():
        if node not in clip.skeleton.gltf_nodes:
            continue
        j = clip.skeleton.gltf_nodes.index(node)
        f = np.round((t - off) * back.fps).astype(int)
        # the keys are on the frame grid of the written file ...
        np.testing.assert_allclose(f / back.fps + off, t, atol=2e-6)
        if p == "rotation":
            # ... and every joint's local rotation is reproduced at the key times
            err = deg(back.rotations[f, j], qm.normalize(v[:, [3, 0, 1, 2]]))
            assert np.max(err) < 1e-5, (node, float(np.max(err)))
            checked += 1
        elif p == "translation":
            np.testing.assert_allclose(back.translations[f, j], v, rtol=1e-6, atol=1e-6)
        else:
            np.testing.assert_allclose(back.scales_or_ones()[f, j], v, rtol=1e-6, atol=1e-6)
    assert checked or not any(p == "rotation" for _, p in raw)
    # and the whole resampled clip comes back
    assert back.frames == clip.frames
    assert np.max(deg(back.rotations, clip.rotations)) < 1e-5


def test_written_files_pass_the_validator(written):
    keys = sorted(written, key=lambda k: (str(k[0]), k[1], k[2]))
    reports = validator.validate_many([written[k][1] for k in keys],
                                      [f"{k[0].name}-{k[1]}.{'glb' if k[2] else 'gltf'}" for k in keys])
    bad = {f"{k[0].name} {k[1]} {'glb' if k[2] else 'gltf'}": validator.errors(r)
           for k, r in zip(keys, reports) if r["issues"]["numErrors"]}
    assert not bad, bad
    for k, r in zip(keys, reports):
        assert r["info"]["version"] == "2.0"
        if k[1] == "skeleton":
            assert r["issues"]["numWarnings"] == 0, (k, r["issues"]["messages"][:5])
            assert r["info"]["animationCount"] == 1


def test_write_into_base_keeps_the_model_and_does_not_grow(written):
    for (p, mode, binary), (clip, data) in written.items():
        if mode != "base":
            continue
        src = _doc(p)
        out = _doc_bytes(data)
        for key in ("meshes", "skins", "materials", "textures", "images", "nodes", "animations"):
            assert len(out.get(key, [])) == len(src.get(key, [])), (p.name, key)
        assert out["asset"]["generator"] == f"geoanim {__version__}"
        assert len(out.get("buffers", [])) <= 1
        if binary and p.suffix == ".glb":
            # replaced samplers' data dropped: not much larger than the source
            assert len(data) <= 1.1 * p.stat().st_size + 4096, (p.name, len(data), p.stat().st_size)


def _doc_bytes(data):
    if data[:4] == b"glTF":
        return json.loads(data[20:20 + struct.unpack_from("<I", data, 12)[0]])
    return json.loads(data)


def test_write_is_deterministic(written):
    (p, mode, binary), (clip, data) = next(iter(written.items()))
    assert write_gltf(clip, binary=binary, base=str(p) if mode == "base" else None) == data
    assert b"geoanim " + __version__.encode() in data


# ---------------------------------------------------------------------------
# hand-built files with known keys
# ---------------------------------------------------------------------------

def _one_joint(channels, **node):
    b = Builder()
    b.node(name="J", **node)
    b.animation(channels, name="A")
    return b


@pytest.mark.parametrize("container", ["glb", "gltf"])
def test_linear_rotation_is_slerp(container):
    times = np.array([0.1, 0.35, 0.9, 1.3])
    q = random_quats(4, seed=1)
    b = _one_joint([(0, "rotation", times, q, "LINEAR")])
    data = b.glb() if container == "glb" else b.gltf()
    clip = read_gltf(data, "t", fps=25)
    assert clip.fps == 25 and clip.extra["gltf_time_offset"] == pytest.approx(0.1)
    t32 = times.astype(np.float32).astype(np.float64)
    t = np.clip(clip.times + clip.extra["gltf_time_offset"], t32[0], t32[-1])
    q32 = q.astype(np.float32).astype(np.float64)
    ref = Slerp(t32, Rotation.from_quat(q32))(t).as_quat()
    assert np.max(deg(clip.rotations[:, 0], ref[:, [3, 0, 1, 2]])) < 1e-4
    assert clip.frames == int(np.ceil(1.2 * 25 - 1e-6)) + 1
    assert clip.scales is None
    assert clip.animated_rotation.tolist() == [True] and not clip.animated_translation[0]


def test_linear_and_step_translation_and_defaults():
    times = np.array([0.0, 0.4, 1.0])
    v = np.array([[0, 0, 0], [1, 2, 3], [-1, 0, 5]], dtype=float)
    b = Builder()
    b.node(name="A", children=[1])
    b.node(name="B", translation=[0, 1, 0])
    b.animation([(0, "translation", times, v, "LINEAR"), (1, "translation", times, v, "STEP")])
    clip = read_gltf(b.glb(), "t")  # keys on a 0.2 s grid: its rate (STEP is exact on key frames)
    assert clip.fps == 5.0 and clip.frames == 6
    t = clip.times
    lin = np.stack([np.interp(t, times, v[:, k]) for k in range(3)], axis=1)
    np.testing.assert_allclose(clip.translations[:, 0], lin, atol=1e-6)
    step = v[np.searchsorted(times, t + 1e-9, side="right") - 1]
    np.testing.assert_allclose(clip.translations[:, 1], step, atol=1e-6)


def test_cubicspline_translation_and_rotation():
    times = np.array([0.0, 0.5, 1.25])
    K = len(times)
    rng = np.random.default_rng(3)
    vals = rng.normal(size=(K, 3))
    tang = rng.normal(size=(K, 3))
    # glTF layout per key: in-tangent, value, out-tangent; equal in/out tangents so
    # that scipy's CubicHermiteSpline (one derivative per knot) is the reference
    out = np.stack([tang, vals, tang], axis=1).reshape(3 * K, 3)
    q = random_quats(K, seed=4)
    q[1:] *= np.sign(np.sum(q[1:] * q[:-1], axis=1))[:, None]
    qt = rng.normal(scale=0.3, size=(K, 4))
    qout = np.stack([qt, q, qt], axis=1).reshape(3 * K, 4)
    b = _one_joint([(0, "translation", times, out, "CUBICSPLINE"),
                    (0, "rotation", times, qout, "CUBICSPLINE")])
    clip = read_gltf(b.glb(), "t", fps=40)
    t = clip.times
    t32 = times.astype(np.float32).astype(np.float64)
    ref = CubicHermiteSpline(t32, vals.astype(np.float32), tang.astype(np.float32))(np.clip(t, 0, t32[-1]))
    np.testing.assert_allclose(clip.translations[:, 0], ref, atol=1e-5)
    refq = CubicHermiteSpline(t32, q.astype(np.float32), qt.astype(np.float32))(np.clip(t, 0, t32[-1]))
    refq = refq / np.linalg.norm(refq, axis=1, keepdims=True)
    assert np.max(deg(clip.rotations[:, 0], refq[:, [3, 0, 1, 2]])) < 1e-4


def test_cubicspline_different_in_and_out_tangents():
    """Hand-computed Hermite value with the out-tangent of key 0 and the in-tangent of key 1."""
    times = np.array([0.0, 2.0])
    a = np.array([[9.0, 9, 9], [1, 0, 0]])      # in-tangents
    v = np.array([[0.0, 0, 0], [1, 1, 1]])      # values
    bt = np.array([[0.0, 3, 0], [9, 9, 9]])     # out-tangents
    out = np.stack([a, v, bt], axis=1).reshape(6, 3)
    clip = read_gltf(_one_joint([(0, "translation", times, out, "CUBICSPLINE")]).glb(), "t", fps=4)
    s = 0.25 / 2.0  # frame 1 at t = 0.25
    dt = 2.0
    h00, h10, h01, h11 = 2 * s**3 - 3 * s**2 + 1, s**3 - 2 * s**2 + s, -2 * s**3 + 3 * s**2, s**3 - s**2
    expect = h00 * v[0] + h10 * dt * bt[0] + h01 * v[1] + h11 * dt * a[1]
    np.testing.assert_allclose(clip.translations[1, 0], expect, atol=1e-6)


@pytest.mark.parametrize("ctype,div", [(5120, 127.0), (5122, 32767.0), (5121, 255.0), (5123, 65535.0)],
                         ids=["byte", "short", "ubyte", "ushort"])
def test_normalized_integer_quaternions(ctype, div):
    times = np.array([0.0, 1.0, 2.0])
    if ctype in (5121, 5123):  # unsigned: only non-negative components
        q = np.abs(random_quats(3, seed=5))
        q /= np.linalg.norm(q, axis=1, keepdims=True)
    else:
        q = random_quats(3, seed=5)
    ints = np.round(q * div)
    b = _one_joint([(0, "rotation", times, ints, "LINEAR", ctype, True)])
    clip = read_gltf(b.glb(), "t")
    assert clip.fps == 1.0 and clip.frames == 3  # keys on a 1 s grid: their own rate
    dec = np.maximum(ints / div, -1.0)  # the spec's decode formula
    dec /= np.linalg.norm(dec, axis=1, keepdims=True)
    assert np.max(deg(clip.rotations[:, 0], dec[:, [3, 0, 1, 2]])) < 1e-9
    # decoding as if not normalized would be far off
    assert np.max(deg(clip.rotations[:, 0], q[:, [3, 0, 1, 2]])) < 1.0


def test_byte_minus_128_decodes_to_minus_one():
    times = np.array([0.0, 1.0])
    ints = np.array([[-128, 0, 0, 127], [0, 0, 0, 127]])  # xyzw
    clip = read_gltf(_one_joint([(0, "rotation", times, ints, "STEP", 5120, True)]).glb(), "t")
    expect = np.array([1.0, -1.0, 0, 0]) / np.sqrt(2)  # wxyz of max(-128/127, -1) = -1
    assert np.max(deg(clip.rotations[0, 0], expect)) < 1e-9


def test_uniform_keys_detection_and_time_offset():
    # keys on a 1/24 s grid with uneven gaps, starting at 0.5 s
    k = np.array([0, 3, 4, 9, 12])
    times = 0.5 + k / 24
    v = np.column_stack([k, k * 2.0, -k])
    clip = read_gltf(_one_joint([(0, "translation", times, v, "LINEAR")]).glb(), "t")
    assert clip.fps == 24.0 and clip.frames == 13
    assert clip.extra["gltf_uniform_keys"] and clip.extra["gltf_time_offset"] == pytest.approx(0.5)
    np.testing.assert_allclose(clip.translations[k, 0], v, atol=1e-5)
    # an explicit fps overrides
    clip = read_gltf(_one_joint([(0, "translation", times, v, "LINEAR")]).glb(), "t", fps=10)
    assert clip.fps == 10 and clip.frames == int(np.ceil(0.5 * 10 - 1e-6)) + 1


def test_node_matrix_is_decomposed():
    R = Rotation.from_euler("xyz", [30, -20, 75], degrees=True)
    s = np.array([2.0, 0.5, 1.5])
    t = np.array([1.0, -2.0, 3.0])
    M = np.eye(4)
    M[:3, :3] = R.as_matrix() * s
    M[:3, 3] = t
    b = Builder()
    b.node(name="root", children=[1], matrix=[float(x) for x in M.T.reshape(-1)])
    b.node(name="child", translation=[0, 1, 0])
    b.animation([(1, "rotation", [0.0, 1.0], random_quats(2, 6), "LINEAR")])
    clip = read_gltf(b.glb(), "t")
    sk = clip.skeleton
    assert sk.names == ["root", "child"]
    np.testing.assert_allclose(sk.offsets[0], t, atol=1e-9)
    np.testing.assert_allclose(sk.rest_scales[0], s, atol=1e-9)
    assert deg(sk.rest_rotations[0], qm.from_scipy(R)) < 1e-7
    assert clip.scales is not None  # a rest scale is not 1


def test_skin_joints_unsorted_ancestors_and_extra_channels(capsys):
    b = Builder()
    # 0 armature (animated) -> 1 hips -> 2 spine -> 3 head ; 4 prop (animated, not a joint)
    b.node(name="armature", children=[1])
    b.node(name="hips", children=[2], translation=[0, 1, 0])
    b.node(name="spine", children=[3], translation=[0, 0.5, 0])
    b.node(name="head", translation=[0, 0.4, 0])
    b.node(name="prop")
    b.skin([3, 1, 2])  # not topologically sorted
    q = random_quats(2, 7)
    b.animation([(3, "rotation", [0, 1], q, "LINEAR"),
                 (0, "translation", [0, 1], [[0, 0, 0], [0, 0, 5]], "LINEAR"),
                 (4, "rotation", [0, 1], q, "LINEAR")])
    clip = read_gltf(b.glb(), "t.glb")
    sk = clip.skeleton
    assert sk.names == ["armature", "hips", "spine", "head"]
    assert sk.gltf_nodes == [0, 1, 2, 3]
    assert sk.parents.tolist() == [-1, 0, 1, 2]
    assert clip.animated_translation.tolist() == [True, False, False, False]
    assert clip.animated_rotation.tolist() == [False, False, False, True]
    err = capsys.readouterr().err
    assert "outside the skeleton" in err and "t.glb" in err


def test_skin_with_non_joint_common_root_and_several_skins():
    b = Builder()
    b.node(name="root", children=[1, 2])
    b.node(name="L", translation=[1, 0, 0])
    b.node(name="R", translation=[-1, 0, 0])
    b.node(name="other")
    b.skin([3])
    b.skin([1, 2])  # the skin the animation drives most
    q = random_quats(2, 8)
    b.animation([(1, "rotation", [0, 1], q, "LINEAR"), (2, "rotation", [0, 1], q, "LINEAR")])
    clip = read_gltf(b.glb(), "t")
    assert clip.extra["gltf_skin"] == 1
    assert clip.skeleton.names == ["root", "L", "R"]  # the common root is included


def test_no_skin_reads_animated_nodes_and_ancestors():
    b = Builder()
    b.node(name="top", children=[1, 2])
    b.node(name="mid", children=[3])
    b.node(name="static")
    b.node(name="leaf")
    b.animation([(3, "scale", [0, 1], [[1, 1, 1], [2, 2, 2]], "LINEAR")])
    clip = read_gltf(b.glb(), "t")
    assert clip.skeleton.names == ["top", "mid", "leaf"]
    assert clip.scales is not None and clip.animated_scale.tolist() == [False, False, True]
    np.testing.assert_allclose(clip.scales[-1, 2], [2, 2, 2])


def test_animation_selection_by_name_and_index():
    b = Builder()
    b.node(name="J")
    b.animation([(0, "rotation", [0, 1], random_quats(2, 9), "LINEAR")], name="walk")
    b.animation([(0, "rotation", [0, 2], random_quats(2, 10), "LINEAR")], name="run")
    data = b.glb()
    assert read_gltf(data, "t").name == "walk"
    assert read_gltf(data, "t", animation="run").name == "run"
    assert read_gltf(data, "t", animation=1).name == "run"
    with pytest.raises(GeoanimError, match="walk.*run|run.*walk"):
        read_gltf(data, "t", animation="jump")
    with pytest.raises(GeoanimError, match="no animation 5"):
        read_gltf(data, "t", animation=5)


def test_external_buffer_relative_to_base_dir(tmp_path):
    b = _one_joint([(0, "rotation", [0, 1], random_quats(2, 11), "LINEAR")])
    doc = b._finish_doc("anim data.bin")
    doc["buffers"][0]["uri"] = "anim%20data.bin"
    (tmp_path / "anim data.bin").write_bytes(bytes(b.bin))
    (tmp_path / "m.gltf").write_text(json.dumps(doc))
    clip = read_clip(str(tmp_path / "m.gltf"))
    assert clip.frames == 2


# ---------------------------------------------------------------------------
# writer: skeleton-only and into a base built here
# ---------------------------------------------------------------------------

def _synthetic_clip(F=12, fps=30.0, name="wave"):
    sk = Skeleton(names=["root", "arm", "hand"], parents=[-1, 0, 1],
                  offsets=[[0, 1, 0], [0.5, 0, 0], [0.3, 0, 0]],
                  rest_rotations=qm.from_rotvec(np.array([[0, 0, 0], [0, 0, 0.2], [0.1, 0, 0]])))
    t = np.arange(F) / fps
    rv = np.stack([np.stack([0.3 * np.sin(t + j), 0.2 * t, 0.1 * np.cos(2 * t)], axis=1)
                   for j in range(3)], axis=1)
    rot = qm.from_rotvec(rv)
    tra = np.repeat(sk.offsets[None], F, axis=0)
    tra[:, 0, 2] = np.linspace(0, 1, F)
    return Clip(skeleton=sk, fps=fps, rotations=rot, translations=tra,
                animated_translation=[True, False, False], name=name)


@pytest.mark.parametrize("binary", [True, False], ids=["glb", "gltf"])
def test_skeleton_only_round_trip_and_layout(binary):
    clip = _synthetic_clip()
    data = write_gltf(clip, binary=binary)
    doc = _doc_bytes(data)
    assert [n["name"] for n in doc["nodes"]] == clip.skeleton.names
    assert doc["nodes"][0]["children"] == [1] and doc["scenes"][0]["nodes"] == [0]
    assert doc["asset"]["generator"] == f"geoanim {__version__}"
    if not binary:
        assert doc["buffers"][0]["uri"].startswith("data:application/octet-stream;base64,")
    inp = doc["accessors"][doc["animations"][0]["samplers"][0]["input"]]
    assert inp["min"] == [0.0] and inp["max"][0] == pytest.approx((clip.frames - 1) / clip.fps)
    back = read_gltf(data, "t")
    assert back.fps == pytest.approx(clip.fps) and back.frames == clip.frames
    assert back.name == "wave"
    assert np.max(deg(back.rotations, clip.rotations)) < 1e-4
    np.testing.assert_allclose(back.translations, clip.translations, atol=1e-6)
    assert back.animated_translation.tolist() == [True, False, False]
    assert deg(back.skeleton.rest_rotations, clip.skeleton.rest_rotations).max() < 1e-5
    r = validator.validate(data, "s.glb" if binary else "s.gltf")
    assert r["issues"]["numErrors"] == 0, validator.errors(r)


def test_skeleton_only_keeps_joints_without_tracks():
    clip = _synthetic_clip()
    rot = clip.rotations.copy()
    rot[:, 2] = clip.skeleton.rest_rotations[2]  # the hand does not move
    clip = clip.copy_with(rotations=rot, animated_rotation=[True, True, False])
    data = write_gltf(clip)
    doc = _doc_bytes(data)
    assert len(doc["animations"][0]["channels"]) == 3  # root rotation + translation, arm
    back = read_gltf(data, "t")
    assert back.skeleton.names == clip.skeleton.names  # kept through the skin
    assert back.animated_rotation.tolist() == [True, True, False]
    assert validator.validate(data, "k.glb")["issues"]["numErrors"] == 0


def test_write_into_base_by_joint_name_appends_or_replaces(tmp_path):
    b = Builder()
    b.node(name="root", children=[1], translation=[0, 1, 0])
    b.node(name="arm", children=[2], translation=[0.5, 0, 0])
    b.node(name="hand", translation=[0.3, 0, 0])
    b.animation([(1, "rotation", [0, 1], random_quats(2, 12), "LINEAR")], name="idle")
    base = tmp_path / "base.glb"
    base.write_bytes(b.glb())
    clip = _synthetic_clip(name="wave")
    clip.skeleton.gltf_nodes = None
    out = write_gltf(clip, base=str(base))
    doc = _doc_bytes(out)
    assert [a.get("name") for a in doc["animations"]] == ["idle", "wave"]  # appended
    back = read_gltf(out, "t", animation="wave")
    assert np.max(deg(back.rotations, clip.rotations)) < 1e-4
    assert validator.validate(out, "o.glb")["issues"]["numErrors"] == 0
    # same name: replaced, and the old samplers' data is dropped
    clip2 = clip.copy_with(name="idle")
    out2 = write_gltf(clip2, base=str(base))
    assert [a.get("name") for a in _doc_bytes(out2)["animations"]] == ["idle"]
    assert len(_doc_bytes(out2)["accessors"]) == 1 + 4  # times + 3 rotations + 1 translation
    # a joint without a node of its name
    bad = clip.copy_with(skeleton=Skeleton(names=["root", "arm", "finger"], parents=[-1, 0, 1],
                                           offsets=clip.skeleton.offsets))
    with pytest.raises(GeoanimError, match="finger"):
        write_gltf(bad, base=str(base))


def test_write_into_base_converts_animated_matrix_nodes(tmp_path):
    b = Builder()
    M = np.eye(4)
    M[:3, 3] = [1, 2, 3]
    b.node(name="root", matrix=[float(x) for x in M.T.reshape(-1)])
    b.animation([(0, "scale", [0, 1], [[1, 1, 1], [1, 1, 1]], "LINEAR")])
    base = tmp_path / "m.glb"
    base.write_bytes(b.glb())
    clip = _synthetic_clip(F=4)
    clip = Clip(skeleton=clip.skeleton.subset([0]), fps=clip.fps, rotations=clip.rotations[:, :1],
                translations=clip.translations[:, :1], animated_translation=[True], name="m")
    out = write_gltf(clip, base=str(base))
    node = _doc_bytes(out)["nodes"][0]
    assert "matrix" not in node and node["translation"] == [1.0, 2.0, 3.0]
    assert validator.validate(out, "m.glb")["issues"]["numErrors"] == 0
