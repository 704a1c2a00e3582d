"""The encode summary's compression ratio is against the source's animation data:
for glTF the bytes of the accessors the animation's samplers use (input and output,
shared ones once), for BVH the MOTION section; meshes, textures and the hierarchy do
not count.  The whole file stays in ``source_bytes``."""

from __future__ import annotations

import json
import re

import numpy as np

from conftest import SAMPLES, run_cli
from test_gltf import Builder


def _model(mesh_bytes=100_000):
    """Two joints, a rotation channel and a translation channel sharing one input
    accessor, an unused accessor and a large "mesh" bufferView (not animation data)."""
    b = Builder()
    b.node(name="root", children=[1])
    b.node(name="tip", translation=[0.0, 1.0, 0.0])
    b.skin([0, 1])
    t = np.arange(30) / 30
    ang = np.radians(20 * np.sin(t * 6))
    q = np.column_stack([np.zeros(30), np.zeros(30), np.sin(ang / 2), np.cos(ang / 2)])
    tr = np.column_stack([np.sin(t), np.zeros(30), np.zeros(30)])
    b.animation([(0, "rotation", t, q, "LINEAR"), (1, "translation", t, tr, "LINEAR")], name="A")
    anim = b.doc["animations"][0]
    anim["samplers"][1]["input"] = anim["samplers"][0]["input"]   # shared input: counted once
    # accessors 0..3: input 0 (30 floats), output 1 (30 VEC4), input 2 (now unused), output 3 (30 VEC3)
    expected = 30 * 4 + 30 * 16 + 30 * 12
    b.bin += b"\x00" * (-len(b.bin) % 4)
    b.doc["bufferViews"].append({"buffer": 0, "byteOffset": len(b.bin), "byteLength": mesh_bytes})
    b.bin += bytes(mesh_bytes)
    return b, expected


def _encode_json(tmp_path, src):
    p = run_cli("encode", src, "-o", tmp_path / (src.name + ".geoanim"), "--json", check=True)
    return json.loads(p.stdout), p.stderr.decode()


def test_gltf_ratio_is_against_the_animation_accessors(tmp_path):
    b, expected = _model()
    recs = []
    for name, data in (("m.glb", b.glb()), ("m.gltf", b.gltf())):
        src = tmp_path / name
        src.write_bytes(data)
        rec, err = _encode_json(tmp_path, src)
        assert rec["source_bytes"] == len(data)
        assert rec["source_animation_bytes"] == expected, (name, rec["source_animation_bytes"], expected)
        out = (tmp_path / (name + ".geoanim")).stat().st_size
        assert rec["ratio"] == round(expected / out, 3)
        m = re.search(r"animation data (\d+) -> (\d+) B \(([\d.]+)x\), rot worst ([\d.e+-]+) / mean ([\d.e+-]+) deg",
                      err)
        assert m, err
        assert int(m.group(1)) == expected and int(m.group(2)) == out
        assert float(m.group(3)) == round(expected / out, 1)
        assert float(m.group(4)) >= float(m.group(5))
        recs.append(rec)
    # the .glb and the base64 .gltf of one model: the same ratio (the whole files differ)
    assert recs[0]["ratio"] == recs[1]["ratio"] and recs[0]["source_bytes"] != recs[1]["source_bytes"]
    # a bigger mesh does not change the ratio
    b2, _ = _model(mesh_bytes=400_000)
    src = tmp_path / "big.glb"
    src.write_bytes(b2.glb())
    rec, _ = _encode_json(tmp_path, src)
    assert rec["source_animation_bytes"] == expected and rec["ratio"] == recs[0]["ratio"]


def test_bvh_ratio_is_against_the_motion_section(tmp_path):
    src = SAMPLES / "walk.bvh"
    data = src.read_bytes()
    rec, err = _encode_json(tmp_path, src)
    motion = len(data) - data.index(b"MOTION")
    assert rec["source_animation_bytes"] == motion and rec["source_bytes"] == len(data)
    out = (tmp_path / "walk.bvh.geoanim").stat().st_size
    assert f"animation data {motion} -> {out} B ({motion / out:.1f}x)" in err
