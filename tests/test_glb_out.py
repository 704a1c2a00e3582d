"""``geoanim encode X.glb -o Y.glb``: the whole model with compact animations.

On every corpus glTF model, ``samples/walk.glb`` and a generated model with a mesh and three
animations (``samples/make_samples.py``): Y is smaller than X, valid for the Khronos
glTF-Validator (0 errors, no warning X does not have), has every animation under its name, no
accessor or bufferView that nothing references, rotations stored as normalized integers where
the bound allows, and every animation within the bound at every source frame; Blender's glTF
importer plays every animation (one action each, the written key frames, the bone positions of
the source within the bound).  Also: the output-name rule and ``decode --base`` cleanliness.
"""

from __future__ import annotations

import json
import pathlib
import subprocess
import sys

import numpy as np
import pytest

from conftest import ROOT, SAMPLES, corpus_dir, run_cli

sys.path.insert(0, str(SAMPLES))

from geoanim.io.gltf import read_gltf  # noqa: E402
from geoanim.io.gltf_compact import DEFAULT_BOUND_REL  # noqa: E402
from geoanim.io.gltf_model import skeletal_animations  # noqa: E402
from geoanim.metrics import compare_clips  # noqa: E402

BLENDER_ACTIONS = pathlib.Path(__file__).resolve().parent / "blender" / "dump_actions.py"


def gltf_json(data: bytes) -> dict:
    if data[:4] == b"glTF":
        n = int.from_bytes(data[12:16], "little")
        return json.loads(data[20:20 + n])
    return json.loads(data)


def _models(tmp) -> list:
    out = sorted(corpus_dir("gltf/khronos").glob("*/glTF-Binary/*.glb"))
    out.append(SAMPLES / "walk.glb")
    import make_samples
    three = tmp / "ThreeAnimations.glb"
    three.write_bytes(make_samples.three_animation_model())
    out.append(three)
    return out


@pytest.fixture(scope="module")
def compact(tmp_path_factory):
    """{stem: (X path, Y path)} for every model, Y = ``geoanim encode X -o Y.glb``."""
    tmp = tmp_path_factory.mktemp("glb_out")
    res = {}
    for x in _models(tmp):
        y = tmp / f"{x.stem}.small.glb"
        run_cli("-q", "encode", x, "-o", y, check=True)
        res[x.stem] = (x, y)
    return res


def orphans(doc: dict) -> tuple[set, set]:
    """(accessor indices, bufferView indices) that nothing references."""
    used_acc = set()
    for m in doc.get("meshes", []):
        for p in m.get("primitives", []):
            used_acc |= set(p.get("attributes", {}).values())
            if "indices" in p:
                used_acc.add(p["indices"])
            for t in p.get("targets", []):
                used_acc |= set(t.values())
    for s in doc.get("skins", []):
        if "inverseBindMatrices" in s:
            used_acc.add(s["inverseBindMatrices"])
    for a in doc.get("animations", []):
        for s in a.get("samplers", []):
            used_acc |= {s["input"], s["output"]}
    used_view = {a["bufferView"] for a in doc.get("accessors", []) if "bufferView" in a}
    used_view |= {i["bufferView"] for i in doc.get("images", []) if "bufferView" in i}
    return (set(range(len(doc.get("accessors", [])))) - used_acc,
            set(range(len(doc.get("bufferViews", [])))) - used_view)


def test_output_name_rule(tmp_path):
    src = corpus_dir("gltf/khronos") / "RiggedSimple/glTF-Binary/RiggedSimple.glb"
    for name in ("oops.xyz", "oops.geoanim.tmp"):
        p = run_cli("encode", src, "-o", tmp_path / name)
        err = p.stderr.decode()
        assert p.returncode == 2 and err.count("\n") == 1 and err.startswith("geoanim: error: "), err
        assert "Traceback" not in err and not (tmp_path / name).exists()
    g = tmp_path / "w.geoanim"
    run_cli("-q", "encode", src, "-o", g, check=True)
    p = run_cli("encode", g, "-o", tmp_path / "w.glb", "--force")            # a container: decode it
    assert p.returncode == 2 and "geoanim decode" in p.stderr.decode() and not (tmp_path / "w.glb").exists()
    p = run_cli("encode", src, "-o", tmp_path / "s.glb", "--step", "4")      # container-only flag
    assert p.returncode == 2 and "--step" in p.stderr.decode() and not (tmp_path / "s.glb").exists()
    run_cli("-q", "encode", src, "-o", tmp_path / "w.bvh", check=True)          # .bvh: a BVH
    assert (tmp_path / "w.bvh").read_bytes().startswith(b"HIERARCHY")
    run_cli("-q", "encode", src, "-o", tmp_path / "w.gltf", check=True)         # .gltf: glTF JSON
    assert gltf_json((tmp_path / "w.gltf").read_bytes())["asset"]["version"] == "2.0"


def test_compact_models(compact):
    import validator
    reason = validator.available()
    if reason:
        pytest.skip(reason)
    names = sorted(compact)
    blobs = []
    for n in names:
        blobs += [compact[n][0].read_bytes(), compact[n][1].read_bytes()]
    reports = validator.validate_many(blobs)
    quantized = 0
    for k, n in enumerate(names):
        x, y = compact[n]
        xd, yd = x.read_bytes(), y.read_bytes()
        assert len(yd) < len(xd), f"{n}: {len(xd)} -> {len(yd)} bytes"
        rx, ry = reports[2 * k], reports[2 * k + 1]
        assert ry["issues"]["numErrors"] == 0, (n, validator.errors(ry)[:5])
        warn = lambda r: {m["code"] for m in r["issues"]["messages"] if m["severity"] == 1}  # noqa: E731
        assert warn(ry) <= warn(rx), (n, warn(ry) - warn(rx))
        dx, dy = gltf_json(xd), gltf_json(yd)
        assert [a.get("name") for a in dx["animations"]] == [a.get("name") for a in dy["animations"]]
        assert len(dy.get("buffers", [])) == 1
        assert orphans(dy) == (set(), set()), f"{n}: orphaned accessors / bufferViews {orphans(dy)}"
        assert len(dy.get("meshes", [])) == len(dx.get("meshes", []))
        assert len(dy.get("skins", [])) == len(dx.get("skins", []))
        out_types = [dy["accessors"][s["output"]]["componentType"]
                     for a in dy["animations"] for s in a["samplers"]]
        quantized += sum(t in (5120, 5122) for t in out_types)
        # every animation within the bound at every source frame, read back by name
        for i, ref in skeletal_animations(xd, str(x), base_dir=str(x.parent)):
            back = read_gltf(yd, str(y), animation=i, fps=ref.fps)
            # an explicit rate may add one held frame past the last key (float32 times)
            assert back.name == ref.name and back.frames in (ref.frames, ref.frames + 1)
            back = back.window(0, ref.frames)
            bound = DEFAULT_BOUND_REL * ref.skeleton.height()
            vv = compare_clips(ref, back)["vv_max"] or 0.0
            assert vv <= bound * (1 + 1e-6) + 1e-9, f"{n} animation {i}: vv {vv} > {bound}"
    assert quantized > 0, "no rotation stored as normalized integers"


def test_deterministic_and_bound(tmp_path, compact):
    x, y = compact["RiggedSimple"] if "RiggedSimple" in compact else compact["walk"]
    y2 = tmp_path / "again.glb"
    run_cli("-q", "encode", x, "-o", y2, check=True)
    assert y2.read_bytes() == y.read_bytes()
    y3 = tmp_path / "loose.glb"                                   # a looser bound: fewer bytes
    run_cli("-q", "encode", x, "-o", y3, "--max-error", "2%", check=True)
    assert len(y3.read_bytes()) < len(y.read_bytes())


def test_three_animations_container(tmp_path, compact):
    x, _ = compact["ThreeAnimations"]
    c = tmp_path / "three.geoanim"
    run_cli("-q", "encode", x, "-o", c, "--step", "8", "--interp", "geodesic", check=True)
    data = c.read_bytes()
    assert data[8:10] == b"\x02\x00"                             # version 2: several animations
    info = json.loads(run_cli("info", c, "--json", check=True).stdout)
    assert [a["name"] for a in info["animations"]] == ["Walk", "Run", "Idle"]
    out = tmp_path / "all.glb"
    run_cli("-q", "decode", c, "-o", out, "--base", x, check=True)
    doc = gltf_json(out.read_bytes())
    assert [a["name"] for a in doc["animations"]] == ["Walk", "Run", "Idle"]
    assert orphans(doc) == (set(), set())
    one = tmp_path / "run.bvh"
    run_cli("-q", "decode", c, "-o", one, "--animation", "Run", check=True)
    assert one.read_bytes().startswith(b"HIERARCHY")
    sel = tmp_path / "two.geoanim"                                # --animation repeatable
    run_cli("-q", "encode", x, "-o", sel, "--animation", "Idle", "--animation", "Walk",
            "--step", "8", "--interp", "geodesic", check=True)
    info = json.loads(run_cli("info", sel, "--json", check=True).stdout)
    assert [a["name"] for a in info["animations"]] == ["Walk", "Idle"]
    single = tmp_path / "walk.geoanim"                            # one animation: version 1
    run_cli("-q", "encode", x, "-o", single, "--animation", "Walk", "--step", "8", "--interp", "geodesic",
            check=True)
    assert single.read_bytes()[8:10] == b"\x01\x00"
    for bad in (data[:-1], data[:40] + bytes([data[40] ^ 1]) + data[41:]):   # truncated, flipped
        b = tmp_path / "bad.geoanim"
        b.write_bytes(bad)
        p = run_cli("decode", b, "-o", tmp_path / "bad.glb")
        err = p.stderr.decode()
        assert p.returncode == 2 and err.count("\n") == 1 and "Traceback" not in err, err
        assert not (tmp_path / "bad.glb").exists()


def test_decode_base_keeps_no_replaced_data(tmp_path):
    src = corpus_dir("gltf/khronos") / "CesiumMan/glTF-Binary/CesiumMan.glb"
    c = tmp_path / "c.geoanim"
    run_cli("-q", "encode", src, "-o", c, check=True)
    out = tmp_path / "d.glb"
    run_cli("-q", "decode", c, "-o", out, "--base", src, check=True)
    doc = gltf_json(out.read_bytes())
    assert orphans(doc) == (set(), set())
    # dense float frames (the source's own key count) in no more bytes than the source
    assert len(out.read_bytes()) <= src.stat().st_size


# ---------------------------------------------------------------------------
# Blender
# ---------------------------------------------------------------------------

def _blender_actions(path, frames, scene_fps, tmp_path) -> dict:
    from test_clients import blender_env, blender_exe
    exe = blender_exe()
    out = tmp_path / (path.name + ".actions.json")
    cmd = [exe, "-b", "--factory-startup", "--python-exit-code", "3", "--python", str(BLENDER_ACTIONS),
           "--", "--input", str(path), "--output", str(out), "--frames",
           ",".join(repr(float(f)) for f in frames), "--scene-fps", str(int(scene_fps))]
    p = subprocess.run(cmd, capture_output=True, timeout=300, env=blender_env(exe))
    if p.returncode == 4:
        pytest.skip("Blender's Python has no numpy")
    assert p.returncode == 0 and out.exists(), (p.stdout + p.stderr).decode(errors="replace")[-3000:]
    return json.loads(out.read_text())


@pytest.mark.parametrize("stem", ["CesiumMan", "RiggedSimple", "RiggedFigure", "walk", "ThreeAnimations"])
def test_compact_in_blender(stem, compact, tmp_path):
    """Blender imports one action per animation, with the written key frames, and plays each
    within the bound of the source at its frames (bone heads vs the source's FK)."""
    from test_clients import _parent_world, yup_to_blender
    if stem not in compact:
        pytest.skip(f"{stem} not in the corpus")
    x, y = compact[stem]
    xd, yd = x.read_bytes(), y.read_bytes()
    refs = skeletal_animations(xd, str(x), base_dir=str(x.parent))
    fps = refs[0][1].fps
    if any(abs(r.fps - fps) > 1e-9 for _, r in refs):
        pytest.skip("animations at different rates")
    scene_fps = int(round(fps)) if abs(fps - round(fps)) < 1e-9 and fps >= 1 else 24
    F = max(int(np.ceil(float(r.extra.get("gltf_time_offset", 0.0)) * fps - 1e-6)) + r.frames
            for _, r in refs)
    dump = _blender_actions(y, np.arange(F) / fps * scene_fps, scene_fps, tmp_path)
    doc = gltf_json(yd)
    actions = dump["actions"]
    assert len(actions) >= len(refs), (sorted(actions), [r.name for _, r in refs])
    for i, ref in refs:
        anim = doc["animations"][i]
        name = anim.get("name") or ""
        hits = [a for a in actions if name and a.startswith(name)] or \
               [a for a in actions if not name]
        assert hits, f"no Blender action for animation {name!r}: {sorted(actions)}"
        act = actions[hits[0]]
        times = set()
        for s in anim["samplers"]:
            a = doc["accessors"][s["input"]]
            off = a.get("byteOffset", 0) + doc["bufferViews"][a["bufferView"]].get("byteOffset", 0)
            bin_start = 20 + int.from_bytes(yd[12:16], "little") + 8
            t = np.frombuffer(yd, "<f4", a["count"], bin_start + off)
            times |= {round(float(v) * scene_fps, 3) for v in t}
        t0 = float(ref.extra.get("gltf_time_offset", 0.0))
        assert len(act["key_frames"]) == len(times), (name, len(act["key_frames"]), len(times))
        # pose: Blender's bone heads at the source frames vs the source's FK, in scene space
        frames = np.arange(ref.frames)
        k = np.round(t0 * fps + frames).astype(int)        # rows of the dump: frames / fps
        names = ref.skeleton.names
        heads = act["heads"]
        missing = [n for n in names if n not in heads]
        assert not missing, missing[:5]
        bpos = np.stack([np.asarray(heads[n])[k] for n in names], axis=1)
        pos = ref.world()[0]
        roots = np.nonzero(ref.skeleton.parents < 0)[0]
        root_of = np.arange(ref.joints)
        for j in range(ref.joints):
            p = ref.skeleton.parents[j]
            root_of[j] = j if p < 0 else root_of[p]
        scale = 1.0
        for r in roots:
            A = _parent_world(doc, names[r])
            sel = root_of == r
            pos[:, sel] = pos[:, sel] @ A[:3, :3].T + A[:3, 3]
            scale = abs(np.linalg.det(A[:3, :3])) ** (1 / 3)
        h = ref.skeleton.height()
        tol = (2 * DEFAULT_BOUND_REL + 1e-4) * h * scale
        dev = np.linalg.norm(bpos - yup_to_blender(pos), axis=-1).max()
        assert dev <= tol, f"{stem} {name!r}: Blender differs from the source by {dev:.3g} > {tol:.3g}"


# ---------------------------------------------------------------------------
# a real browser (three.js GLTFLoader + AnimationMixer in headless Chromium)
# ---------------------------------------------------------------------------

def test_compact_in_browser(compact, tmp_path):
    """three.js plays every animation of every Y within the bound of the source: joint positions
    and the virtual-vertex points (shell 2 % of the height) at ten times per animation, against
    the source's frames interpolated as its LINEAR samplers say (``test_browser.points_at``).
    Uses the browser harness of ``tests/test_browser.py`` / ``tests/browser/``."""
    check_in_browser(compact, tmp_path)


def check_in_browser(compact, tmp_path):
    """``compact``: {stem: (X path, Y path)}; see :func:`test_compact_in_browser`."""
    try:
        import test_browser as tb
    except ImportError:
        pytest.skip("the browser harness (tests/test_browser.py, tests/browser/) is not in this tree")
    node, chromium = tb._tools()
    stems = sorted(compact)
    files = tmp_path / "files"
    files.mkdir()
    for n in stems:
        (files / f"{n}.glb").write_bytes(compact[n][1].read_bytes())
    server = tb._Server(files)
    try:
        jsonl = tmp_path / "three.jsonl"
        p = subprocess.run([node, str(tb.PAGE_DIR / "run.cjs"), str(tb.TOOLS), chromium,
                            str(tmp_path / "profile"), str(jsonl), *[server.url(f"{n}.glb") for n in stems]],
                           capture_output=True, timeout=600)
        assert p.returncode == 0 and jsonl.exists(), (p.stdout + p.stderr).decode(errors="replace")[-3000:]
        results = [json.loads(x) for x in jsonl.read_text().splitlines() if x.strip()]
    finally:
        server.close()
    for n, res in zip(stems, results):
        x, _ = compact[n]
        assert "error" not in res, (n, res.get("error"))
        refs = dict(skeletal_animations(x.read_bytes(), str(x), base_dir=str(x.parent)))
        by_index = {a["index"]: a for a in res["animations"]}
        for i, ref in refs.items():
            anim = by_index[i]
            interps = {c.get("interpolation") for c in ref.extra.get("gltf_channels", [])}
            if interps != {"LINEAR"}:      # STEP / CUBICSPLINE sources: compared at frames above
                continue
            assert anim["name"] == (ref.name or f"animation_{i}")      # three.js names unnamed ones
            times = np.asarray(anim["times"], dtype=np.float64)
            h = ref.skeleton.height() * tb._scale(ref)
            shell = 0.02 * ref.skeleton.height()
            want = tb.points_at(ref, times, shell * tb._scale(ref))
            nodes = ref.skeleton.gltf_nodes
            got = np.stack([tb.three_points(anim["nodes"][str(k)], shell * tb._scale(ref)) for k in nodes],
                           axis=1)
            d = float(np.linalg.norm(got - want, axis=-1).max())
            tol = (DEFAULT_BOUND_REL * 1.05 + 1e-4) * h
            print(f"{n} animation {i} {ref.name!r}: max |three.js - source| = {d:.3g} (bound {tol:.3g})")
            assert d <= tol, f"{n} animation {i}: three.js differs from the source by {d:.3g} > {tol:.3g}"


def test_bvh_to_compact_glb(tmp_path):
    """``geoanim encode clip.bvh -o clip.glb``: the BVH skeleton as a glTF model with the
    compact animation, within the bound against the BVH itself; the ratio divides the MOTION
    section; the validator finds no error."""
    from geoanim.io.formats import read_clip, write_clip
    from geoanim.clip import Clip
    full = read_clip(str(SAMPLES / "walk.bvh"))
    n = 60
    clip = Clip(full.skeleton, full.fps, full.rotations[:n], full.translations[:n], None,
                full.animated_rotation, full.animated_translation, None, name="walk60f")
    src = tmp_path / "walk60f.bvh"
    src.write_bytes(write_clip(clip, "bvh"))
    out = tmp_path / "walk60f.glb"
    p = run_cli("encode", src, "-o", out, "--json", check=True)
    rec = json.loads(p.stdout)
    data = out.read_bytes()
    assert data[:4] == b"glTF" and len(data) < src.stat().st_size
    body = src.read_bytes()
    assert rec["source_bytes"] == len(body)
    assert rec["source_animation_bytes"] == len(body) - body.index(b"MOTION")
    ref = read_clip(str(src))
    back = read_gltf(data, str(out), fps=ref.fps)
    assert back.frames == ref.frames and list(back.skeleton.names) == list(ref.skeleton.names)
    m = compare_clips(ref, back)
    bound = DEFAULT_BOUND_REL * ref.skeleton.height()
    assert m["vv_max"] <= bound * (1 + 1e-6), (m["vv_max"], bound)
    import validator
    if validator.available() is None:
        rep = validator.validate_many([data])[0]
        assert rep["issues"]["numErrors"] == 0, validator.errors(rep)[:5]
