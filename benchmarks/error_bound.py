"""Issue 9: keyframes and bytes at an error bound, geoanim vs SLERP selection vs glTF-Transform.

For every corpus clip (BVH and GLB; clips longer than --window frames are cut to a window of
that many frames around the middle) and every bound E (default 2 % and 0.5 % of the skeleton
height, vv metric = ACL's virtual-vertex error, shell 2 % of the height):

* ``geoanim``  ``codec.encode_clip(clip, max_error=E)``: per-clip key times, per-bone metrics
               chosen with the keys for the maximum error (``keyselect.select_metric_aware``),
               the smaller file of that and SLERP;
* ``slerp``    the same greedy selection and verification with SLERP (``keyselect.encode_bounded(...,
               fit=False)``), same container;
* ``mean-fit`` keys of the same selection with the metrics of the mean-error fit
               (``fit.fit_metrics`` on the SLERP keys; before verification), for comparison
               (``--no-mean-fit`` skips it);
* ``gltf-tf``  ``gltf-transform resample in.glb out.glb --tolerance T`` on the clip written as a
               GLB with a key on every frame (``formats.write_clip(clip, "glb")``), read back at the
               source frame times; T is the largest tolerance (log-bisection) whose vv_max <= E.
               Keyframes: sum over rotation/translation/scale channels of the sampler input counts
               (``keys/ch`` = mean per channel); bytes: the animation's accessor bytes (float32
               inputs and outputs, uncompressed, as glTF stores them).

Every error is measured independently: decode (or read back) at the source rate, then
``evaluate.compare_clips`` over all frames.

Per-bone key times (measurement only, the container stores common keys), as rotation
key-tracks (sum over keyed bones of their key count): ``per-clip K*T``; ``alone`` and
``budget`` (``keyselect.per_bone_keys``: optimistic / conservative estimates); ``removal``
(``keyselect.per_bone_removal``: realizable, each bone drops its own keys from the common ones
while the exact error with every bone at its own keys stays within the target).
``--per-bone-only`` prints just the SLERP per-clip keys vs ``removal`` (fast), checking the
bound on every frame.

Needs ``@gltf-transform/cli`` (the benchmark installs nothing)::

    npm install --prefix /opt/geoanim-peers @gltf-transform/cli

Run:  python benchmarks/error_bound.py [--window 300] [--bounds 2,0.5] [--clips SUBSTR,...]
      [--no-gltf] [--no-mean-fit] [--no-per-bone] [--per-bone-only]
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
from geoanim.container import unpack as ct_unpack  # noqa: E402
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
    ap.add_argument("--no-mean-fit", action="store_true", help="skip the mean-error-fit column")
    ap.add_argument("--per-bone-only", action="store_true",
                    help="only the per-bone measurement: SLERP per-clip keys vs the realizable "
                         "per-bone removal (keyselect.per_bone_removal), key-tracks and raw bytes")
    a = ap.parse_args()
    bounds = [float(x) for x in a.bounds.split(",") if x]
    if a.per_bone_only:
        return per_bone_only(a, bounds)
    exe = None if a.no_gltf else gltf_transform()
    print(f"# python {' '.join(sys.argv)}")
    print(f"# cores: {os.cpu_count()}, windows of <= {a.window} frames, metric vv (shell 2 % of height)")
    if not a.no_gltf and exe is None:
        print("# glTF-Transform not found: npm install --prefix /opt/geoanim-peers @gltf-transform/cli")
    print("clip | frames | joints | E (% h) | geoanim keys / bytes / vv_rel (metrics, rounds) | slerp keys"
          " / bytes / vv_rel | mean-fit keys | gltf-tf T / keys (keys/ch) / anim bytes / vv_rel"
          " | key-tracks per-clip K*T / per-bone alone / budget / removal | geoanim s / slerp s")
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
                t0 = time.perf_counter()
                ds, rs = keyselect.encode_bounded(clip, E, fit=False)
                sec_s = time.perf_counter() - t0
                vs = compare_clips(clip, codec.decode_bytes(ds))["vv_max"]
                me = rep["max_error"]
                how = f"{me['metrics_from']}, {me['metric_rounds']}"
                mf = "-"
                t = tot.setdefault(pct, [0] * 13)
                if not a.no_mean_fit and clip.frames > 2 and rs["keyframes"] < clip.frames:
                    prob = keyselect.Problem(clip, "vv", None, 16)
                    ks0, _ = keyselect.select_keys(prob, prob.target(E))
                    fit = keyselect._fit(clip, ks0, 16, "geodesic", "hybrid")
                    kmf, _ = keyselect.select_keys(prob, prob.target(E), fit.beta, fit.gamma, fit.side)
                    mf = str(len(kmf))
                    t[10] += len(kmf)
                    t[11] += len(ks0)
                col = "-"
                if exe:
                    try:
                        r = gltf_at_bound(exe, clip, E, cache, tmp, glb_in)
                    except Exception as e:  # noqa: BLE001
                        r, col = None, f"failed: {str(e)[:60]}"
                    if r is not None:
                        T, (vv, (keys, nch, nb)) = r
                        col = f"{T:.3g} / {keys} ({keys / nch:.1f}) / {nb} / {vv / h:.4f}"
                        t[4] += nb
                        t[5] += keys / nch
                        t[6] += 1
                    elif col == "-":
                        col = "not reached at T = 1e-6"
                pb = "-"
                if not a.no_per_bone:
                    prob = keyselect.Problem(clip, "vv", None, 16)
                    m = rep["metrics"]
                    bb = np.array([x["beta"] for x in m])
                    gg = np.array([x["gamma"] for x in m])
                    ss = np.array([0 if x["side"] == "left" else 1 for x in m], dtype=np.int8)
                    kt = rep["keyframes"] * len(prob.keyed)
                    al = int(keyselect.per_bone_keys(prob, E, bb, gg, ss, "alone")[prob.keyed].sum())
                    bu = int(keyselect.per_bone_keys(prob, E, bb, gg, ss, "budget")[prob.keyed].sum())
                    kf = np.asarray(ct_unpack(data).key_frames)
                    rm = keyselect.per_bone_removal(prob, kf, prob.target(E), bb, gg, ss)[0]
                    rm = int(rm[prob.keyed].sum())
                    pb = f"{kt} / {al} / {bu} / {rm}"
                    t[12] += rm
                    t[7] += kt
                    t[8] += al
                    t[9] += bu
                t[0] += rep["keyframes"]
                t[1] += len(data)
                t[2] += rs["keyframes"]
                t[3] += len(ds)
                print(f"{path.name} | {clip.frames} | {clip.joints} | {pct:g} | {rep['keyframes']} / "
                      f"{len(data)} / {vg / h:.4f} ({how}) | {rs['keyframes']} / {len(ds)} / {vs / h:.4f} | "
                      f"{mf} | {col} | {pb} | {sec:.1f} / {sec_s:.1f}", flush=True)
    for pct, t in tot.items():
        g = f", gltf-tf keys/ch sum {t[5]:.0f} anim bytes {t[4]} ({t[6]} clips)" if t[6] else ""
        p = (f", key-tracks per-clip {t[7]} / per-bone alone {t[8]} / budget {t[9]} / removal {t[12]}"
             if t[7] else "")
        m = f", mean-fit {t[10]} keys (its slerp {t[11]})" if t[11] else ""
        print(f"# total at {pct:g} %: geoanim {t[0]} keys {t[1]} B, slerp {t[2]} keys {t[3]} B "
              f"(geoanim/slerp keys {t[0] / max(t[2], 1):.3f}, bytes {t[1] / max(t[3], 1):.3f}){m}{g}{p}")


def per_bone_only(a, bounds):
    """Per clip and bound: the SLERP per-clip selection (K common keys, T keyed bones) vs the
    realizable per-bone removal from it (every bone drops keys while the clip's error with all
    bones at their own keys stays within the same target; checked here on every frame).
    Raw rotation bytes: 6.25 B per key-track (smallest-three, 16 bits); per bone plus a K-bit
    mask per keyed bone (its keys are a subset of the common ones)."""
    print(f"# python {' '.join(sys.argv)}")
    print("clip | frames | T | E (% h) | per-clip K / K*T / raw B | per-bone key-tracks / raw B + mask B"
          " | max err / target | s")
    tot = {}
    for path in clips([f for f in a.clips.split(",") if f]):
        try:
            clip = read_clip(str(path))
        except Exception as e:  # noqa: BLE001
            print(f"{path.name} | skipped: {e}")
            continue
        if clip.frames < 3:
            continue
        clip = window(clip, a.window)
        for pct in bounds:
            prob = keyselect.Problem(clip, "vv", None, 16)
            E = pct / 100 * clip.skeleton.height()
            tg = prob.target(E)
            t0 = time.perf_counter()
            k, _ = keyselect.select_keys(prob, tg)
            cnt, own = keyselect.per_bone_removal(prob, k, tg)
            sec = time.perf_counter() - t0
            T = len(prob.keyed)
            F = clip.frames
            allf = np.arange(F)
            rot = np.broadcast_to(clip.rotations[0], (F, clip.joints, 4)).copy()
            for ti, j in enumerate(prob.keyed):
                rot[:, j] = keyselect._bone_track(prob, ti, own[int(j)], 1.0, 1.0, 0, allf)
            i = np.clip(np.searchsorted(k, allf, side="right") - 1, 0, max(len(k) - 2, 0))
            w = ((allf - k[i]) / np.maximum(k[i + 1] - k[i], 1))[:, None, None]
            tra = prob.tra[k[i]] + w * (prob.tra[k[i + 1]] - prob.tra[k[i]])
            sca = None if prob.sca is None else prob.sca[k[i]] + w * (prob.sca[k[i + 1]] - prob.sca[k[i]])
            e = keyselect._errors_from(prob.src, "vv", allf, rot, tra, sca)
            kt, pbt = len(k) * T, int(cnt[prob.keyed].sum())
            mask = (T * len(k) + 7) // 8
            x = tot.setdefault(pct, [0, 0, 0, 0])
            x[0] += kt
            x[1] += pbt
            x[2] += mask
            x[3] += 1
            print(f"{path.name} | {F} | {T} | {pct:g} | {len(k)} / {kt} / {kt * 6.25:.0f} | {pbt} / "
                  f"{pbt * 6.25:.0f} + {mask} | {e.max() / tg if tg else 0:.4f} | {sec:.1f}", flush=True)
    for pct, x in tot.items():
        print(f"# total at {pct:g} %: key-tracks per-clip {x[0]} ({x[0] * 6.25:.0f} raw B), per-bone removal "
              f"{x[1]} ({x[1] * 6.25:.0f} raw B + {x[2]} B masks) = {x[1] / max(x[0], 1):.3f} of per-clip "
              f"({x[3]} clips)")


if __name__ == "__main__":
    main()
