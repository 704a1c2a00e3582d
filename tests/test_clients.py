"""geoanim's outputs opened in real clients: Blender (its own BVH and glTF
importers) and the Khronos glTF-Validator.  See docs/clients.md.

What "agree" means here: the world position of every joint, read from
Blender's evaluated pose (``armature.matrix_world @ pose_bone.head`` after
``scene.frame_set(f)``), equals geoanim's forward kinematics
(``Clip.world()[0]``) mapped through the importer's axis conversion, within
``TOL_REL`` times the skeleton's height.  Both of Blender's importers convert
Y-up files to Blender's Z-up with the same map: ``(x, y, z) -> (x, -z, y)``
(BVH: ``axis_forward='-Z', axis_up='Y'``; glTF: its fixed Y-up to Z-up
conversion).  Blender evaluates in float32, hence a tolerance, not equality.

Frame mapping: Blender's BVH importer puts BVH frame ``k`` on Blender frame
``1 + k`` (``frame_start=1``, ``use_fps_scale=False``); its glTF importer puts
a key at ``t`` seconds on frame ``t * scene.render.fps``.

Tools: ``blender`` on PATH (Debian's Blender 3.4), the npm package
gltf-validator under ``$GEOANIM_TOOLS`` (default /opt/geoanim-tools).  A
missing tool skips these tests, unless ``GEOANIM_REQUIRE_CLIENTS=1`` (CI), where
it fails them.
"""

from __future__ import annotations

import json
import os
import pathlib
import shutil
import subprocess

import numpy as np
import pytest

from conftest import SAMPLES, corpus_dir, run_cli

BLENDER_SCRIPT = pathlib.Path(__file__).resolve().parent / "blender" / "dump_pose.py"
TOL_REL = 1e-4          # max |Blender - geoanim| / skeleton height
REQUIRE = os.environ.get("GEOANIM_REQUIRE_CLIENTS") == "1"


def _missing(what: str):
    msg = f"{what} (set GEOANIM_REQUIRE_CLIENTS=1 to make this a failure; see docs/clients.md)"
    if REQUIRE:
        pytest.fail(f"GEOANIM_REQUIRE_CLIENTS=1 but {what}")
    pytest.skip(msg)


def blender_exe() -> str:
    exe = shutil.which("blender")
    if exe is None:
        _missing("Blender is not installed (no `blender` on PATH)")
    return exe


# ---------------------------------------------------------------------------
# axis conversion and Blender runs
# ---------------------------------------------------------------------------

def yup_to_blender(p: np.ndarray) -> np.ndarray:
    """Blender's Y-up -> Z-up import map for points, ``(x, y, z) -> (x, -z, y)``.

    The BVH importer builds it with ``axis_conversion(from_forward='-Z',
    from_up='Y')`` (to Blender's forward ``Y``, up ``Z``); the glTF importer
    hard-codes it (``convert_loc``).  A rotation by +90 deg about X.
    """
    p = np.asarray(p, dtype=np.float64)
    return np.stack([p[..., 0], -p[..., 2], p[..., 1]], axis=-1)


def blender_env(exe: str) -> dict:
    """Environment for Blender.  Debian's Blender embeds the system libpython and
    lets Python find its home from the first ``python3`` on PATH: run from a
    virtualenv or pyenv, it would pick up *that* interpreter's standard library
    (and not Debian's numpy, which its glTF importer needs).  So Blender's own
    folder (``/usr/bin``, next to Debian's ``python3``) goes first on PATH, and
    our Python's variables are dropped."""
    env = {k: v for k, v in os.environ.items()
           if k not in ("PYTHONHOME", "PYTHONPATH", "VIRTUAL_ENV", "PYTHONSTARTUP")}
    env["PATH"] = os.path.dirname(exe) + os.pathsep + env.get("PATH", "")
    env["PYTHONNOUSERSITE"] = "1"
    return env


def run_blender(path, frames, tmp_path, scene_fps=None) -> dict:
    """Import ``path`` in headless Blender and dump world bone heads at Blender
    frame numbers ``frames`` (floats allowed).  One Blender process per call."""
    exe = blender_exe()
    out = pathlib.Path(tmp_path) / (pathlib.Path(path).name + ".pose.json")
    cmd = [exe, "-b", "--factory-startup", "--python-exit-code", "3", "--python", str(BLENDER_SCRIPT),
           "--", "--input", str(path), "--output", str(out),
           "--frames", ",".join(repr(float(f)) for f in frames)]
    if scene_fps is not None:
        cmd += ["--scene-fps", str(int(scene_fps))]
    p = subprocess.run(cmd, capture_output=True, timeout=300, env=blender_env(exe))
    log = (p.stdout + p.stderr).decode(errors="replace")
    if p.returncode == 4:  # dump_pose.NO_NUMPY_EXIT
        _missing("Blender's Python has no numpy, which its glTF importer needs "
                 "(Debian: apt-get install python3-numpy)")
    if p.returncode != 0 or not out.exists():
        raise AssertionError(f"Blender failed on {path} (exit {p.returncode}):\n{log[-4000:]}")
    return json.loads(out.read_text())


def sample_frames(frames: int, n: int = 40) -> np.ndarray:
    """Up to about ``n`` clip frame indices spread over ``[0, frames)``, always
    with the first two and the last, and odd as well as even indices."""
    k = np.unique(np.round(np.linspace(0, frames - 1, min(n, frames))).astype(int))
    extra = [0, 1, frames - 1, frames // 2 | 1]
    return np.unique(np.concatenate([k, [e for e in extra if 0 <= e < frames]]))


def blender_name(name: str) -> str:
    """The bone name Blender's BVH importer gives a joint: whitespace-separated
    words of the name joined by ``_``, at most 63 bytes."""
    return "_".join(name.split()).encode()[:63].decode(errors="ignore")


def blender_positions(dump: dict, names, where="heads") -> np.ndarray:
    """(frames, J, 3) Blender world positions of joints ``names``."""
    table = dump[where]
    cols = []
    missing = []
    for n in names:
        key = n if n in table else blender_name(n)
        if key not in table:
            missing.append(n)
            continue
        cols.append(np.asarray(table[key], dtype=np.float64))
    assert not missing, f"joints not found in Blender's import: {missing[:10]} (has {sorted(table)[:10]}...)"
    return np.stack(cols, axis=1)


def deviation(blender_pos: np.ndarray, geoanim_pos: np.ndarray, height: float):
    """Max over frames and joints of ``|Blender - convert(geoanim)| / height``,
    and the (frame row, joint) where it is."""
    d = np.linalg.norm(blender_pos - yup_to_blender(geoanim_pos), axis=-1) / height
    i = np.unravel_index(int(np.argmax(d)), d.shape)
    return float(d[i]), i


# ---------------------------------------------------------------------------
# Stage 1: Blender's BVH importer vs geoanim's BVH reader + forward kinematics
# ---------------------------------------------------------------------------

# walk60: XYZ channels everywhere, zero root OFFSET.  cmu1_jumping_jacks: mixed
# rotation orders (ZYX and ZXY joints).  AV_8Walk_Meredith: root OFFSET
# (11.27, 35.42, -54.33) non-zero together with root position channels, 120 fps.
# rokoko_jesse_dance: 60 joints, YXZ order, root OFFSET (0, 94, 0).
READER_CLIPS = [
    "games-105/walk60.bvh",
    "animated-drawings/cmu1_jumping_jacks.bvh",
    "pymo/AV_8Walk_Meredith_HVHA_Rep1.bvh",
    "animated-drawings/rokoko_jesse_dance.bvh",
]


def scene_world(clip):
    """``(positions (F, J, 3), scale)``: ``clip.world()[0]`` moved by the static glTF
    transform above its root (``clip.extra["gltf_root_parent"]``, which the BVH writer
    bakes into the root; identity when absent) and that transform's mean scale."""
    pos = clip.world()[0]
    rp = clip.extra.get("gltf_root_parent") if isinstance(clip.extra, dict) else None
    if not rp:
        return pos, 1.0
    m = np.asarray(rp["matrix"], dtype=np.float64).reshape(4, 4).T
    return pos @ m[:3, :3].T + m[:3, 3], abs(np.linalg.det(m[:3, :3])) ** (1 / 3)


def check_bvh_in_blender(bvh_path, clip, tmp_path, frames=None, label=""):
    """Import ``bvh_path`` in Blender and compare with ``clip`` (the clip the
    file is meant to hold) frame by frame; returns the max deviation / height."""
    F = clip.frames
    k = sample_frames(F) if frames is None else np.asarray(frames)
    dump = run_blender(bvh_path, 1 + k, tmp_path)          # BVH frame k -> Blender frame 1 + k
    assert dump["format"] == "bvh"
    (arm,) = dump["armatures"].values()
    # timing: every BVH frame is one Blender frame, 1 .. F; the scene rate is the file's
    act = arm["action"]
    assert act is not None, "Blender created no action"
    assert act["frame_range"] == [1.0, float(F)], (act["frame_range"], F)
    assert len(act["key_frames"]) == F and act["key_frames"][0] == 1.0 and act["key_frames"][-1] == float(F)
    blender_fps = dump["scene"]["fps"] / dump["scene"]["fps_base"]
    assert abs(blender_fps - clip.fps) <= 1e-5 * clip.fps, (blender_fps, clip.fps)
    # one bone per joint, same names, same parents
    names = clip.skeleton.names
    assert len(arm["bones"]) == len(names), (len(arm["bones"]), len(names))
    got_parent = dict(zip(arm["bones"], arm["parents"]))
    for j, n in enumerate(names):
        p = clip.skeleton.parents[j]
        assert got_parent[blender_name(n)] == (None if p < 0 else blender_name(names[p])), n
    pos, scale = scene_world(clip)
    pos = pos[k]
    bpos = blender_positions(dump, names)
    h = clip.skeleton.height() * scale
    dev, (fi, j) = deviation(bpos, pos, h)
    print(f"{label or bvh_path}: Blender vs geoanim FK over {len(k)} frames x {len(names)} joints: "
          f"max deviation / height = {dev:.3g} (frame {k[fi]}, joint {names[j]!r})")
    assert dev <= TOL_REL, (f"{bvh_path}: joint {names[j]!r} at frame {k[fi]} differs by {dev:.3g} x height "
                            f"(Blender {bpos[fi, j]}, geoanim {yup_to_blender(pos[fi, j])})")
    return dev, dump, k


@pytest.mark.parametrize("rel", READER_CLIPS)
def test_blender_bvh_importer_agrees_with_reader(rel, tmp_path):
    """Blender's BVH importer and geoanim's reader + FK place every joint at the
    same world position (after Blender's axis conversion) on a real clip."""
    from geoanim.io.formats import read_clip
    path = corpus_dir("bvh") / rel
    blender_exe()
    clip = read_clip(str(path))
    dev, dump, k = check_bvh_in_blender(path, clip, tmp_path)
    # The comparison can fail: compared with the clip one frame later (Blender frame
    # 1 + k against geoanim frame k + 1), the same data is far outside the tolerance.
    ok = k + 1 < clip.frames
    later = clip.world()[0][k[ok] + 1]
    off = np.linalg.norm(blender_positions(dump, clip.skeleton.names)[ok] - yup_to_blender(later),
                         axis=-1).max() / clip.skeleton.height()
    assert off > 10 * TOL_REL, "clip barely moves: the comparison would not notice an off-by-one frame"


def _edge_case_bvh(frames=12, seed=7) -> bytes:
    """A small BVH exercising the reader's corners against Blender: non-zero
    root OFFSET with position channels, position channels on a non-root joint,
    a joint with only ``Xposition``, a joint without channels, the rotation
    orders ZXY/YZX/XZY/YXZ/ZYX/XYZ, tabs and CRLF line ends.  (No joint has a
    strict subset of the rotation channels: Blender 3.4 then reads the
    missing angles from the *last value of the line*, a Blender bug.)"""
    rng = np.random.default_rng(seed)
    text = (
        "HIERARCHY\n"
        "ROOT Hips\n{\n\tOFFSET 1.5 90.0 -3.0\n"
        "\tCHANNELS 6 Xposition Yposition Zposition Zrotation Xrotation Yrotation\n"
        "\tJOINT Spine\n\t{\n\t\tOFFSET 0 10 0\n"
        "\t\tCHANNELS 6 Xposition Yposition Zposition Yrotation Zrotation Xrotation\n"
        "\t\tJOINT Head\n\t\t{\n\t\t\tOFFSET 0 12 1\n\t\t\tCHANNELS 3 Xrotation Zrotation Yrotation\n"
        "\t\t\tEnd Site\n\t\t\t{\n\t\t\t\tOFFSET 0 8 0\n\t\t\t}\n\t\t}\n\t}\n"
        "\tJOINT LeftLeg\n\t{\n\t\tOFFSET 8 -2 0\n\t\tCHANNELS 4 Xposition Yrotation Xrotation Zrotation\n"
        "\t\tJOINT LeftFoot\n\t\t{\n\t\t\tOFFSET 0 -40 2\n\t\t\tCHANNELS 3 Zrotation Yrotation Xrotation\n"
        "\t\t\tJOINT LeftToe\n\t\t\t{\n\t\t\t\tOFFSET 0 -3 10\n\t\t\t\tCHANNELS 0\n"
        "\t\t\t\tEnd Site\n\t\t\t\t{\n\t\t\t\t\tOFFSET 0 0 4\n\t\t\t\t}\n\t\t\t}\n\t\t}\n\t}\n"
        "\tJOINT RightLeg\n\t{\n\t\tOFFSET -8 -2 0\n\t\tCHANNELS 3 Xrotation Yrotation Zrotation\n"
        "\t\tEnd Site\n\t\t{\n\t\t\tOFFSET 0 -42 0\n\t\t}\n\t}\n}\n"
        f"MOTION\nFrames: {frames}\nFrame Time: 0.04\n"
    )
    counts = [6, 6, 3, 4, 3, 0, 3]
    lines = []
    for _ in range(frames):
        vals = []
        for c in counts:
            if c == 6:
                vals += list(rng.uniform(-20, 20, 3)) + list(rng.uniform(-180, 180, 3))
            elif c == 4:
                vals += [rng.uniform(-5, 5)] + list(rng.uniform(-180, 180, 3))
            elif c == 3:
                vals += list(rng.uniform(-180, 180, 3))
        lines.append(" ".join(f"{v:.6f}" for v in vals))
    return (text + "\n".join(lines) + "\n").replace("\n", "\r\n").encode()


def test_blender_bvh_importer_agrees_with_reader_on_edge_cases(tmp_path):
    """Position channels on non-root joints and partial position channels
    replace the OFFSET in both geoanim and Blender; every rotation order."""
    from geoanim.io.formats import read_clip
    blender_exe()
    path = tmp_path / "edge_cases.bvh"
    path.write_bytes(_edge_case_bvh())
    clip = read_clip(str(path))
    assert clip.frames == 12 and clip.joints == 7
    check_bvh_in_blender(path, clip, tmp_path, frames=np.arange(12))


# ---------------------------------------------------------------------------
# Stage 2: geoanim encode -> decode -> Blender
# ---------------------------------------------------------------------------

@pytest.fixture(scope="module")
def encoded(tmp_path_factory):
    """``encoded(src) -> path of src.geoanim``: `geoanim encode` with default
    options, once per source file for the whole module."""
    folder = tmp_path_factory.mktemp("encoded")
    done = {}

    def get(src) -> pathlib.Path:
        src = pathlib.Path(src)
        if src not in done:
            out = folder / f"{len(done)}_{src.stem}.geoanim"
            run_cli("encode", src, "-o", out, check=True)
            done[src] = out
        return done[src]
    return get


def _decoded(container: pathlib.Path, fps=None):
    """The decoded clip, in memory (what `geoanim decode` then writes)."""
    from geoanim.decode import decode_bytes
    return decode_bytes(container.read_bytes(), str(container), fps=fps)


CESIUM = "khronos/CesiumMan/glTF-Binary/CesiumMan.glb"


def _bvh_sources():
    # a BVH clip, the bundled sample, and a glTF clip (its rest rotations must be
    # baked into BVH channels, which have none)
    return [pytest.param("corpus", "games-105/walk60.bvh", id="walk60"),
            pytest.param("sample", "walk.bvh", id="sample-walk"),
            pytest.param("corpus-gltf", CESIUM, id="CesiumMan-glb")]


def _source(kind, rel) -> pathlib.Path:
    if kind == "corpus":
        return corpus_dir("bvh") / rel
    if kind == "corpus-gltf":
        return corpus_dir("gltf") / rel
    p = SAMPLES / rel
    assert p.is_file(), f"bundled sample {p} is missing"
    return p


@pytest.mark.parametrize("kind,rel", _bvh_sources())
def test_decoded_bvh_in_blender(kind, rel, tmp_path, encoded):
    """`geoanim decode` BVH at the source rate and at 2x: Blender's importer
    poses every joint where geoanim's FK of the decoded clip puts it, and
    Blender frame 1 + k is decoded frame k at both rates."""
    blender_exe()
    src = _source(kind, rel)
    container = encoded(src)
    clip1 = _decoded(container)
    fps2 = 2 * clip1.fps
    clip2 = _decoded(container, fps=fps2)
    out1, out2 = tmp_path / "decoded_1x.bvh", tmp_path / "decoded_2x.bvh"
    run_cli("decode", container, "-o", out1, check=True)
    run_cli("decode", container, "-o", out2, "--fps", repr(fps2), check=True)
    # 2x: one frame between every two source frames, same duration
    assert abs(clip2.duration - clip1.duration) <= 1.5 / fps2, (clip1.duration, clip2.duration)

    k1 = sample_frames(clip1.frames, 30)
    dev1, dump1, _ = check_bvh_in_blender(out1, clip1, tmp_path, frames=k1, label=f"{rel} decoded 1x")
    # 2x frames: the doubles of k1 (same instants as the 1x frames) and the odd ones between
    k2 = np.unique(np.concatenate([2 * k1, 2 * k1 + 1]))
    k2 = k2[k2 < clip2.frames]
    dev2, dump2, _ = check_bvh_in_blender(out2, clip2, tmp_path, frames=k2, label=f"{rel} decoded 2x")
    # timing across the two imports: Blender frame 1 + 2m at 2x shows the pose of Blender
    # frame 1 + m at 1x (the same instant m / fps)
    names = clip1.skeleton.names
    b1 = blender_positions(dump1, names)
    b2 = blender_positions(dump2, names)
    even = np.isin(k2, 2 * k1)
    m = k2[even] // 2
    rows1 = np.searchsorted(k1, m)
    h = clip1.skeleton.height() * scene_world(clip1)[1]
    d = np.linalg.norm(b2[even] - b1[rows1], axis=-1).max() / h
    assert d <= TOL_REL, f"2x Blender frame 1+2m differs from 1x frame 1+m by {d:.3g} x height"
    # and the frames between are new poses, not repeats (so a shift by one would be seen)
    odd = ~even
    between = np.linalg.norm(b2[odd] - yup_to_blender(scene_world(clip2)[0][k2[odd] - 1]),
                             axis=-1).max() / h
    assert between > 10 * TOL_REL, "in-between frames equal their neighbours: timing not tested"


# ---------------------------------------------------------------------------
# glTF: validator + Blender's glTF importer
# ---------------------------------------------------------------------------

def _gltf_json(data: bytes) -> dict:
    if data[:4] == b"glTF":
        n = int.from_bytes(data[12:16], "little")
        return json.loads(data[20:20 + n])
    return json.loads(data)


def _node_matrix(node: dict) -> np.ndarray:
    """Local 4x4 matrix of a glTF node (column-major ``matrix`` or T @ R @ S)."""
    if "matrix" in node:
        return np.asarray(node["matrix"], dtype=np.float64).reshape(4, 4).T
    from geoanim.core import quaternion as qm
    m = np.eye(4)
    x, y, z, w = node.get("rotation", [0.0, 0.0, 0.0, 1.0])
    m[:3, :3] = qm.to_matrix(np.array([w, x, y, z])) * np.asarray(node.get("scale", [1.0, 1.0, 1.0]))
    m[:3, 3] = node.get("translation", [0.0, 0.0, 0.0])
    return m


def _parent_world(doc: dict, name: str) -> np.ndarray:
    """World matrix of the parent of the node called ``name`` (identity for a
    scene root): geoanim's clips hold the skeleton from its root joint down, so
    their FK is in that parent's space, while Blender shows scene world space."""
    nodes = doc["nodes"]
    parent = {c: i for i, n in enumerate(nodes) for c in n.get("children", [])}
    hits = [i for i, n in enumerate(nodes) if n.get("name") == name]
    assert len(hits) == 1, f"{len(hits)} nodes named {name!r} in the output"
    m = np.eye(4)
    p = parent.get(hits[0])
    while p is not None:
        m = _node_matrix(nodes[p]) @ m
        p = parent.get(p)
    return m


def check_gltf_in_blender(path, clip, tmp_path, label=""):
    """Import glTF/GLB ``path`` in Blender and compare with ``clip`` (the clip
    written into it).  Frame f of the clip is at ``t0 + f / fps`` seconds in the
    file (``t0`` read back from the file) and Blender frame ``t * scene_fps``."""
    from geoanim.io.formats import read_clip
    back = read_clip(str(path))
    assert back.frames == clip.frames, (back.frames, clip.frames)
    assert abs(back.fps - clip.fps) <= 1e-6 * clip.fps, (back.fps, clip.fps)
    t0 = float(back.extra.get("gltf_time_offset", 0.0))
    scene_fps = max(1, int(round(clip.fps)))
    F = clip.frames
    k = sample_frames(F)
    bframes = (t0 + k / clip.fps) * scene_fps
    dump = run_blender(path, bframes, tmp_path, scene_fps=scene_fps)
    assert dump["format"] == "gltf" and dump["scene"]["fps"] == scene_fps

    # frame count and timing of the imported animation
    actions = [a["action"] for a in dump["armatures"].values() if a["action"]]
    actions += list(dump["object_actions"].values())
    assert actions, "Blender imported no animation"
    for act in actions:
        keys = np.asarray(act["key_frames"])
        assert len(keys) == F, f"Blender action {act['name']} has {len(keys)} key frames, clip has {F}"
        want = (t0 + np.arange(F) / clip.fps) * scene_fps
        assert np.abs(keys - want).max() <= 2e-3, "key times in Blender differ from f / fps"

    names = clip.skeleton.names
    in_heads = [n in dump["heads"] for n in names]
    assert all(in_heads) or not any(in_heads), "joints split between bones and objects"
    bpos = blender_positions(dump, names, "heads" if all(in_heads) else "objects")
    # geoanim FK, moved into scene world space by each root's parent transform
    doc = _gltf_json(pathlib.Path(path).read_bytes())
    pos = clip.world()[0][k]
    roots = np.nonzero(clip.skeleton.parents < 0)[0]
    root_of = np.arange(clip.joints)
    for j in range(clip.joints):
        p = clip.skeleton.parents[j]
        root_of[j] = j if p < 0 else root_of[p]
    scale = None
    for r in roots:
        A = _parent_world(doc, names[r])
        sel = root_of == r
        pos[:, sel] = pos[:, sel] @ A[:3, :3].T + A[:3, 3]
        if scale is None:  # the height in scene units: times the parent's (mean) scale
            scale = abs(np.linalg.det(A[:3, :3])) ** (1 / 3)
    h = clip.skeleton.height() * scale
    dev, (fi, j) = deviation(bpos, pos, h)
    print(f"{label or path}: Blender glTF vs geoanim FK over {len(k)} frames x {len(names)} joints: "
          f"max deviation / height = {dev:.3g} (frame {k[fi]}, joint {names[j]!r})")
    assert dev <= TOL_REL, (f"{path}: joint {names[j]!r} at frame {k[fi]} differs by {dev:.3g} x height "
                            f"(Blender {bpos[fi, j]}, geoanim {yup_to_blender(pos[fi, j])})")
    return dev, dump


def _gltf_cases():
    return [pytest.param("corpus-gltf", CESIUM, True, id="CesiumMan-into-base"),
            pytest.param("corpus-gltf", CESIUM, False, id="CesiumMan-skeleton-only"),
            pytest.param("sample", "walk.bvh", False, id="sample-walk-bvh-skeleton-only")]


@pytest.mark.parametrize("kind,rel,with_base", _gltf_cases())
def test_decoded_gltf_validator_and_blender(kind, rel, with_base, tmp_path, encoded):
    """`geoanim decode` GLB (into the source model with --base, or skeleton-only):
    the Khronos glTF-Validator reports 0 errors (for the .glb and the .gltf
    form), and Blender's glTF importer
    shows the clip's frame count and every joint where geoanim's FK puts it."""
    import validator
    blender_exe()
    reason = validator.available()
    if reason:                       # before the (slow) encode
        _missing(f"the glTF-Validator cannot run: {reason}")
    src = _source(kind, rel)
    container = encoded(src)
    clip = _decoded(container)
    out = tmp_path / "decoded.glb"
    base = ["--base", src] if with_base else []
    out_json = tmp_path / "decoded.gltf"     # the JSON form too (validator only)
    run_cli("decode", container, "-o", out, *base, check=True)
    run_cli("decode", container, "-o", out_json, *base, check=True)
    data = out.read_bytes()
    reports = validator.validate_many([data, out_json.read_bytes()], [out.name, out_json.name])
    for name, report in zip((out.name, out_json.name), reports):
        errs = validator.errors(report)
        assert report["issues"]["numErrors"] == 0, f"glTF-Validator errors in {name}: {errs[:10]}"
    doc = _gltf_json(data)
    if with_base:   # the model is kept: mesh and skin still there
        assert doc.get("meshes") and doc.get("skins"), "decode --base dropped the mesh or the skin"
    check_gltf_in_blender(out, clip, tmp_path, label=f"{rel} decoded to GLB" + (" (--base)" if with_base else ""))
