"""geoanim's glTF output in a real browser: three.js (GLTFLoader + AnimationMixer) in
headless Chromium.  See docs/clients.md.

For each corpus GLB (``$GEOANIM_CORPUS/gltf/khronos/*/glTF-Binary/*.glb``) and
``samples/walk.glb``: every animation ``geoanim encode --animation i``, then ``geoanim
decode --base`` into the model (the previous animation's output for the next one), so
the final GLB is the whole model (meshes, skins) with every animation geoanim's.  The page
``tests/browser/index.html`` loads that GLB with three.js, plays every animation with
an ``AnimationMixer`` at ten times from its first to its last key, and returns each
node's world matrix (``Object3D.matrixWorld`` after ``updateMatrixWorld``; no WebGL
renderer is created).  Python computes the same positions from geoanim's own
decode of the ``.geoanim`` file: the decoded frames interpolated at those times (slerp
of the local rotations, lerp of translations and scales, as the written LINEAR
samplers say), forward kinematics, and the static transform above the skeleton root
(``clip.extra["gltf_root_parent"]``).  Compared: every joint's world position, and
three points at ``0.1 x height`` along its world axes (so a bone that turns in place
counts too).  Agreement: max distance / skeleton height <= ``TOL_REL`` (three.js keeps
keyframes as float32).

Files are served by a Python HTTP server on 127.0.0.1 (a free port) from three
folders: the page, the ``three`` npm package and the outputs.  Chromium is driven by
``tests/browser/run.cjs`` with playwright-core.

Tools: ``node``, Debian's ``chromium`` (``$GEOANIM_CHROMIUM``, default the one on
PATH), the npm packages ``playwright-core`` and ``three`` under ``$GEOANIM_TOOLS``
(default /opt/geoanim-tools).  A missing tool skips, unless ``GEOANIM_REQUIRE_CLIENTS=1``
(CI), where it fails.
"""

from __future__ import annotations

import functools
import http.server
import json
import os
import pathlib
import shutil
import subprocess
import threading
import urllib.parse

import numpy as np
import pytest
from scipy.spatial.transform import Rotation, Slerp

from conftest import CORPUS, SAMPLES, run_cli

HERE = pathlib.Path(__file__).resolve().parent
PAGE_DIR = HERE / "browser"
TOOLS = pathlib.Path(os.environ.get("GEOANIM_TOOLS", "/opt/geoanim-tools"))
REQUIRE = os.environ.get("GEOANIM_REQUIRE_CLIENTS") == "1"
TOL_REL = 1e-4          # max |three.js - geoanim| / skeleton height
TIMES = 10              # evaluation times per animation

MODELS = sorted((CORPUS / "gltf" / "khronos").glob("*/glTF-Binary/*.glb")) + [SAMPLES / "walk.glb"]


def _missing(what: str):
    if REQUIRE:
        pytest.fail(f"GEOANIM_REQUIRE_CLIENTS=1 but {what}")
    pytest.skip(f"{what} (set GEOANIM_TOOLS / GEOANIM_CHROMIUM, or GEOANIM_REQUIRE_CLIENTS=1 to make "
                "this a failure; see docs/clients.md)")


def _tools():
    """(node, chromium) or skip / fail naming what is missing."""
    missing = []
    node = shutil.which("node")
    if node is None:
        missing.append("no `node` on PATH")
    chromium = os.environ.get("GEOANIM_CHROMIUM") or shutil.which("chromium")
    if not chromium or not os.access(chromium, os.X_OK):
        missing.append("no Chromium (`chromium` on PATH or $GEOANIM_CHROMIUM; Debian: apt-get install chromium)")
    for pkg in ("playwright-core", "three"):
        if not (TOOLS / "node_modules" / pkg / "package.json").is_file():
            missing.append(f"npm package {pkg} is not in $GEOANIM_TOOLS={TOOLS} "
                           f"(cd {TOOLS} && npm install {pkg})")
    if missing:
        _missing("; ".join(missing))
    return node, chromium


# ---------------------------------------------------------------------------
# a local HTTP server: /page/ (tests/browser), /three/ (the npm package), /files/ (outputs)
# ---------------------------------------------------------------------------

class _Handler(http.server.SimpleHTTPRequestHandler):
    roots: dict = {}

    def translate_path(self, path):
        path = urllib.parse.unquote(urllib.parse.urlsplit(path).path)
        head, _, rest = path.lstrip("/").partition("/")
        root = self.roots.get(head)
        if root is None:
            return str(PAGE_DIR / "does-not-exist")
        full = (root / rest).resolve()
        if full != root and root not in full.parents:     # no escaping the folder
            return str(PAGE_DIR / "does-not-exist")
        return str(full)

    def log_message(self, *args):
        pass


class _Server:
    def __init__(self, files_dir: pathlib.Path):
        roots = {"page": PAGE_DIR.resolve(), "three": (TOOLS / "node_modules" / "three").resolve(),
                 "files": files_dir.resolve()}
        handler = type("Handler", (_Handler,), {"roots": roots})
        self.httpd = http.server.ThreadingHTTPServer(("127.0.0.1", 0), handler)
        self.port = self.httpd.server_address[1]
        self.thread = threading.Thread(target=self.httpd.serve_forever, daemon=True)
        self.thread.start()

    def url(self, name: str) -> str:
        q = urllib.parse.urlencode({"file": "/files/" + name, "n": TIMES})
        return f"http://127.0.0.1:{self.port}/page/index.html?{q}"

    def close(self):
        self.httpd.shutdown()
        self.httpd.server_close()


# ---------------------------------------------------------------------------
# geoanim's side: positions at arbitrary times
# ---------------------------------------------------------------------------

def _root_parent(clip) -> np.ndarray:
    rp = clip.extra.get("gltf_root_parent") if isinstance(clip.extra, dict) else None
    if not rp:
        return np.eye(4)
    return np.asarray(rp["matrix"], dtype=np.float64).reshape(4, 4).T


def _time_offset(clip) -> float:
    """Where frame 0 is in the written file: the source's first key time (0 when negative)."""
    v = float(clip.extra.get("gltf_time_offset", 0.0)) if isinstance(clip.extra, dict) else 0.0
    return v if v >= 0 else 0.0


def points_at(clip, times, arm: float) -> np.ndarray:
    """(T, J, 4, 3) world points of ``clip``'s joints at file times ``times``: each
    joint's position and the points ``arm`` along its world x, y, z axes.  Frames are
    interpolated (slerp / lerp) like a LINEAR glTF sampler, then forward kinematics,
    then the transform above the root."""
    F = clip.frames
    u = np.clip((np.asarray(times, dtype=np.float64) - _time_offset(clip)) * clip.fps, 0, F - 1)
    ft = np.arange(F, dtype=np.float64)
    T, J = len(u), clip.joints
    rot = np.empty((T, J, 4))
    for j in range(J):
        q = clip.rotations[:, j]
        if F == 1:
            rot[:, j] = q[0]
            continue
        r = Slerp(ft, Rotation.from_quat(q[:, [1, 2, 3, 0]]))(u).as_quat()
        rot[:, j] = r[:, [3, 0, 1, 2]]

    def lerp(a):
        if F == 1:
            return np.repeat(a[:1], T, axis=0)
        return np.stack([np.stack([np.interp(u, ft, a[:, j, k]) for k in range(3)], axis=-1)
                         for j in range(J)], axis=1)

    tra = lerp(clip.translations)
    sca = None if clip.scales is None else lerp(clip.scales)
    moved = clip.copy_with(rotations=rot, translations=tra, scales=sca)
    pos, wrot, lin = moved.world()
    if lin is None:
        lin = Rotation.from_quat(wrot.reshape(-1, 4)[:, [1, 2, 3, 0]]).as_matrix().reshape(T, J, 3, 3)
    pts = np.concatenate([pos[:, :, None, :], pos[:, :, None, :] + arm * np.swapaxes(lin, -1, -2)], axis=2)
    m = _root_parent(clip)
    return pts @ m[:3, :3].T + m[:3, 3]


def three_points(matrices, arm: float) -> np.ndarray:
    """(T, 4, 3) the same points from three.js's column-major world matrices (T, 16)."""
    m = np.asarray(matrices, dtype=np.float64).reshape(-1, 4, 4).transpose(0, 2, 1)
    pos = m[:, :3, 3]
    return np.concatenate([pos[:, None, :], pos[:, None, :] + arm * np.swapaxes(m[:, :3, :3], -1, -2)], axis=1)


def _scale(clip) -> float:
    m = _root_parent(clip)
    return abs(np.linalg.det(m[:3, :3])) ** (1 / 3)


# ---------------------------------------------------------------------------
# the run: every model's decoded GLB through one Chromium
# ---------------------------------------------------------------------------

def _animation_count(path: pathlib.Path) -> int:
    data = path.read_bytes()
    n = int.from_bytes(data[12:16], "little")
    return len(json.loads(data[20:20 + n])["animations"])


@pytest.fixture(scope="module")
def browser_results(tmp_path_factory):
    node, chromium = _tools()
    models = [m for m in MODELS if m.is_file()]
    if not any(CORPUS in m.parents for m in models):
        _missing(f"no corpus GLB under {CORPUS / 'gltf' / 'khronos'} (set GEOANIM_CORPUS)")
    work = tmp_path_factory.mktemp("browser")
    outs = {}
    for m in models:
        base, encs = m, []
        for i in range(_animation_count(m)):
            enc = work / f"{m.stem}.{i}.geoanim"
            out = work / f"{m.stem}.decoded{i}.glb"
            run_cli("-q", "encode", m, "--animation", i, "-o", enc, check=True)
            run_cli("-q", "decode", enc, "-o", out, "--base", base, check=True)
            base = out
            encs.append(enc)
        outs[m] = (encs, base)
    server = _Server(work)
    try:
        jsonl = work / "three.jsonl"
        urls = [server.url(outs[m][1].name) for m in models]
        p = subprocess.run([node, str(PAGE_DIR / "run.cjs"), str(TOOLS), chromium,
                            str(work / "chromium-profile"), str(jsonl), *urls],
                           capture_output=True, timeout=600)
        log = (p.stdout + p.stderr).decode(errors="replace")
        if p.returncode != 0 or not jsonl.exists():
            raise AssertionError(f"Chromium / playwright run failed (exit {p.returncode}):\n{log[-4000:]}")
        lines = [json.loads(x) for x in jsonl.read_text().splitlines() if x.strip()]
    finally:
        server.close()
    return {m: (outs[m][0], outs[m][1], res) for m, res in zip(models, lines)}


@pytest.mark.parametrize("model", MODELS, ids=lambda p: p.stem)
def test_three_js_agrees_with_geoanim_decode(model, browser_results):
    from geoanim.io.formats import read_clip
    if model not in browser_results:
        _missing(f"{model} is not there")
    encs, out, res = browser_results[model]
    assert "error" not in res, f"{model.name}: the page failed: {res['error']}\n{res.get('console')}"
    assert len(res["animations"]) == len(encs)
    for anim in res["animations"]:
        i = anim["index"]
        dec = read_clip(str(encs[i]))                 # geoanim's own decode, at the source rate
        assert dec.name == anim["name"] or not dec.name
        times = np.asarray(anim["times"], dtype=np.float64)
        assert len(times) == TIMES
        # the animation spans the decoded frames, from the source's first key time
        assert times[0] == pytest.approx(_time_offset(dec), abs=1e-6)
        assert times[-1] == pytest.approx(_time_offset(dec) + (dec.frames - 1) / dec.fps, abs=1e-5)
        h = dec.skeleton.height() * _scale(dec)
        want = points_at(dec, times, 0.1 * h)
        nodes = dec.skeleton.gltf_nodes
        missing = [n for n in nodes if str(n) not in anim["nodes"]]
        assert not missing, f"three.js scene has no object for nodes {missing[:10]}"
        got = np.stack([three_points(anim["nodes"][str(n)], 0.1 * h) for n in nodes], axis=1)
        d = np.linalg.norm(got - want, axis=-1) / h                      # (T, J, 4)
        dp = float(d[:, :, 0].max())
        k, j, a = np.unravel_index(int(np.argmax(d)), d.shape)
        print(f"{model.name} animation {i} {anim['name']!r}: {len(times)} times x {len(nodes)} joints, "
              f"max |three.js - geoanim decode| / height: positions {dp:.3g}, with axis points "
              f"{d[k, j, a]:.3g} (t = {times[k]:.4f} s, joint {dec.skeleton.names[j]!r}; three r{res.get('three')})")
        assert d[k, j, a] <= TOL_REL, (f"{model.name} animation {i}: joint {dec.skeleton.names[j]!r} at "
                                       f"t = {times[k]:.4f} s, point {a}: three.js {got[k, j, a]}, "
                                       f"geoanim {want[k, j, a]}")
        # the motion is really there: the animated joints' points move in three.js
        if dec.animated_rotation.any() or dec.animated_translation.any():
            assert np.ptp(got, axis=0).max() > 1e-3 * h
