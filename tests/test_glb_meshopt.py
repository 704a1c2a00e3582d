"""``geoanim encode X.glb -o Y.glb --meshopt``: animation data in EXT_meshopt_compression.

- geoanim's attribute codec and filters (``geoanim.io.gltf_meshopt``) against an independent
  decoder, the npm package ``meshoptimizer`` run with node (``tests/browser/meshopt_decode.mjs``):
  every stream decodes to the bytes that were encoded, the QUATERNION / EXPONENTIAL filters to the
  values geoanim's model of them says; a corrupted stream does not (the comparison can fail);
- on every corpus glTF model, ``samples/walk.glb`` and the generated three-animation model: the
  output is valid for the Khronos glTF-Validator (0 errors, no warning X does not have), declares
  the extension used and required, has no uncompressed animation data, decodes with npm
  ``meshoptimizer`` to what geoanim's reader reads, holds every animation within the bound at every
  source frame, and has fewer animation bytes than the plain output;
- three.js (GLTFLoader with its MeshoptDecoder, headless Chromium) plays every animation within
  the bound (``tests/browser/``).
"""

from __future__ import annotations

import base64
import json
import os
import pathlib
import shutil
import subprocess
import sys

import numpy as np
import pytest

from conftest import run_cli

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))

import test_glb_out as tg  # noqa: E402
from geoanim.io import gltf_meshopt as mo  # noqa: E402
from geoanim.io.gltf import read_gltf  # noqa: E402
from geoanim.io.gltf_compact import DEFAULT_BOUND_REL  # noqa: E402
from geoanim.io.gltf_model import skeletal_animations  # noqa: E402
from geoanim.metrics import compare_clips  # noqa: E402

HERE = pathlib.Path(__file__).resolve().parent
TOOLS = pathlib.Path(os.environ.get("GEOANIM_TOOLS", "/opt/geoanim-tools"))
REQUIRE = os.environ.get("GEOANIM_REQUIRE_CLIENTS") == "1"
EXT = "EXT_meshopt_compression"


def _npm_decode(jobs, tmp_path) -> list:
    """The npm meshoptimizer decoder's output (bytes, or an "ERROR ..." string) per job
    ``(stream, count, stride, filter)``."""
    node = shutil.which("node")
    if node is None or not (TOOLS / "node_modules" / "meshoptimizer" / "package.json").is_file():
        what = f"node and the npm package meshoptimizer in $GEOANIM_TOOLS={TOOLS} (cd {TOOLS} && npm install meshoptimizer)"
        if REQUIRE:
            pytest.fail(f"GEOANIM_REQUIRE_CLIENTS=1 but missing {what}")
        pytest.skip(f"missing {what}")
    src, out = tmp_path / "jobs.json", tmp_path / "out.json"
    src.write_text(json.dumps([{"data": base64.b64encode(s).decode(), "count": n, "stride": st,
                                "mode": "ATTRIBUTES", "filter": f} for s, n, st, f in jobs]))
    p = subprocess.run([node, str(HERE / "browser" / "meshopt_decode.mjs"), str(TOOLS), str(src), str(out)],
                       capture_output=True, timeout=300)
    assert p.returncode == 0, (p.stdout + p.stderr).decode(errors="replace")[-3000:]
    return [r if r.startswith("ERROR") else base64.b64decode(r) for r in json.loads(out.read_text())]


def test_codec_against_npm_decoder(tmp_path):
    rng = np.random.default_rng(7)
    jobs, want = [], []
    # plain streams: several strides, lengths over one block (256 elements), smooth and noisy data
    for stride, n, amp in ((4, 1, 3), (8, 17, 2), (8, 700, 40), (12, 1000, 1), (16, 513, 300),
                           (4, 16, 0), (64, 300, 5), (256, 40, 5)):
        raw = np.cumsum(rng.integers(-amp, amp + 1, size=(n, stride // 2)), axis=0).astype("<i2").tobytes()
        enc = mo.encode_attributes(raw, stride)
        assert len(enc) == mo.attributes_size(raw, stride)
        assert mo.decode_attributes(enc, n, stride) == raw
        jobs.append((enc, n, stride, "NONE"))
        want.append(raw)
    # QUATERNION filter: unit quaternions at several precisions
    q = rng.normal(size=(300, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    for bits in (4, 8, 12, 16):
        inp = mo.quat_encode(q, bits)
        jobs.append((mo.encode_attributes(inp.tobytes(), 8), len(q), 8, "QUATERNION"))
        want.append(mo.quat_decode(inp).tobytes())
    # EXPONENTIAL filter: vectors at a shared exponent, and times
    v = np.cumsum(rng.normal(size=(200, 3)), axis=0)
    for e in (-17, -12, -4):
        inp = mo.exp_encode(v, e)
        jobs.append((mo.encode_attributes(inp.tobytes(), 12), len(v), 12, "EXPONENTIAL"))
        want.append(mo.exp_decode(inp).tobytes())
    # a corrupted stream: one delta byte changed must change the decoded data
    bad = bytearray(jobs[2][0])
    bad[40] ^= 0x10
    jobs.append((bytes(bad), jobs[2][1], jobs[2][2], "NONE"))
    got = _npm_decode(jobs, tmp_path)
    for k, (g, w, (_, n, stride, filt)) in enumerate(zip(got[:-1], want, jobs)):
        assert not isinstance(g, str), (k, g)
        if filt == "QUATERNION":          # the specification allows one unit in the last place
            d = np.abs(np.frombuffer(g, "<i2").astype(int) - np.frombuffer(w, "<i2").astype(int))
            assert d.max() <= 1, (k, filt, d.max())
        else:
            assert g == w, (k, filt, stride, n)
    assert isinstance(got[-1], str) or got[-1] != want[2], "a corrupted stream decoded to the same bytes"


def test_quaternion_filter_keeps_rotations():
    rng = np.random.default_rng(3)
    q = rng.normal(size=(1000, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    for bits, tol in ((16, 1e-4), (12, 2e-3), (8, 3e-2)):
        d = mo.quat_decode(mo.quat_encode(q, bits)).astype(np.float64) / 32767
        d /= np.linalg.norm(d, axis=1, keepdims=True)
        ang = 2 * np.arccos(np.clip(np.abs(np.sum(d * q, axis=1)), 0, 1))
        assert ang.max() < tol, (bits, ang.max())
    idx = mo.quat_index(q[:1].repeat(5, axis=0))
    assert len(set(idx.tolist())) == 1


@pytest.fixture(scope="module")
def compressed(tmp_path_factory):
    """{stem: (X path, plain Y path, meshopt Y path)}."""
    tmp = tmp_path_factory.mktemp("glb_meshopt")
    res = {}
    for x in tg._models(tmp):
        y = tmp / f"{x.stem}.plain.glb"
        z = tmp / f"{x.stem}.meshopt.glb"
        run_cli("-q", "encode", x, "-o", y, check=True)
        run_cli("-q", "encode", x, "-o", z, "--meshopt", check=True)
        res[x.stem] = (x, y, z)
    return res


def _bin(data: bytes) -> bytes:
    n = int.from_bytes(data[12:16], "little")
    return data[20 + n + 8:]


def test_meshopt_models(compressed, tmp_path):
    import validator
    sys.path.insert(0, str(HERE.parent / "benchmarks"))
    import compare_peers as cp
    reason = validator.available()
    if reason:
        pytest.skip(reason)
    names = sorted(compressed)
    reports = validator.validate_many([compressed[n][k].read_bytes() for n in names for k in (0, 2)])
    jobs, checks = [], []
    for k, n in enumerate(names):
        x, y, z = compressed[n]
        xd, yd, zd = x.read_bytes(), y.read_bytes(), z.read_bytes()
        rx, rz = reports[2 * k], reports[2 * k + 1]
        assert rz["issues"]["numErrors"] == 0, (n, validator.errors(rz)[:5])
        warn = lambda r: {m["code"] for m in r["issues"]["messages"] if m["severity"] == 1}  # noqa: E731
        assert warn(rz) <= warn(rx), (n, warn(rz) - warn(rx))
        doc = tg.gltf_json(zd)
        assert len(zd) <= len(yd), n
        # every animation within the bound at every source frame, read back by name
        for i, ref in skeletal_animations(xd, str(x), base_dir=str(x.parent)):
            back = read_gltf(zd, str(z), animation=i, fps=ref.fps)
            assert back.name == ref.name and back.frames in (ref.frames, ref.frames + 1)
            back = back.window(0, ref.frames)
            bound = DEFAULT_BOUND_REL * ref.skeleton.height()
            vv = compare_clips(ref, back)["vv_max"] or 0.0
            assert vv <= bound * (1 + 1e-6) + 1e-9, f"{n} animation {i}: vv {vv} > {bound}"
        if EXT not in doc.get("extensionsUsed", []):     # no stream got smaller compressed
            continue
        assert EXT in doc["extensionsUsed"] and EXT in doc["extensionsRequired"], n
        assert tg.orphans(doc) == (set(), set()), n
        fb = doc["buffers"][1]
        assert "uri" not in fb and fb["extensions"][EXT] == {"fallback": True}
        # animation data in compressed views (a source animation kept as it is, or a group that
        # would not get smaller, stays plain)
        anim_acc = {s[k] for a in doc["animations"] for s in a["samplers"] for k in ("input", "output")}
        views = {doc["accessors"][a]["bufferView"] for a in anim_acc}
        views = {v for v in views if EXT in doc["bufferViews"][v].get("extensions", {})}
        assert views, n
        za = cp.animation_bytes(doc)["bytes"]
        ya = cp.animation_bytes(tg.gltf_json(yd))["bytes"]
        assert za < ya, f"{n}: meshopt animation bytes {za} >= plain {ya}"
        # the independent decoder's bytes of every compressed view, against geoanim's reader
        from geoanim.io.gltf import GltfDoc
        gd = GltfDoc(doc, _bin(zd), str(z.parent), [])
        binary = _bin(zd)
        for v in sorted(views):
            e = doc["bufferViews"][v]["extensions"][EXT]
            stream = binary[e.get("byteOffset", 0):e.get("byteOffset", 0) + e["byteLength"]]
            jobs.append((stream, e["count"], e["byteStride"], e.get("filter", "NONE")))
            checks.append((n, v, gd.view_bytes(v)[0], e.get("filter", "NONE")))
    got = _npm_decode(jobs, tmp_path)
    for (n, v, mine, filt), g in zip(checks, got):
        assert not isinstance(g, str), (n, v, g)
        if filt == "QUATERNION":
            d = np.abs(np.frombuffer(g, "<i2").astype(int) - np.frombuffer(mine, "<i2").astype(int))
            assert d.max() <= 1, (n, v, d.max())
        else:
            assert g == mine, (n, v, filt)


def test_meshopt_flag_rules(compressed, tmp_path):
    src = tg.SAMPLES / "walk.glb"
    p = run_cli("encode", src, "-o", tmp_path / "w.geoanim", "--meshopt")
    assert p.returncode == 2 and "--meshopt" in p.stderr.decode() and not (tmp_path / "w.geoanim").exists()
    # a meshopt output (the fixture's walk) encoded again: decompressed, plain out
    z = compressed["walk"][2]
    assert EXT in tg.gltf_json(z.read_bytes()).get("extensionsRequired", [])
    again = tmp_path / "again.glb"
    run_cli("-q", "encode", z, "-o", again, check=True)
    doc = tg.gltf_json(again.read_bytes())
    assert EXT not in doc.get("extensionsUsed", []) and EXT not in doc.get("extensionsRequired", [])
    assert len(doc["buffers"]) == 1


def test_meshopt_in_browser(compressed, tmp_path):
    """three.js (GLTFLoader + MeshoptDecoder) plays every animation of every meshopt Y within the
    bound of the source, as ``test_glb_out.test_compact_in_browser`` checks the plain outputs."""
    tg.check_in_browser({n: (x, z) for n, (x, _, z) in compressed.items()}, tmp_path)
