"""Bad glTF / GLB input (issue 7, glTF part): a clear one-line GeoanimError, never another exception.

Cases are generated here (tmp_path); the validator's own test files in
``$GEOANIM_CORPUS/odd/gltf-validator`` are walked through ``read_clip`` and the
``geoanim info`` command.
"""

from __future__ import annotations

import json
import struct

import numpy as np
import pytest

from conftest import corpus_dir, corpus_files, run_cli
from geoanim.errors import GeoanimError
from geoanim.io.formats import read_clip
from geoanim.io.gltf import read_gltf

from test_gltf import Builder, random_quats

ODD = corpus_files("odd/gltf-validator", "*.gltf")


def base_builder():
    """root -> hips -> spine, a skin on hips/spine, one LINEAR animation."""
    b = Builder()
    b.node(name="root", children=[1])
    b.node(name="hips", children=[2], translation=[0, 1, 0])
    b.node(name="spine", translation=[0, 0.5, 0])
    b.skin([1, 2])
    b.animation([(1, "rotation", [0.0, 0.5, 1.0], random_quats(3, 1), "LINEAR"),
                 (2, "translation", [0.0, 1.0], [[0, 0.5, 0], [0, 0.6, 0]], "LINEAR")], name="A")
    return b


def glb_of(doc: dict, bin_: bytes = b"") -> bytes:
    js = json.dumps(doc).encode()
    js += b" " * (-len(js) % 4)
    body = struct.pack("<I4s", len(js), b"JSON") + js
    if bin_:
        bin_ = bin_ + b"\x00" * (-len(bin_) % 4)
        body += struct.pack("<I4s", len(bin_), b"BIN\x00") + bin_
    return struct.pack("<4sII", b"glTF", 2, 12 + len(body)) + body


def refuse(data: bytes, match: str, **kw):
    with pytest.raises(GeoanimError, match=match) as ei:
        read_gltf(data, "bad.glb", **kw)
    msg = str(ei.value)
    assert "\n" not in msg and len(msg) < 400
    return msg


def edited(edit, binary=True):
    """The base file with ``edit(doc)`` applied to its JSON (edit may return new bin bytes)."""
    b = base_builder()
    doc = b._finish_doc(None)
    new_bin = edit(doc)
    return glb_of(doc, bytes(b.bin) if new_bin is None else new_bin)


def test_the_base_file_reads():
    clip = read_gltf(edited(lambda d: None), "ok.glb")
    assert clip.skeleton.names == ["hips", "spine"]


# --- container -------------------------------------------------------------------

@pytest.mark.parametrize("data,match", [
    (b"{ this is not json", "not valid JSON"),
    (b"[1, 2, 3]", "top level is not an object"),
    (b'{"asset": {"version": "2.0"}, "nodes": [{"translation": [NaN, 0, 0]}]}', "not valid JSON"),
    (b'{"asset": {"version": "1.0"}}', "version 1.0 is not supported"),
    (b'{"nodes": []}', "asset.version is missing"),
    (b"\xff\xfe{}", "not UTF-8|not valid JSON"),
    (b"[" * 100000 + b"]" * 100000, "nested too deeply|not an object"),
])
def test_not_gltf_json(data, match):
    refuse(data, match)


def test_glb_bad_header_and_chunks():
    good = base_builder().glb()
    refuse(good[:10], "header truncated")
    refuse(b"glTF" + struct.pack("<II", 1, len(good)) + good[12:], "version 1")
    refuse(good[:-8], "truncated")
    # JSON chunk length past the end
    bad = bytearray(good)
    struct.pack_into("<I", bad, 12, len(good))
    refuse(bytes(bad), "past the end")
    # first chunk is BIN
    bad = bytearray(good)
    bad[16:20] = b"BIN\x00"
    refuse(bytes(bad), "first chunk is not JSON")
    refuse(struct.pack("<4sII", b"glTF", 2, 12), "no JSON chunk")
    refuse(struct.pack("<4sII", b"glTF", 2, 16) + b"\x00" * 4, "chunk header")


def test_buffers_missing_or_short(tmp_path):
    b = base_builder()
    doc = b._finish_doc("data.bin")
    (tmp_path / "m.gltf").write_text(json.dumps(doc))
    with pytest.raises(GeoanimError, match="external file 'data.bin' not found"):
        read_clip(str(tmp_path / "m.gltf"))
    (tmp_path / "data.bin").write_bytes(bytes(b.bin)[:-10])
    with pytest.raises(GeoanimError, match="fewer than its byteLength"):
        read_clip(str(tmp_path / "m.gltf"))
    # no folder to resolve it in (e.g. stdin)
    refuse(json.dumps(doc).encode(), "cannot be found")
    doc["buffers"][0]["uri"] = "data:application/octet-stream;base64,@@@@"
    refuse(json.dumps(doc).encode(), "not valid base64")
    doc["buffers"][0]["uri"] = "https://example.com/data.bin"
    refuse(json.dumps(doc).encode(), "scheme 'https' is not supported")
    del doc["buffers"][0]["uri"]
    refuse(json.dumps(doc).encode(), "no uri and there is no GLB binary chunk")
    # GLB whose BIN chunk is shorter than buffer 0
    refuse(edited(lambda d: b.bin[:16]), "fewer than its byteLength")


def _set(path, value):
    def edit(doc):
        obj = doc
        for k in path[:-1]:
            obj = obj[k]
        obj[path[-1]] = value
    return edit


@pytest.mark.parametrize("path,value,match", [
    (("bufferViews", 0, "byteOffset"), 10 ** 6, "past the end of buffer"),
    (("bufferViews", 0, "byteLength"), 10 ** 9, "past the end of buffer"),
    (("bufferViews", 0, "buffer"), 3, "out of range"),
    (("accessors", 0, "count"), 10 ** 12, "needs .* bytes"),
    (("accessors", 0, "byteOffset"), 8, "needs .* bytes"),
    (("accessors", 0, "bufferView"), 99, "out of range"),
    (("accessors", 0, "count"), -1, "must be >= 1"),
    (("accessors", 0, "count"), "3", "not an integer"),
    (("accessors", 0, "componentType"), 5130, "componentType"),
    (("accessors", 0, "type"), "VEC7", "type"),
    (("animations", 0, "samplers", 0, "input"), 42, "out of range"),
    (("animations", 0, "channels", 0, "sampler"), 7, "out of range"),
    (("animations", 0, "channels", 0, "target", "node"), 17, "out of range"),
    (("animations", 0, "samplers", 0, "interpolation"), "BEZIER", "unknown interpolation"),
    (("nodes", 1, "translation"), [0, 1], "3 numbers"),
    (("nodes", 1, "rotation"), [0, 0, 0, 0], "zero quaternion"),
    (("nodes", 0, "children"), [1, 5], "out of range"),
    (("skins", 0, "joints"), [1, 9], "out of range"),
])
def test_out_of_range_references_and_fields(path, value, match):
    refuse(edited(_set(path, value)), match)


def test_accessor_without_view_huge_count_and_sparse_out_of_range():
    def huge(doc):
        del doc["accessors"][0]["bufferView"]
        doc["accessors"][0]["count"] = 10 ** 10
    refuse(edited(huge), "count .* without data")

    def sparse(doc):
        doc["accessors"][0]["sparse"] = {"count": 2, "indices": {"bufferView": 0, "componentType": 5125},
                                         "values": {"bufferView": 0}}
    refuse(edited(sparse), "sparse indices out of range")


def _times_and_values(times=None, values=None, interp="LINEAR", path="rotation", ctype=5126):
    b = Builder()
    b.node(name="J")
    t = np.array([0.0, 0.5, 1.0]) if times is None else np.asarray(times, dtype=float)
    v = random_quats(len(t), 2) if values is None else np.asarray(values, dtype=float)
    b.animation([(0, path, t, v, interp, ctype)], name="A")
    return b.glb()


def test_keyframe_times_values():
    refuse(_times_and_values(times=[0.0, 1.0, 0.5]), r"times decrease at key 2")
    refuse(_times_and_values(times=[0.0, np.nan, 1.0]), "NaN or infinite")
    v = random_quats(3, 3)
    v[1, 2] = np.inf
    refuse(_times_and_values(values=v), "NaN or infinite")
    refuse(_times_and_values(values=[[0, 0, 0, 1], [0, 0, 0, 0], [0, 0, 0, 1]]), "zero quaternion")
    refuse(_times_and_values(values=random_quats(2, 4)), "2 values for 3 keyframes")
    refuse(_times_and_values(times=[0.0], values=random_quats(3, 5), interp="CUBICSPLINE"),
           "at least 2 keyframes")
    refuse(_times_and_values(values=random_quats(5, 5), interp="CUBICSPLINE"), "needs 9")
    refuse(_times_and_values(path="scale"), "VEC4, scale needs VEC3")
    refuse(_times_and_values(values=[[0, 0, 0, 1]] * 3, ctype=5122), "FLOAT or a normalized")


def test_non_unit_quaternions_are_normalised_with_a_warning(capsys):
    v = random_quats(3, 6) * np.array([[2.0], [0.5], [1.0]])
    clip = read_gltf(_times_and_values(values=v), "nu.glb")
    assert np.allclose(np.linalg.norm(clip.rotations, axis=-1), 1)
    err = capsys.readouterr().err
    assert "not unit quaternions" in err and "nu.glb" in err


def test_sampler_input_not_float():
    b = Builder()
    b.node(name="J")
    b.doc["animations"].append({"samplers": [{"input": b.accessor(np.array([0, 1]), ctype=5123),
                                              "output": b.accessor(random_quats(2, 7))}],
                                "channels": [{"sampler": 0, "target": {"node": 0, "path": "rotation"}}]})
    refuse(b.glb(), "SCALAR FLOAT")


def test_node_graph_problems():
    refuse(edited(_set(("nodes", 2, "children"), [0])), "cycle")
    refuse(edited(_set(("nodes", 2, "children"), [2])), "its own child")
    refuse(edited(_set(("nodes", 0, "children"), [1, 2])), "child of both")

    def two_trees(doc):
        doc["nodes"][0]["children"] = []
        doc["nodes"].append({"name": "other", "children": [1]})
        doc["nodes"][0]["children"] = [2]
        doc["nodes"][1]["children"] = []
    refuse(edited(two_trees), "no common root")

    # a long chain is no problem (no recursion)
    b = Builder()
    n = 5000
    for i in range(n):
        b.node(name=f"j{i}", children=[i + 1] if i + 1 < n else [])
    b.animation([(n - 1, "rotation", [0.0, 1.0], random_quats(2, 8), "LINEAR")])
    clip = read_gltf(b.glb(), "chain.glb")
    assert clip.joints == n
    b.skin(list(range(n - 1, 0, -1)))  # a skin over the chain below the top node
    clip = read_gltf(b.glb(), "chain.glb")
    assert clip.joints == n - 1 and clip.skeleton.names[0] == "j1"


def test_animation_without_skeleton_channels_and_no_animations():
    def other(doc):
        doc["nodes"].append({"name": "lamp"})
        for ch in doc["animations"][0]["channels"]:
            ch["target"]["node"] = 3
        doc["animations"][0]["channels"] = doc["animations"][0]["channels"][:1]
    refuse(edited(other), "no channels for the skeleton")
    refuse(edited(lambda d: d.pop("animations") and None), "no animations")
    refuse(edited(_set(("animations", 0, "channels"), [])), "no channels")
    refuse(edited(lambda d: None), "no animation named 'B'.*A", animation="B")


@pytest.mark.parametrize("ext", ["KHR_meshopt_compression", "KHR_draco_mesh_compression"])
def test_required_compression_extensions_are_refused(ext):
    def req(doc):
        doc["extensionsUsed"] = [ext]
        doc["extensionsRequired"] = [ext]
    refuse(edited(req), ext)


def test_meshopt_views_are_decoded_or_refused():
    """EXT_meshopt_compression is read (its attribute streams: animation data, as geoanim encode
    --meshopt writes them); a view in another mode, or a stream that is not one, is refused."""
    ext = "EXT_meshopt_compression"

    def req(doc):
        doc["extensionsUsed"] = [ext]
        doc["extensionsRequired"] = [ext]
    read_gltf(edited(req), "ok.glb")                # declared, no compressed view: reads

    def views(mode, stride=4):
        def edit(doc):
            req(doc)
            for v in doc["bufferViews"]:
                n = v["byteLength"]
                v["extensions"] = {ext: {"buffer": 0, "byteOffset": v.get("byteOffset", 0), "byteLength": n,
                                         "byteStride": stride, "count": n // stride, "mode": mode}}
        return edit
    refuse(edited(views("TRIANGLES")), "mode 'TRIANGLES' is not read")
    refuse(edited(views("ATTRIBUTES")), "meshopt")   # the plain bytes are no attribute stream


def test_mutated_files_never_raise_anything_else(tmp_path):
    """Byte-level truncations / flips and JSON-level type changes: read or GeoanimError
    (also when the file is the base model of write_gltf)."""
    good = base_builder().glb()
    rng = np.random.default_rng(0)
    cases = [good[:k] for k in range(0, len(good), max(1, len(good) // 60))]
    for _ in range(150):
        bad = bytearray(good)
        for pos in rng.integers(0, len(good), size=3):
            bad[pos] = int(rng.integers(0, 256))
        cases.append(bytes(bad))
    b = base_builder()
    doc0 = b._finish_doc(None)

    def paths(obj, prefix=()):
        yield prefix
        if isinstance(obj, dict):
            for k, v in obj.items():
                yield from paths(v, prefix + (k,))
        elif isinstance(obj, list):
            for i, v in enumerate(obj):
                yield from paths(v, prefix + (i,))

    for p in list(paths(doc0))[1:]:
        for value in (-1, 10 ** 9, "x", None, [], {}, 0.5, True):
            doc = json.loads(json.dumps(doc0))
            obj = doc
            for k in p[:-1]:
                obj = obj[k]
            obj[p[-1]] = value
            cases.append(glb_of(doc, bytes(b.bin)))
    read = 0
    for data in cases:
        try:
            read_gltf(data, "fuzz.glb")
            read += 1
        except GeoanimError as e:
            assert "\n" not in str(e)
    assert 0 < read < len(cases)
    from geoanim.io.gltf_write import write_gltf
    clip = read_gltf(good, "good.glb")
    base = tmp_path / "base.glb"
    written = 0
    for data in cases[::3]:
        base.write_bytes(data)
        try:
            write_gltf(clip, base=str(base))
            written += 1
        except GeoanimError as e:
            assert "\n" not in str(e)
    assert written > 0


def test_bad_base_models(tmp_path):
    from geoanim.clip import Clip, Skeleton
    from geoanim.io.gltf_write import write_gltf
    sk = Skeleton(names=["hips", "spine"], parents=[-1, 0], offsets=[[0, 1, 0], [0, 0.5, 0]])
    clip = Clip(skeleton=sk, fps=10, rotations=np.tile([1.0, 0, 0, 0], (3, 2, 1)),
                translations=np.tile(sk.offsets, (3, 1, 1)))
    with pytest.raises(GeoanimError, match="no such file"):
        write_gltf(clip, base=str(tmp_path / "missing.glb"))
    (tmp_path / "junk.glb").write_bytes(b"glTF\x02\x00\x00\x00")
    with pytest.raises(GeoanimError, match="junk.glb: GLB header truncated"):
        write_gltf(clip, base=str(tmp_path / "junk.glb"))

    def req(doc):
        doc["extensionsRequired"] = ["KHR_draco_mesh_compression"]
    (tmp_path / "draco.glb").write_bytes(edited(req))
    with pytest.raises(GeoanimError, match="KHR_draco_mesh_compression"):
        write_gltf(clip, base=str(tmp_path / "draco.glb"))
    (tmp_path / "ok.glb").write_bytes(edited(lambda d: None))
    assert write_gltf(clip, base=str(tmp_path / "ok.glb"))[:4] == b"glTF"
    nan = clip.copy_with(translations=np.full((3, 2, 3), np.nan))
    with pytest.raises(GeoanimError, match="NaN"):
        write_gltf(nan)


# --- the validator's test files ----------------------------------------------------

# expected outcome per file (see docs/gltf.md): read, or refuse with a message matching
EXPECTED = {
    "valid.gltf": None,
    "custom_property.gltf": None,             # only UNEXPECTED_PROPERTY warnings
    "sampler_input_no_bounds.gltf": None,     # missing min/max: computed from the data (warning)
    "channel_duplicate_targets.gltf": "both animate",
    "channel_node_matrix.gltf": "has a matrix",
    "channel_node_no_morphs.gltf": "no translation, rotation or scale channels",
    "empty_array.gltf": "no animations",
    "empty_objects.gltf": "no channels",
    "sampler_bufferview_bytestride.gltf": "no uri",
    "sampler_input_format_invalid.gltf": "SCALAR FLOAT",
    "sampler_output_count_invalid.gltf": "2 values for 1 keyframes",
    "sampler_output_format_invalid.gltf": "scale needs VEC3",
    "sampler_too_few_cubic_frames.gltf": "at least 2 keyframes",
    "unresolved_channel_sampler.gltf": "out of range",
    "unresolved_channel_target.gltf": "there are none",
    "unresolved_sampler_input.gltf": "out of range",
    "unresolved_sampler_output.gltf": "out of range",
}


@pytest.mark.parametrize("path", ODD, ids=lambda p: f"{p.parent.name}/{p.name}")
def test_validator_test_files(path):
    corpus_dir("odd/gltf-validator")
    report = json.loads(path.with_name(path.name + ".report.json").read_text())
    errors = [m for m in report["issues"]["messages"] if m["severity"] == 0]
    expect = EXPECTED.get(path.name, "unknown")
    if expect == "unknown":  # a file not in the table: refuse exactly when the report has errors
        expect = "" if errors else None
    if expect is None:
        clip = read_clip(str(path))
        assert clip.frames >= 1
        assert all(m["code"] in ("ANIMATION_SAMPLER_INPUT_ACCESSOR_WITHOUT_BOUNDS",) for m in errors)
    else:
        with pytest.raises(GeoanimError, match=expect) as ei:
            read_clip(str(path))
        assert "\n" not in str(ei.value)
        assert errors, "refused a file the validator finds no error in"


def test_validator_test_files_through_the_cli():
    """``geoanim info FILE``: status 0 or 2, exactly one ``geoanim: error:`` line, no traceback."""
    corpus_dir("odd/gltf-validator")
    if run_cli("info", "--help").returncode != 0:
        pytest.skip("geoanim info is not available")
    # one file at a time for a few files (subprocesses are slow), then all at once
    picks = [p for p in ODD if p.name in ("valid.gltf", "sampler_output_count_invalid.gltf",
                                          "unresolved_channel_target.gltf")]
    for path in picks:
        p = run_cli("info", path)
        err = p.stderr.decode(errors="replace")
        assert p.returncode == (0 if EXPECTED[path.name] is None else 2), (path.name, err)
        assert "Traceback" not in err
        lines = [ln for ln in err.splitlines() if ln.startswith("geoanim: error: ")]
        assert len(lines) == (1 if p.returncode == 2 else 0), (path.name, err)
        assert all(ln.startswith("geoanim: ") for ln in err.splitlines()), (path.name, err)
    p = run_cli("info", *ODD)
    err = p.stderr.decode(errors="replace")
    assert p.returncode in (0, 2) and "Traceback" not in err, err
    assert all(ln.startswith("geoanim: ") for ln in err.splitlines()), err
    for path in ODD:
        n = sum(1 for ln in err.splitlines() if ln.startswith(f"geoanim: error: {path}: "))
        refused = EXPECTED.get(path.name, "") is not None
        if path.name == "empty_array.gltf":
            assert n <= 1  # info describes a file without animations without reading a clip
        else:
            assert n == (1 if refused else 0), (path.name, err)
