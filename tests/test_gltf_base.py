"""Writing a clip back into its base model (``decode --base``): what is kept, which
animation is replaced, and animation names made of digits."""

from __future__ import annotations

import json
import struct

import numpy as np
import pytest

import validator
from conftest import run_cli
from geoanim.io.formats import read_clip
from geoanim.io.gltf import read_gltf
from geoanim.io.gltf_write import write_gltf
from test_gltf import Builder, random_quats


def glb_json(data: bytes) -> dict:
    n = struct.unpack_from("<I", data, 12)[0]
    return json.loads(data[20:20 + n])


def accessor_bytes(data: bytes, i: int) -> bytes:
    """The raw bytes of float accessor ``i`` of a GLB (tightly packed views, as both writers make)."""
    doc = glb_json(data)
    n = struct.unpack_from("<I", data, 12)[0]
    bin_at = 20 + n + 8
    acc = doc["accessors"][i]
    view = doc["bufferViews"][acc["bufferView"]]
    comps = {"SCALAR": 1, "VEC3": 3, "VEC4": 4}[acc["type"]]
    off = bin_at + view.get("byteOffset", 0) + acc.get("byteOffset", 0)
    return data[off:off + 4 * comps * acc["count"]]


def kept_data(data: bytes, anim) -> dict:
    """(node, path) -> (input bytes, output bytes) of the channels that are not on joints 0, 1."""
    out = {}
    for ch in anim["channels"]:
        key = (ch["target"]["node"], ch["target"]["path"])
        if key[0] == 2:
            smp = anim["samplers"][ch["sampler"]]
            out[key] = (accessor_bytes(data, smp["input"]), accessor_bytes(data, smp["output"]))
    return out


def channel_set(anim):
    return sorted((c["target"].get("node"), c["target"]["path"]) for c in anim["channels"])


def model_with_extras(names=("walk",)):
    """A 2-joint skin plus a prop node outside it and a mesh-less morph target channel:
    0 hips -> 1 spine; 2 prop; the animations drive 1 (rotation), 2 (rotation), 2 (weights)."""
    b = Builder()
    b.node(name="hips", children=[1], translation=[0, 1, 0])
    b.node(name="spine", translation=[0, 0.5, 0])
    b.node(name="prop", translation=[1, 0, 0])
    b.skin([0, 1])
    for k, nm in enumerate(names):
        t = [0.0, 0.5, 1.0]
        b.animation([(1, "rotation", t, random_quats(3, 10 + k), "LINEAR"),
                     (2, "rotation", t, random_quats(3, 20 + k), "LINEAR"),
                     (2, "weights", t, np.array([[0.0], [0.5 + 0.1 * k], [1.0]]), "LINEAR")], name=nm)
    return b


def written_into_base(tmp_path, data, animation=None, change=1.0):
    src = tmp_path / "m.glb"
    src.write_bytes(data)
    clip = read_gltf(data, str(src), animation=animation)
    clip = clip.copy_with(rotations=clip.rotations * change)       # sign flip: same rotations
    return clip, write_gltf(clip, binary=True, base=str(src))


def test_channels_the_clip_does_not_cover_are_kept(tmp_path):
    data = model_with_extras().glb()
    _, out = written_into_base(tmp_path, data)
    src, got = glb_json(data)["animations"][0], glb_json(out)["animations"][0]
    assert channel_set(got) == channel_set(src) == [(1, "rotation"), (2, "rotation"), (2, "weights")]
    # the kept channels still read back as the source's values
    (tmp_path / "o.glb").write_bytes(out)
    b = read_gltf(out, "o.glb")
    a = read_gltf(data, "m.glb")
    np.testing.assert_allclose(np.abs(np.sum(a.rotations * b.rotations, axis=-1)), 1.0, atol=1e-6)
    # the kept channels' data is the source's, byte for byte (accessors renumbered, views rebuilt)
    ks, ko = kept_data(data, src), kept_data(out, got)
    assert sorted(ks) == [(2, "rotation"), (2, "weights")] and ks == ko
    acc = glb_json(out)["accessors"]
    for ch in got["channels"]:
        smp = got["samplers"][ch["sampler"]]
        assert 0 <= smp["input"] < len(acc) and 0 <= smp["output"] < len(acc)
    if validator.available() is None:
        # the fixture's weights channel has no morph targets to drive: the output keeps
        # exactly the base's own validator errors, and adds none
        e_src, e_out = (validator.errors(r) for r in validator.validate_many([data, out]))
        assert e_out == e_src and len(e_src) == 1 and "WEIGHTS" in e_src[0]


def test_duplicate_animation_names_replace_the_source_index(tmp_path):
    data = model_with_extras(names=("A", "A")).glb()
    _, out = written_into_base(tmp_path, data, animation=1)
    src, got = glb_json(data)["animations"], glb_json(out)["animations"]
    assert len(got) == 2
    # animation 0 untouched: same sampler accessors' contents as the source
    a0 = read_gltf(out, "o.glb", animation=0)
    s0 = read_gltf(data, "m.glb", animation=0)
    np.testing.assert_allclose(np.abs(np.sum(a0.rotations * s0.rotations, axis=-1)), 1.0, atol=1e-6)
    # animation 1 is the one rewritten (by geoanim: a new sampler layout)
    assert got[1]["samplers"] != src[1]["samplers"]
    assert [a["name"] for a in got] == ["A", "A"]


def test_animation_named_with_digits_is_found_by_name_from_the_cli(tmp_path):
    b = Builder()
    b.node(name="J")
    for k, nm in enumerate(("idle", "run", "123")):
        b.animation([(0, "rotation", [0, 1 + k], random_quats(2, 30 + k), "LINEAR")], name=nm)
    path = tmp_path / "d.glb"
    path.write_bytes(b.glb())
    p = run_cli("info", path, "--animation", "123", "--json")
    assert p.returncode == 0, p.stderr
    assert json.loads(p.stdout)["animation_index"] == 2
    p = run_cli("info", path, "--animation", "1", "--json")
    assert p.returncode == 0 and json.loads(p.stdout)["animation_index"] == 1
    p = run_cli("info", path, "--animation", "7")
    assert p.returncode == 2 and b"no animation 7: the file has 3" in p.stderr


def test_decode_converts_the_chosen_animation(tmp_path):
    b = Builder()
    b.node(name="J")
    b.animation([(0, "rotation", [0, 1], random_quats(2, 40), "LINEAR")], name="idle")
    b.animation([(0, "rotation", [0, 1, 2, 3], random_quats(4, 41), "LINEAR")], name="run")
    path = tmp_path / "a.glb"
    path.write_bytes(b.glb())
    for sel in ("run", "1"):
        out = tmp_path / f"o{sel}.bvh"
        p = run_cli("decode", path, "-o", out, "--animation", sel, "-q")
        assert p.returncode == 0, p.stderr
        got = read_gltf(path.read_bytes(), str(path), animation="run")
        back = read_clip(str(out))
        assert back.frames == got.frames
        np.testing.assert_allclose(np.abs(np.sum(back.rotations * got.rotations, axis=-1)), 1.0,
                                   atol=1e-9)
    p = run_cli("decode", tmp_path / "orun.bvh", "-o", tmp_path / "x.bvh", "--animation", "0")
    assert p.returncode == 2 and b"--animation applies to glTF/GLB input only" in p.stderr
    assert not (tmp_path / "x.bvh").exists()


def test_info_reports_the_transform_above_the_root(tmp_path):
    b = Builder()
    h = np.sqrt(0.5)
    b.node(name="Armature", children=[1], rotation=[h, 0, 0, h], scale=[0.01, 0.01, 0.01],
           translation=[0, 0, 2])
    b.node(name="hips", children=[2], translation=[0, 100, 0])
    b.node(name="spine", translation=[0, 50, 0])
    b.skin([1, 2])
    b.animation([(2, "rotation", [0, 1], random_quats(2, 50), "LINEAR")])
    path = tmp_path / "arm.glb"
    path.write_bytes(b.glb())
    p = run_cli("info", path, "--json")
    assert p.returncode == 0, p.stderr
    rp = json.loads(p.stdout)["root_parent"]
    assert rp["name"] == "Armature"
    assert rp["scale"] == pytest.approx(0.01, rel=1e-6)
    assert rp["rotation_deg"] == pytest.approx(90.0, abs=1e-4)
    np.testing.assert_allclose(rp["translation"], [0, 0, 2], atol=1e-9)
    p = run_cli("info", path)
    assert b"above the root: Armature (scale 0.01, rotation 90.0 deg)" in p.stdout
    b2 = Builder()
    b2.node(name="hips")
    b2.animation([(0, "rotation", [0, 1], random_quats(2, 51), "LINEAR")])
    (tmp_path / "plain.glb").write_bytes(b2.glb())
    p = run_cli("info", tmp_path / "plain.glb", "--json")
    assert "root_parent" not in json.loads(p.stdout)
