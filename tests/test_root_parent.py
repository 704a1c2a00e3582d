"""The static transform above a glTF skeleton's root (``clip.extra["gltf_root_parent"]``).

Blender / Mixamo exports put the skeleton under an ``Armature`` node (scale 0.01,
90 deg about X), the Khronos samples under a ``Z_UP`` matrix node.  geoanim reads
the joints from the root down and keeps the ancestors' product as
``gltf_root_parent``; writers without a base model must reproduce the world pose:
the skeleton-only glTF as parent node(s), the BVH by baking it into the root.

The reference world positions are computed here from the files themselves
(pygltflib to parse, numpy / scipy for the matrices), not with geoanim's reader.
"""

from __future__ import annotations

import base64
import json

import numpy as np
import pygltflib
import pytest
from scipy.spatial.transform import Rotation

from conftest import corpus_dir, run_cli
from geoanim import errors
from geoanim.io.bvh import read_bvh, write_bvh
from geoanim.decode import decode_bytes
from geoanim.encoder.encode import encode_clip
from geoanim.io.formats import read_clip
from geoanim.io.gltf import read_gltf
from geoanim.io.gltf_write import write_gltf
from geoanim.core.kinematics import forward

import validator

JOINTS = ["Hips", "Spine", "Head"]
F = 6
FPS = 10.0
X90 = [float(np.sin(np.pi / 4)), 0.0, 0.0, float(np.cos(np.pi / 4))]     # (x, y, z, w)

# the nodes above the root joint, outermost first (glTF node fields)
ARMATURE = [{"name": "Armature", "translation": [0.3, -1.0, 2.0], "rotation": X90,
             "scale": [0.01, 0.01, 0.01]}]
Z_UP_MATRIX = [{"name": "Z_UP", "matrix": [1, 0, 0, 0, 0, 0, -1, 0, 0, 1, 0, 0, 0, 0, 0, 1]},
               {"name": "Armature", "matrix": (0.01 * np.array(
                   [0, 1, 0, 0, -1, 0, 0, 0, 0, 0, 1, 0, 0, 0, 0, 100])).tolist()}]
# a rotation rounded to float32 (as exporters write it): not exactly TRS (~1e-8)
_m = np.eye(4)
_m[:3, :3] = Rotation.from_rotvec([0.3, 0.5, -0.2]).as_matrix().astype(np.float32)
_m[:3, 3] = [1.5, 0.0, -2.0]
FLOAT32_MATRIX = [{"name": "Rig", "matrix": _m.T.reshape(16).tolist()}]
SHEAR = [{"name": "Stretch", "scale": [1.0, 2.0, 1.0]},
         {"name": "Turn", "rotation": [0.0, 0.0, float(np.sin(0.3)), float(np.cos(0.3))]}]


# ---------------------------------------------------------------------------
# fixtures built with pygltflib
# ---------------------------------------------------------------------------

def make_gltf(above, skin=True, seed=0) -> bytes:
    """A .gltf (embedded buffer): nodes ``above`` (a chain), then Hips > Spine > Head,
    a skin of the three joints (no mesh), and one LINEAR animation with F keys at
    f / FPS: rotations on every joint, a translation on Hips."""
    rng = np.random.default_rng(seed)
    n_above = len(above)
    nodes = []
    for k, fields in enumerate(above):
        nodes.append(pygltflib.Node(children=[k + 1], **fields))
    jn = list(range(n_above, n_above + 3))
    nodes += [pygltflib.Node(name="Hips", translation=[0.1, 1.0, 0.0], children=[jn[1]]),
              pygltflib.Node(name="Spine", translation=[0.0, 0.5, 0.05],
                             rotation=[0.0, 0.0, float(np.sin(0.1)), float(np.cos(0.1))], children=[jn[2]]),
              pygltflib.Node(name="Head", translation=[0.0, 0.4, 0.1])]
    blob = bytearray()
    views, accessors = [], []

    def add(arr, atype, minmax=False):
        arr = np.ascontiguousarray(arr, dtype="<f4")
        blob.extend(b"\x00" * (-len(blob) % 4))
        views.append(pygltflib.BufferView(buffer=0, byteOffset=len(blob), byteLength=arr.nbytes))
        blob.extend(arr.tobytes())
        acc = pygltflib.Accessor(bufferView=len(views) - 1, componentType=pygltflib.FLOAT,
                                 count=len(arr), type=atype)
        if minmax:
            acc.min, acc.max = [float(arr.min())], [float(arr.max())]
        accessors.append(acc)
        return len(accessors) - 1

    t_acc = add(np.arange(F) / FPS, pygltflib.SCALAR, minmax=True)
    samplers, channels = [], []
    for j, node in enumerate(jn):
        q = Rotation.from_rotvec(rng.normal(scale=0.6, size=(F, 3))).as_quat()
        tracks = [("rotation", q, pygltflib.VEC4)]
        if j == 0:
            tracks.append(("translation", [0.1, 1.0, 0.0] + rng.normal(scale=0.3, size=(F, 3)),
                           pygltflib.VEC3))
        for path, vals, atype in tracks:
            samplers.append(pygltflib.AnimationSampler(input=t_acc, output=add(vals, atype)))
            channels.append(pygltflib.AnimationChannel(
                sampler=len(samplers) - 1, target=pygltflib.AnimationChannelTarget(node=node, path=path)))
    g = pygltflib.GLTF2(
        scene=0, scenes=[pygltflib.Scene(nodes=[0])], nodes=nodes,
        skins=[pygltflib.Skin(joints=jn)] if skin else [],
        animations=[pygltflib.Animation(name="move", channels=channels, samplers=samplers)],
        accessors=accessors, bufferViews=views,
        buffers=[pygltflib.Buffer(byteLength=len(blob), uri="data:application/octet-stream;base64,"
                                  + base64.b64encode(bytes(blob)).decode("ascii"))])
    return g.to_json().encode("utf-8")


def _load(data: bytes):
    """(pygltflib document, its binary buffer)."""
    if data[:4] == b"glTF":
        g = pygltflib.GLTF2.load_from_bytes(data)
        return g, g.binary_blob()
    g = pygltflib.GLTF2.from_json(data.decode("utf-8"))
    return g, base64.b64decode(g.buffers[0].uri.split(",", 1)[1])


def _accessor(g, blob, a) -> np.ndarray:
    acc = g.accessors[a]
    bv = g.bufferViews[acc.bufferView]
    n = {"SCALAR": 1, "VEC3": 3, "VEC4": 4}[acc.type]
    assert acc.componentType == pygltflib.FLOAT and not bv.byteStride
    return np.frombuffer(blob, "<f4", acc.count * n, (bv.byteOffset or 0) + (acc.byteOffset or 0)
                         ).reshape(acc.count, n).astype(np.float64)


def _local(node, t=None, q=None, s=None) -> np.ndarray:
    """(F, 4, 4) local matrices of ``node`` with the animated TRS (F, .) overriding."""
    if node.matrix is not None:
        return np.broadcast_to(np.asarray(node.matrix, dtype=np.float64).reshape(4, 4).T, (F, 4, 4))
    t = np.broadcast_to(node.translation or [0.0, 0.0, 0.0], (F, 3)) if t is None else t
    q = np.broadcast_to(node.rotation or [0.0, 0.0, 0.0, 1.0], (F, 4)) if q is None else q
    s = np.broadcast_to(node.scale or [1.0, 1.0, 1.0], (F, 3)) if s is None else s
    m = np.zeros((F, 4, 4))
    m[:, :3, :3] = Rotation.from_quat(q).as_matrix() * np.asarray(s)[:, None, :]
    m[:, :3, 3] = t
    m[:, 3, 3] = 1
    return m


def world_positions(data: bytes, names=JOINTS) -> np.ndarray:
    """(F, len(names), 3) scene-world positions of the nodes ``names`` at the F keys
    of the file's first animation (every sampler must have the F keys f / FPS)."""
    g, blob = _load(data)
    anim = g.animations[0]
    tracks = {}
    for ch in anim.channels:
        smp = anim.samplers[ch.sampler]
        t = _accessor(g, blob, smp.input)[:, 0]
        assert len(t) == F and np.allclose(t - t[0], np.arange(F) / FPS, atol=1e-6)
        key = {"translation": "t", "rotation": "q", "scale": "s"}[ch.target.path]
        tracks.setdefault(ch.target.node, {})[key] = _accessor(g, blob, smp.output)
    parent = {c: p for p, n in enumerate(g.nodes) for c in (n.children or [])}
    world = {}

    def get(n):
        if n not in world:
            loc = _local(g.nodes[n], **tracks.get(n, {}))
            world[n] = loc if n not in parent else get(parent[n]) @ loc
        return world[n]
    index = {n.name: i for i, n in enumerate(g.nodes)}
    return np.stack([get(index[nm])[:, :3, 3] for nm in names], axis=1)


def _bvh_world(clip_or_bytes, names=JOINTS) -> np.ndarray:
    data = clip_or_bytes if isinstance(clip_or_bytes, bytes) else write_bvh(clip_or_bytes)
    b = read_bvh(data, "out.bvh")
    pos = forward(b.skeleton.parents, b.rotations, b.translations)[0]
    return pos[:, [b.skeleton.names.index(n) for n in names]]


def _rel(a, b) -> float:
    h = np.ptp(b.reshape(-1, 3), axis=0).max()
    return float(np.abs(a - b).max() / h)


def _matrix(fields) -> np.ndarray:
    return _local(pygltflib.Node(**fields))[0]


def _doc(data: bytes) -> dict:
    if data[:4] == b"glTF":
        n = int.from_bytes(data[12:16], "little")
        return json.loads(data[20:20 + n])
    return json.loads(data)


CASES = {"armature-trs": ARMATURE, "z_up-matrix": Z_UP_MATRIX, "float32-matrix": FLOAT32_MATRIX,
         "shear-chain": SHEAR}


# ---------------------------------------------------------------------------
# reading, container
# ---------------------------------------------------------------------------

@pytest.mark.parametrize("case", list(CASES))
def test_reader_stores_the_ancestors_product(case):
    above = CASES[case]
    clip = read_gltf(make_gltf(above), "src.gltf")
    assert clip.skeleton.names == JOINTS
    rp = clip.extra["gltf_root_parent"]
    assert rp["name"] == above[-1]["name"]
    want = np.linalg.multi_dot([np.eye(4)] + [_matrix(f) for f in above])
    got = np.array(rp["matrix"]).reshape(4, 4).T
    assert np.abs(got - want).max() <= 1e-12 * max(1.0, np.abs(want).max())
    json.dumps(clip.extra["gltf_root_parent"])          # JSON-ready


def test_scene_root_and_skinless_files_store_nothing():
    assert "gltf_root_parent" not in read_gltf(make_gltf([]), "a.gltf").extra
    # identity ancestors: nothing to store either
    ident = [{"name": "Empty"}, {"name": "Unit", "matrix": np.eye(4).reshape(-1).tolist()}]
    assert "gltf_root_parent" not in read_gltf(make_gltf(ident), "b.gltf").extra
    # without skins the animated nodes and all their ancestors are read: roots are scene roots
    clip = read_gltf(make_gltf(ARMATURE, skin=False), "c.gltf")
    assert clip.skeleton.names[0] == "Armature" and "gltf_root_parent" not in clip.extra


@pytest.mark.parametrize("bad", [{"name": "Zero", "rotation": [0.0, 0.0, 0.0, 0.0]},
                                 {"name": "Flat", "scale": [1.0, 0.0, 1.0]},
                                 {"name": "Huge", "translation": [1e300, 0.0, 0.0]}],
                         ids=["zero-quaternion", "zero-scale", "huge"])
def test_bad_ancestors_are_dropped_with_a_warning(bad, capsys):
    errors.set_quiet(False)
    capsys.readouterr()
    clip = read_gltf(make_gltf([bad]), "bad.gltf")
    assert "gltf_root_parent" not in clip.extra and clip.skeleton.names == JOINTS
    assert "transform above the skeleton root is not kept" in capsys.readouterr().err


def test_malformed_extra_is_ignored_by_the_writers(capsys):
    clip = read_gltf(make_gltf([]), "a.gltf")
    plain = write_bvh(clip), write_gltf(clip)
    clip.extra["gltf_root_parent"] = {"matrix": [1.0, 2.0], "name": "x"}
    errors.set_quiet(False)
    capsys.readouterr()
    assert (write_bvh(clip), write_gltf(clip)) == plain
    assert capsys.readouterr().err.count("gltf_root_parent") == 2


def test_container_keeps_it():
    clip = read_gltf(make_gltf(ARMATURE), "src.gltf")
    data, _ = encode_clip(clip, step=1, bits=32)
    back = decode_bytes(data, "x.geoanim")
    assert back.extra["gltf_root_parent"] == clip.extra["gltf_root_parent"]


# ---------------------------------------------------------------------------
# writers without a base: BVH and skeleton-only glTF
# ---------------------------------------------------------------------------

@pytest.mark.parametrize("case", ["armature-trs", "z_up-matrix", "float32-matrix"])
def test_bvh_bakes_a_similarity(case, capsys):
    src = make_gltf(CASES[case])
    want = world_positions(src)
    clip = read_gltf(src, "src.gltf")
    errors.set_quiet(False)
    got = _bvh_world(clip)
    assert "similarity" not in capsys.readouterr().err
    # exact similarities to rounding; the float32 matrix's ~1e-8 non-orthogonality is not kept
    tol = 1e-7 if case == "float32-matrix" else 1e-9
    assert _rel(got, want) <= tol, _rel(got, want)
    # without the transform the pose would be far off (the test can fail)
    assert _rel(clip.world()[0], want) > 0.1
    # through the container (32-bit rotations, every frame a key)
    data, _ = encode_clip(clip, step=1, bits=32)
    assert _rel(_bvh_world(decode_bytes(data, "x.geoanim")), want) <= max(tol, 1e-8)


def test_cli_decode_to_bvh(tmp_path):
    src = tmp_path / "src.gltf"
    src.write_bytes(make_gltf(ARMATURE))
    want = world_positions(src.read_bytes())
    run_cli("decode", src, "-o", tmp_path / "direct.bvh", check=True)
    assert _rel(_bvh_world((tmp_path / "direct.bvh").read_bytes()), want) <= 1e-9
    run_cli("encode", src, "-o", tmp_path / "a.geoanim", "--step", "1", "--bits", "32", check=True)
    run_cli("decode", tmp_path / "a.geoanim", "-o", tmp_path / "dec.bvh", check=True)
    assert _rel(_bvh_world((tmp_path / "dec.bvh").read_bytes()), want) <= 1e-8


@pytest.mark.parametrize("above", [[{"name": "Squash", "translation": [5.0, 0.0, 0.0], "scale": [1.0, 2.0, 1.0]}],
                                   [{"name": "Mirror", "translation": [5.0, 0.0, 0.0], "scale": [-1.0, 1.0, 1.0]}]],
                         ids=["non-uniform", "mirror"])
def test_bvh_warns_and_bakes_the_nearest_similarity(above, capsys):
    clip = read_gltf(make_gltf(above), "src.gltf")
    errors.set_quiet(False)
    capsys.readouterr()
    got = _bvh_world(clip)
    err = capsys.readouterr().err
    assert err.count("not a similarity") == 1 and above[0]["name"] in err
    # documented: translation t, a rotation R (the nearest to L) and the mean scale |det|^(1/3),
    # i.e. got = t + s R p for the clip's positions p
    s = abs(np.prod(above[0]["scale"])) ** (1 / 3)
    p = clip.world()[0].reshape(-1, 3)
    R, _ = Rotation.align_vectors(got.reshape(-1, 3) - above[0]["translation"], s * p)
    assert _rel(got.reshape(-1, 3), above[0]["translation"] + s * R.apply(p)) <= 1e-9
    if above[0]["name"] == "Squash":           # L = diag(1, 2, 1): the nearest rotation is I
        assert R.magnitude() < 1e-9


@pytest.mark.parametrize("binary", [True, False], ids=["glb", "gltf"])
@pytest.mark.parametrize("case", list(CASES))
def test_skeleton_only_gltf_keeps_the_world_pose(case, binary):
    src = make_gltf(CASES[case])
    want = world_positions(src)
    clip = read_gltf(src, "src.gltf")
    out = write_gltf(clip, binary=binary)
    assert _rel(world_positions(out), want) <= 1e-6        # float32 tracks in both files
    doc = _doc(out)
    extra_nodes = doc["nodes"][len(JOINTS):]
    assert len(extra_nodes) == (2 if case == "shear-chain" else 1)
    assert doc["scenes"][0]["nodes"] == [len(JOINTS)] and extra_nodes[-1]["name"] == CASES[case][-1]["name"]
    assert ("matrix" in extra_nodes[0]) == (case == "float32-matrix")
    assert {c["target"]["node"] for c in doc["animations"][0]["channels"]} <= set(range(len(JOINTS)))
    # reading it back gives the same transform
    back = read_gltf(out, "out")
    a = np.array(back.extra["gltf_root_parent"]["matrix"])
    b = np.array(clip.extra["gltf_root_parent"]["matrix"])
    assert np.abs(a - b).max() <= 1e-12 * max(1.0, np.abs(b).max())
    assert back.extra["gltf_root_parent"]["name"] == clip.extra["gltf_root_parent"]["name"]


def test_skeleton_only_outputs_validate():
    outs = [write_gltf(read_gltf(make_gltf(CASES[c]), "s.gltf"), binary=b)
            for c in CASES for b in (True, False)]
    reports = validator.validate_many(outs, [f"o{i}.{'glb' if i % 2 == 0 else 'gltf'}" for i in range(len(outs))])
    for i, r in enumerate(reports):
        assert r["issues"]["numErrors"] == 0, (i, validator.errors(r)[:5])


def test_decode_with_base_is_unchanged(tmp_path):
    """With --base the base model keeps its own ancestors: no node is added and the
    world pose is the source's."""
    src = tmp_path / "src.gltf"
    src.write_bytes(make_gltf(Z_UP_MATRIX))
    want = world_positions(src.read_bytes())
    run_cli("encode", src, "-o", tmp_path / "a.geoanim", "--step", "1", "--bits", "32", check=True)
    run_cli("decode", tmp_path / "a.geoanim", "-o", tmp_path / "b.glb", "--base", src, check=True)
    out = (tmp_path / "b.glb").read_bytes()
    doc, sdoc = _doc(out), _doc(src.read_bytes())
    assert [n.get("name") for n in doc["nodes"]] == [n.get("name") for n in sdoc["nodes"]]
    assert doc["scenes"] == sdoc["scenes"]
    assert [{k: v for k, v in n.items() if k in ("matrix", "children")} for n in doc["nodes"][:2]] == \
        [{k: v for k, v in n.items() if k in ("matrix", "children")} for n in sdoc["nodes"][:2]]
    assert _rel(world_positions(out), want) <= 1e-6
    # and skeleton-only from the same container: one parent node, same world pose
    run_cli("decode", tmp_path / "a.geoanim", "-o", tmp_path / "c.glb", check=True)
    alone = (tmp_path / "c.glb").read_bytes()
    assert len(_doc(alone)["nodes"]) == len(JOINTS) + 1
    assert _rel(world_positions(alone), want) <= 1e-6


# ---------------------------------------------------------------------------
# corpus: CesiumMan (Z_UP > Armature > skeleton)
# ---------------------------------------------------------------------------

def test_cesium_man_bvh_includes_z_up():
    path = corpus_dir("gltf") / "khronos" / "CesiumMan" / "glTF-Binary" / "CesiumMan.glb"
    data = path.read_bytes()
    clip = read_clip(str(path))
    assert clip.extra["gltf_root_parent"]["name"] == "Armature"
    # the reference: the clip's local tracks (the reader's sampling) in the file's node tree,
    # the ancestors' matrices taken from the file with pygltflib
    g, _ = _load(data)
    parent = {c: p for p, n in enumerate(g.nodes) for c in (n.children or [])}
    root = clip.skeleton.gltf_nodes[0]
    above = np.eye(4)
    n = parent.get(root)
    while n is not None:
        above = _local(g.nodes[n])[0] @ above
        n = parent.get(n)
    assert np.abs(above - np.array(clip.extra["gltf_root_parent"]["matrix"]).reshape(4, 4).T).max() < 1e-12
    loc = np.zeros((clip.frames, clip.joints, 4, 4))
    loc[..., :3, :3] = (Rotation.from_quat(clip.rotations[..., [1, 2, 3, 0]].reshape(-1, 4)).as_matrix()
                        .reshape(clip.frames, clip.joints, 3, 3))
    loc[..., :3, 3] = clip.translations
    loc[..., 3, 3] = 1
    wm = np.empty_like(loc)
    for j, p in enumerate(clip.skeleton.parents):   # unit scales: BVH has none (CesiumMan's are 1 ± 1e-7)
        wm[:, j] = (above if p < 0 else wm[:, p]) @ loc[:, j]
    want = wm[..., :3, 3]
    got = _bvh_world(clip, clip.skeleton.names)
    assert _rel(got, want) <= 1e-9, _rel(got, want)
    assert _rel(clip.world()[0], want) > 0.1          # Z_UP matters
    # the skeleton-only GLB puts the character in the same place (float32 tracks)
    skel = read_gltf(write_gltf(clip), "skel.glb")
    m = np.array(skel.extra["gltf_root_parent"]["matrix"]).reshape(4, 4).T
    pos = skel.world()[0] @ m[:3, :3].T + m[:3, 3]
    assert _rel(pos, wm[..., :3, 3]) <= 1e-5


# ---------------------------------------------------------------------------
# Blender (skips without it): the armature transform shows in both importers
# ---------------------------------------------------------------------------

def test_blender_imports_agree(tmp_path):
    """A Mixamo-like file (Armature: scale 0.01, 90 deg about X, a translation),
    decoded skeleton-only: Blender's BVH and glTF importers pose every joint where
    the source's scene-world positions are."""
    from test_clients import blender_exe, check_bvh_in_blender, check_gltf_in_blender
    blender_exe()
    src = tmp_path / "src.gltf"
    src.write_bytes(make_gltf(ARMATURE))
    clip = read_gltf(src.read_bytes(), str(src))
    run_cli("decode", src, "-o", tmp_path / "out.bvh", check=True)
    run_cli("decode", src, "-o", tmp_path / "out.glb", check=True)
    # check_bvh_in_blender compares with the clip's FK moved by gltf_root_parent, the glTF
    # check with the FK moved by the output file's own parent nodes
    check_bvh_in_blender(tmp_path / "out.bvh", clip, tmp_path, frames=np.arange(F))
    check_gltf_in_blender(tmp_path / "out.glb", clip, tmp_path)
    # and the reference really is the source's world pose
    from test_clients import scene_world
    assert _rel(scene_world(clip)[0], world_positions(src.read_bytes())) <= 1e-9
