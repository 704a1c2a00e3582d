"""Issue 9: keyframes and bytes at an error bound, geoanim vs SLERP selection vs glTF-Transform.

For every corpus clip (BVH and GLB; clips longer than --window frames are cut to a window of
that many frames around the middle) and every bound E (default 2 % and 0.5 % of the skeleton
height, vv metric = ACL's virtual-vertex error, shell 2 % of the height):

* ``geoanim``  ``codec.encode_clip(clip, max_error=E)``: fitted geodesics, per-clip key times;
* ``slerp``    the same greedy selection and verification with SLERP (``keyselect.encode_bounded(...,
               fit=False)``), same container;
* ``gltf-tf``  ``gltf-transform resample in.glb out.glb --tolerance T`` on the clip written as a
               GLB with a key on every frame (``formats.write_clip(clip, "glb")``), read back at the
               source frame times; T is the largest tolerance (log-bisection) whose vv_max <= E.
               Keyframes: sum over rotation/translation/scale channels of the sampler input counts
               (``keys/ch`` = mean per channel); bytes: the animation's accessor bytes (float32
               inputs and outputs, uncompressed, as glTF stores them).

Every error is measured independently: decode (or read back) at the source rate, then
``evaluate.compare_clips`` over all frames.

Needs ``@gltf-transform/cli`` (the benchmark installs nothing)::

    npm install --prefix /opt/geoanim-peers @gltf-transform/cli

Run:  python benchmarks/error_bound.py [--window 300] [--bounds 2,0.5] [--clips SUBSTR,...]
"""

from __future__ import annotations

import argparse
import json
import os
import pathlib
import shutil
import struct
import subprocess
import sys
import tempfile
import time

import numpy as np

ROOT = pathlib.Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "src"))

from geoanim import codec, keyselect  # noqa: E402
from geoanim.evaluate import compare_clips  # noqa: E402
from geoanim.formats import read_clip, write_clip  # noqa: E402
from geoanim.gltf import read_gltf  # noqa: E402

CORPUS = pathlib.Path(os.environ.get("GEOANIM_CORPUS", ROOT.parent / "shared" / "corpus"))
PEERS = pathlib.Path(os.environ.get("GEOANIM_PEERS", "/opt/geoanim-peers"))


def window(clip, n):
    if clip.frames <= n:
        return clip
    a = (clip.frames - n) // 2
    return clip.window(a, a + n)


def gltf_transform():
    exe = PEERS / "node_modules" / ".bin" / "gltf-transform"
    if exe.exists():
        return str(exe)
    return shutil.which("gltf-transform")


def _glb_json(data: bytes) -> dict:
    n = struct.unpack("<I", data[12:16])[0]
    return json.loads(data[20:20 + n])


def animation_stats(glb: bytes):
    """(keyframes summed over channels, channels, animation accessor bytes) of animation 0."""
    doc = _glb_json(glb)
    anim = doc["animations"][0]
    acc = doc["accessors"]
    ncomp = {"SCALAR": 1, "VEC3": 3, "VEC4": 4}
    keys, used = 0, set()
    for ch in anim["channels"]:
        s = anim["samplers"][ch["sampler"]]
        keys += acc[s["input"]]["count"]
        used.add(s["input"])
        used.add(s["output"])
    nbytes = sum(acc[i]["count"] * ncomp[acc[i]["type"]] * 4 for i in used)
    return keys, len(anim["channels"]), nbytes


def resample_error(exe, clip, glb_in, tol, tmp):
    out = pathlib.Path(tmp) / f"out_{tol:.3e}.glb"
    p = subprocess.run([exe, "resample", glb_in, str(out), "--tolerance", f"{tol:.6g}"],
                       capture_output=True, timeout=600)
    if p.returncode != 0:
        raise RuntimeError(p.stderr.decode(errors="replace")[-500:])
    data = out.read_bytes()
    back = read_gltf(data, str(out), fps=clip.fps)
    n = min(back.frames, clip.frames)
    if back.frames != clip.frames:          # the last frame time may round differently
        back = window(back, n) if back.frames > n else back
    vv = compare_clips(clip, back)["vv_max"] if back.frames == clip.frames else float("nan")
    return vv, animation_stats(data)


def gltf_at_bound(exe, clip, E, cache, tmp, glb_in):
    """Largest tolerance (log-bisection over [1e-6, 1]) whose vv_max <= E."""
    def run(t):
        if t not in cache:
            cache[t] = resample_error(exe, clip, glb_in, t, tmp)
        return cache[t]
    lo, hi = -6.0, 0.0
    if run(10 ** lo)[0] > E:
        return None
    if run(10 ** hi)[0] <= E:
        return 10 ** hi, run(10 ** hi)
    for _ in range(7):
        mid = 0.5 * (lo + hi)
        if run(10 ** mid)[0] <= E:
            lo = mid
        else:
            hi = mid
    return 10 ** lo, run(10 ** lo)


def clips(filters):
    paths = sorted((CORPUS / "bvh").rglob("*.bvh")) + sorted((CORPUS / "gltf").rglob("*.glb"))
    if filters:
        paths = [p for p in paths if any(f in str(p) for f in filters)]
    return paths


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--window", type=int, default=300)
    ap.add_argument("--bounds", default="2,0.5", help="percent of the skeleton height (vv)")
    ap.add_argument("--clips", default="", help="comma-separated substrings of corpus paths")
    ap.add_argument("--no-gltf", action="store_true", help="skip the glTF-Transform column")
    ap.add_argument("--no-per-bone", action="store_true", help="skip the per-bone key measurement")
    a = ap.parse_args()
    bounds = [float(x) for x in a.bounds.split(",") if x]
    exe = None if a.no_gltf else gltf_transform()
    print(f"# python {' '.join(sys.argv)}")
    print(f"# cores: {os.cpu_count()}, windows of <= {a.window} frames, metric vv (shell 2 % of height)")
    if not a.no_gltf and exe is None:
        print("# glTF-Transform not found: npm install --prefix /opt/geoanim-peers @gltf-transform/cli")
    print("clip | frames | joints | E (% h) | geoanim keys / bytes / vv_rel | slerp keys / bytes / vv_rel"
          " | gltf-tf T / keys (keys/ch) / anim bytes / vv_rel | key-tracks per-clip K*T / per-bone alone"
          " / per-bone budget | geoanim s")
    tot = {}
    for path in clips([f for f in a.clips.split(",") if f]):
        try:
            clip = read_clip(str(path))
        except Exception as e:  # noqa: BLE001 - a benchmark reports and goes on
            print(f"{path.name} | skipped: {e}")
            continue
        if clip.frames < 3:
            print(f"{path.name} | {clip.frames} frames: skipped (nothing between keys)")
            continue
        clip = window(clip, a.window)
        h = clip.skeleton.height()
        cache = {}
        with tempfile.TemporaryDirectory() as tmp:
            glb_in = None
            if exe:
                glb_in = str(pathlib.Path(tmp) / "in.glb")
                pathlib.Path(glb_in).write_bytes(write_clip(clip, "glb"))
            for pct in bounds:
                E = pct / 100 * h
                t0 = time.perf_counter()
                data, rep = codec.encode_clip(clip, max_error=E)
                sec = time.perf_counter() - t0
                vg = compare_clips(clip, codec.decode_bytes(data))["vv_max"]
                ds, rs = keyselect.encode_bounded(clip, E, fit=False)
                vs = compare_clips(clip, codec.decode_bytes(ds))["vv_max"]
                col = "-"
                if exe:
                    try:
                        r = gltf_at_bound(exe, clip, E, cache, tmp, glb_in)
                    except Exception as e:  # noqa: BLE001
                        r, col = None, f"failed: {str(e)[:60]}"
                    if r is not None:
                        T, (vv, (keys, nch, nb)) = r
                        col = f"{T:.3g} / {keys} ({keys / nch:.1f}) / {nb} / {vv / h:.4f}"
                        t = tot.setdefault(pct, [0, 0, 0, 0, 0, 0, 0, 0, 0, 0])
                        t[4] += nb
                        t[5] += keys / nch
                        t[6] += 1
                    elif col == "-":
                        col = "not reached at T = 1e-6"
                pb = "-"
                t = tot.setdefault(pct, [0, 0, 0, 0, 0, 0, 0, 0, 0, 0])
                if not a.no_per_bone:
                    prob = keyselect.Problem(clip, "vv", None, 16)
                    m = rep["metrics"]
                    bb = np.array([x["beta"] for x in m])
                    gg = np.array([x["gamma"] for x in m])
                    ss = np.array([0 if x["side"] == "left" else 1 for x in m], dtype=np.int8)
                    kt = rep["keyframes"] * len(prob.keyed)
                    al = int(keyselect.per_bone_keys(prob, E, bb, gg, ss, "alone")[prob.keyed].sum())
                    bu = int(keyselect.per_bone_keys(prob, E, bb, gg, ss, "budget")[prob.keyed].sum())
                    pb = f"{kt} / {al} / {bu}"
                    t[7] += kt
                    t[8] += al
                    t[9] += bu
                t[0] += rep["keyframes"]
                t[1] += len(data)
                t[2] += rs["keyframes"]
                t[3] += len(ds)
                print(f"{path.name} | {clip.frames} | {clip.joints} | {pct:g} | {rep['keyframes']} / "
                      f"{len(data)} / {vg / h:.4f} | {rs['keyframes']} / {len(ds)} / {vs / h:.4f} | "
                      f"{col} | {pb} | {sec:.1f}", flush=True)
    for pct, t in tot.items():
        g = f", gltf-tf keys/ch sum {t[5]:.0f} anim bytes {t[4]} ({t[6]} clips)" if t[6] else ""
        p = f", key-tracks per-clip {t[7]} / per-bone alone {t[8]} / budget {t[9]}" if t[7] else ""
        print(f"# total at {pct:g} %: geoanim {t[0]} keys {t[1]} B, slerp {t[2]} keys {t[3]} B{g}{p}")


if __name__ == "__main__":
    main()
