"""The pure parts of benchmarks/compare_peers.py: animation-bytes accounting,
reading quantized (normalized-integer) glTF results back through geoanim.io.gltf,
aligning a result to the reference, the byte-ratio summary."""

import importlib.util
import json
import pathlib
import struct

import numpy as np
import pytest

from geoanim.core import quaternion as qm
from geoanim.clip import Clip, Skeleton
from geoanim.errors import GeoanimError
from geoanim.io.gltf_write import write_gltf

ROOT = pathlib.Path(__file__).resolve().parent.parent
_spec = importlib.util.spec_from_file_location("compare_peers", ROOT / "benchmarks" / "compare_peers.py")
cp = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(cp)


def small_clip(frames=13, fps=30.0, offset=0.0):
    sk = Skeleton(names=["root", "arm", "hand"], parents=[-1, 0, 1],
                  offsets=[[0, 0, 0], [0, 0.5, 0], [0.4, 0, 0]])
    t = np.arange(frames) / fps
    rv = np.stack([np.stack([0.3 * np.sin(2 * t), 0.1 * t, 0.2 * np.cos(t)], -1),
                   np.stack([0.8 * np.sin(3 * t), 0.2 * np.ones_like(t), 0 * t], -1),
                   np.stack([0 * t, 0.5 * np.sin(4 * t), 0.3 * t], -1)], axis=1)
    tra = np.repeat(sk.offsets[None], frames, axis=0).copy()
    tra[:, 0] = np.stack([0.5 * np.sin(t), 0.1 * t, -0.3 * np.cos(2 * t)], -1)
    return Clip(skeleton=sk, fps=fps, rotations=qm.from_rotvec(rv), translations=tra,
                animated_rotation=[True, True, True], animated_translation=[True, False, False],
                extra={"gltf_time_offset": offset})


# ---------------------------------------------------------------------------
# animation bytes
# ---------------------------------------------------------------------------

def test_animation_bytes_counts_only_animation_views():
    doc = {
        "accessors": [
            {"bufferView": 0, "componentType": 5126, "count": 10, "type": "VEC3"},   # mesh
            {"bufferView": 1, "componentType": 5126, "count": 4, "type": "SCALAR"},  # times
            {"bufferView": 2, "componentType": 5122, "count": 4, "type": "VEC4",     # rotations
             "normalized": True},
            {"bufferView": 3, "componentType": 5126, "count": 4, "type": "VEC3"},    # translations
            {"bufferView": 3, "byteOffset": 48, "componentType": 5126, "count": 12,  # skin IBMs?
             "type": "VEC3"},
        ],
        "bufferViews": [
            {"buffer": 0, "byteLength": 120},
            {"buffer": 0, "byteOffset": 120, "byteLength": 16},
            {"buffer": 1, "byteLength": 32,
             "extensions": {"EXT_meshopt_compression": {"buffer": 0, "byteOffset": 136,
                                                        "byteLength": 11, "byteStride": 8,
                                                        "mode": "ATTRIBUTES", "count": 4}}},
            {"buffer": 0, "byteOffset": 148, "byteLength": 192},
            {"buffer": 0, "byteOffset": 340, "byteLength": 1000},
        ],
        "images": [{"bufferView": 4, "mimeType": "image/png"}],
        "animations": [{"samplers": [{"input": 1, "output": 2}, {"input": 1, "output": 3}],
                        "channels": [{"sampler": 0, "target": {"node": 0, "path": "rotation"}},
                                     {"sampler": 1, "target": {"node": 0, "path": "translation"}}]}],
    }
    ab = cp.animation_bytes(doc)
    # view 1 whole (16), view 2 compressed (11), view 3 shared: 48 of its 192 bytes
    assert ab["bytes"] == 16 + 11 + 48
    assert ab["views"] == 3
    assert ab["shared_views"] == 1
    assert ab["compressed_views"] == 1
    assert ab["json_bytes"] > 0
    # no animation: nothing counted
    doc2 = dict(doc, animations=[])
    assert cp.animation_bytes(doc2)["bytes"] == 0


def test_animation_bytes_of_written_glb_matches_float_tracks():
    clip = small_clip(frames=9)
    data = write_gltf(clip)
    doc = cp.gltf_json(data)
    ab = cp.animation_bytes(doc)
    # times (9 floats) + 3 rotation tracks (9 x 4 floats) + root translation (9 x 3 floats)
    assert ab["bytes"] == 4 * (9 + 3 * 9 * 4 + 9 * 3)
    assert ab["shared_views"] == 0


def test_gltf_json_reads_glb_and_json():
    data = write_gltf(small_clip(), binary=True)
    assert cp.gltf_json(data)["asset"]["version"] == "2.0"
    text = write_gltf(small_clip(), binary=False)
    assert cp.gltf_json(text)["asset"]["version"] == "2.0"


# ---------------------------------------------------------------------------
# normalized accessors read back through geoanim.io.gltf
# ---------------------------------------------------------------------------

def _requantize(glb: bytes, path: str, ctype: int) -> bytes:
    """The GLB with every ``path`` sampler output re-stored as a normalized
    integer accessor of ``ctype`` (5122 short, 5120 byte), appended to the buffer."""
    n = struct.unpack_from("<I", glb, 12)[0]
    doc = json.loads(glb[20:20 + n])
    bin_off = 20 + n
    blen = struct.unpack_from("<I", glb, bin_off)[0]
    blob = bytearray(glb[bin_off + 8:bin_off + 8 + blen])
    scale = {5122: 32767, 5120: 127}[ctype]
    dt = {5122: "<i2", 5120: "<i1"}[ctype]
    anim = doc["animations"][0]
    for ch in anim["channels"]:
        if ch["target"]["path"] != path:
            continue
        acc = doc["accessors"][anim["samplers"][ch["sampler"]]["output"]]
        view = doc["bufferViews"][acc["bufferView"]]
        k = {"VEC3": 3, "VEC4": 4}[acc["type"]]
        vals = np.frombuffer(bytes(blob[view.get("byteOffset", 0):view.get("byteOffset", 0)
                                        + view["byteLength"]]), "<f4").reshape(-1, k)
        q = np.round(np.clip(vals, -1, 1) * scale).astype(dt)
        while len(blob) % 4:
            blob.append(0)
        doc["bufferViews"].append({"buffer": 0, "byteOffset": len(blob), "byteLength": q.nbytes})
        blob += q.tobytes()
        acc.update(bufferView=len(doc["bufferViews"]) - 1, componentType=ctype, normalized=True)
        acc.pop("min", None), acc.pop("max", None)
    while len(blob) % 4:
        blob.append(0)
    doc["buffers"][0]["byteLength"] = len(blob)
    js = json.dumps(doc).encode()
    js += b" " * (-len(js) % 4)
    body = struct.pack("<I4s", len(js), b"JSON") + js + struct.pack("<I4s", len(blob), b"BIN\x00") + blob
    return struct.pack("<4sII", b"glTF", 2, 12 + len(body)) + body


@pytest.mark.parametrize("ctype,tol_deg,tol_loc", [(5122, 0.01, 2e-4), (5120, 1.5, 2e-2)])
def test_read_back_normalized_rotations_and_translations(tmp_path, ctype, tol_deg, tol_loc):
    ref = small_clip()
    glb = write_gltf(ref)
    q = _requantize(_requantize(glb, "rotation", ctype), "translation", ctype)
    p = tmp_path / "quantized.glb"
    p.write_bytes(q)
    doc = cp.gltf_json(q)
    kinds = {(a.get("componentType"), a.get("normalized", False))
             for a in doc["accessors"]}
    assert (ctype, True) in kinds
    # the reference as geoanim reads the float file (same frame grid, same time offset)
    from geoanim.io.gltf import read_gltf
    ref_r = read_gltf(glb, "ref.glb")
    cand, notes = cp.read_back(p, ref_r)
    assert notes == []
    m = cp.metrics(ref_r, cand)
    assert 0 < m["q_rot_deg"] < tol_deg
    # translations were stored as c / scale: read without the division they would be far off
    err = np.max(np.abs(cand.translations[:, 0] - ref_r.translations[:, 0]))
    assert err < tol_loc
    assert m["vv_max"] < 10 * tol_loc + np.radians(tol_deg) * 2


# ---------------------------------------------------------------------------
# alignment
# ---------------------------------------------------------------------------

def test_joint_map_by_name_and_base_name():
    idx, missing = cp.joint_map(["a", "b.3", "c"], ["x", "c", "b.7", "a"])
    assert idx == [3, 2, 1] and missing == []
    idx, missing = cp.joint_map(["a", "gone"], ["a"])
    assert idx == [0, None] and missing == ["gone"]


def test_frame_positions_shift_and_clamp():
    x = cp.frame_positions(5, 0.0, 4, 1 / 30, 30.0)
    assert np.allclose(x, [0, 0, 1, 2, 3])
    x = cp.frame_positions(3, 0.1, 10, 0.0, 10.0)
    assert np.allclose(x, [1, 2, 3])


def test_align_candidate_reorders_joints_and_shifts_time():
    ref = small_clip(frames=10, offset=0.5)
    # the candidate starts one frame later, has its joints in another order and an extra joint
    order = [2, 0, 1]
    sk = ref.skeleton
    names = [sk.names[i] for i in order] + ["extra"]
    cand_sk = Skeleton(names=names, parents=[-1, -1, -1, -1], offsets=np.zeros((4, 3)))
    rot = np.concatenate([ref.rotations[1:, order], qm.identity((9, 1))], axis=1)
    tra = np.concatenate([ref.translations[1:, order], np.zeros((9, 1, 3))], axis=1)
    cand = Clip(skeleton=cand_sk, fps=ref.fps, rotations=rot, translations=tra,
                extra={"gltf_time_offset": 0.5 + 1 / ref.fps})
    out, notes = cp.align_candidate(ref, cand)
    assert notes == []
    assert out.frames == ref.frames and out.joints == ref.joints
    # frames 1.. match exactly; frame 0 holds the candidate's first value (= ref frame 1)
    assert np.allclose(qm.angle(out.rotations[1:], ref.rotations[1:]), 0, atol=1e-9)
    assert np.allclose(qm.angle(out.rotations[0], ref.rotations[1]), 0, atol=1e-9)
    m = cp.metrics(ref, out)
    assert m["q_rot_deg"] > 0          # frame 0 differs
    out2, notes2 = cp.align_candidate(ref, cand.copy_with(extra={"gltf_time_offset": 0.5}))
    assert notes2 == []
    assert not np.allclose(qm.angle(out2.rotations, ref.rotations), 0, atol=1e-6)


def test_align_candidate_reports_missing_joint_and_fractional_start():
    ref = small_clip(frames=6)
    cand = Clip(skeleton=ref.skeleton.subset([0, 1]), fps=ref.fps, rotations=ref.rotations[:, :2],
                translations=ref.translations[:, :2], extra={"gltf_time_offset": 0.5 / ref.fps})
    out, notes = cp.align_candidate(ref, cand)
    assert any("not found" in n and "hand" in n for n in notes)
    assert any("fraction" in n for n in notes)
    assert np.allclose(out.rotations[:, 2], ref.skeleton.rest_rotations[2])


# ---------------------------------------------------------------------------
# summary and geoanim bytes
# ---------------------------------------------------------------------------

def _r(tool, order, b, vv, **kw):
    return cp._row(tool, f"s{order}", order, bytes=b, vv_max=vv, **kw)


def test_compare_tools_ratios_and_unreached():
    rows = [_r("geoanim", 0, 1000, 0.01), _r("geoanim", 1, 500, 0.05), _r("geoanim", 2, 300, 0.2),
            _r("gltfpack", 0, 2000, 0.02), _r("gltfpack", 1, 400, 0.05), _r("gltfpack", 2, 100, 0.001),
            _r("gltfpack", 3, 50, 0.5, error="boom")]
    cmp = cp.compare_tools(rows, "gltfpack")
    assert [c["peer"]["order"] for c in cmp] == [0, 1, 2]
    assert cmp[0]["geoanim"]["order"] == 0 and cmp[0]["ratio"] == pytest.approx(0.5)
    assert cmp[1]["geoanim"]["order"] == 1 and cmp[1]["ratio"] == pytest.approx(1.25)
    assert cmp[2]["geoanim"] is None and cmp[2]["ratio"] is None
    m = {"name": "m", "rows": rows}
    s = cp.summarize([m])
    a = s["per"][("m", "gltfpack", "container")]
    assert (a["points"], a["ahead"], a["unreached"]) == (3, 1, 1)
    assert a["median"] == pytest.approx(0.875)
    text = "\n".join(cp.summary_text([m], s))
    assert "m vs gltfpack (median 88 %, 1 of 3 unreached)" in text


def test_container_core_bytes_drops_the_skeleton():
    from geoanim.encoder import encode as codec
    clip = small_clip(frames=9)
    data, _ = codec.encode_clip(clip, step=4, bits=12)
    secs = cp.container_sections(data)
    assert {"HEAD", "SKEL", "ROTS"} <= set(secs)
    core = cp.container_core_bytes(data)
    assert 36 < core < len(data)
    assert cp.container_core_bytes(data, drop=()) <= len(data)


def test_find_tools_says_what_to_install(tmp_path):
    with pytest.raises(GeoanimError) as e:
        cp.find_tools(tmp_path)
    msg = str(e.value)
    assert "npm install --prefix" in msg and str(tmp_path) in msg
    assert "gltfpack" in msg and "@gltf-transform/cli" in msg


def test_unnamed_joints_matched_by_skin_position(tmp_path):
    # reference: unnamed nodes 1 (root joint) and 2 (child); the "result" gained a node in
    # front, so geoanim's generated names node1/node2 point at other nodes there
    from geoanim.io.gltf import read_gltf
    ref_clip = small_clip(frames=5)
    glb = write_gltf(ref_clip)
    doc = cp.gltf_json(glb)
    for n in doc["nodes"]:
        n.pop("name", None)

    def pack(d, blob):
        js = json.dumps(d).encode()
        js += b" " * (-len(js) % 4)
        body = (struct.pack("<I4s", len(js), b"JSON") + js
                + struct.pack("<I4s", len(blob), b"BIN\x00") + blob)
        return struct.pack("<4sII", b"glTF", 2, 12 + len(body)) + body

    n = struct.unpack_from("<I", glb, 12)[0]
    blob = glb[20 + n + 8:]
    ref = read_gltf(pack(doc, blob), "ref.glb")
    shifted = json.loads(json.dumps(doc))
    shifted["nodes"].insert(0, {"children": [1]})
    for node in shifted["nodes"][1:]:
        if "children" in node:
            node["children"] = [c + 1 for c in node["children"]]
    shifted["scenes"] = [{"nodes": [0]}]
    for s in shifted.get("skins", []):
        s["joints"] = [j + 1 for j in s["joints"]]
        if "skeleton" in s:
            s["skeleton"] += 1
    for ch in shifted["animations"][0]["channels"]:
        ch["target"]["node"] += 1
    p = tmp_path / "shifted.glb"
    p.write_bytes(pack(shifted, blob))
    unnamed = set(range(len(doc["nodes"])))
    skin = doc["skins"][0]["joints"]
    cand, notes = cp.read_back(p, ref, skin, unnamed)
    assert notes == []
    assert cp.metrics(ref, cand)["vv_max"] < 1e-9
    # by generated names alone the joints would be mismatched
    bad, _ = cp.read_back(p, ref)
    assert cp.metrics(ref, bad)["vv_max"] > 1e-3


def test_main_without_peers_exits_2_with_the_install_line(tmp_path, capsys):
    rc = cp.main(["--tools", str(tmp_path / "none"), "--out-md", str(tmp_path / "x.md"),
                  "--out-png", str(tmp_path / "x.png")])
    assert rc == 2
    err = capsys.readouterr().err
    assert "npm install --prefix" in err
    assert not (tmp_path / "x.md").exists()


def test_update_readme_replaces_only_the_marked_block(tmp_path):
    p = tmp_path / "README.md"
    p.write_text(f"# x\n\nbefore\n{cp.README_BEGIN}\nold\n{cp.README_END}\nafter\n")
    assert cp.update_readme(p, "new text")
    t = p.read_text()
    assert "old" not in t and "new text" in t and t.startswith("# x") and t.endswith("after\n")
    q = tmp_path / "other.md"
    q.write_text("no markers\n")
    assert not cp.update_readme(q, "new text")
    assert q.read_text() == "no markers\n"


def test_pose_jump_detects_a_different_first_frame():
    clip = small_clip(frames=20)
    assert cp.pose_jump(clip) is None
    rot = clip.rotations.copy()
    rot[0, 1] = qm.from_rotvec(np.array([0.0, 0.0, np.radians(120)]))
    jumped = clip.copy_with(rotations=rot)
    first, later = cp.pose_jump(jumped)
    assert first > 90 and later < 30
    w = cp.window(jumped, 10, start=1)
    assert w.frames == 10 and np.allclose(w.rotations, jumped.rotations[1:11])
    assert cp.pose_jump(w) is None
