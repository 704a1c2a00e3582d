"""Issue 9: keyframes and bytes at an error bound, geoanim vs SLERP selection vs glTF-Transform.

For every corpus clip (BVH and GLB; clips longer than --window frames are cut to a window of
that many frames around the middle) and every bound E (default 2 % and 0.5 % of the skeleton
height, vv metric = ACL's virtual-vertex error, shell 2 % of the height):

* ``geoanim``  ``codec.encode_clip(clip, max_error=E)``: per-bone metrics chosen with the keys
               for the maximum error (``keyselect.select_metric_aware``) or SLERP, and per-clip or
               per-bone key times (KMSK key mask, container 1.1), whichever file is smallest;
               ``geoanim per-clip bytes``: the smallest per-clip file of the same run (what
               ``encode_bounded(..., per_bone=False)`` writes when no verification key is added);
               rotation key-tracks (sum over keyed bones of their key count) per clip / per bone;
* ``slerp``    the same selection and verification with SLERP (``keyselect.encode_bounded(...,
               fit=False)``): its per-bone (chosen if smaller) and per-clip bytes;
* ``mean-fit`` keys of the same selection with the metrics of the mean-error fit
               (``fit.fit_metrics`` on the SLERP keys; before verification), for comparison
               (only with ``--mean-fit``);
* ``gltf-tf``  ``gltf-transform resample in.glb out.glb --tolerance T`` on the clip written as a
               GLB with a key on every frame (``formats.write_clip(clip, "glb")``), read back at the
               source frame times; T is the largest tolerance (log-bisection) whose vv_max <= E.
               Keyframes: sum over rotation/translation/scale channels of the sampler input counts
               (``keys/ch`` = mean per channel); bytes: the animation's accessor bytes (float32
               inputs and outputs, uncompressed, as glTF stores them).

Every error is measured independently: decode (or read back) at the source rate, then
``metrics.compare_clips`` over all frames.

``--per-bone-only`` prints the earlier measurement: SLERP per-clip keys vs
``keyselect.per_bone_removal`` as rotation key-tracks and raw bytes, checking the bound on every
frame with each bone at its own keys (fast, no container).

Needs ``@gltf-transform/cli`` (the benchmark installs nothing)::

    npm install --prefix /opt/geoanim-peers @gltf-transform/cli

Run:  python benchmarks/error_bound.py [--window 300] [--bounds 2,0.5] [--clips SUBSTR,...]
      [--no-gltf] [--mean-fit] [--per-bone-only]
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

from geoanim.encoder import encode as codec  # noqa: E402
from geoanim.encoder import keyselect  # noqa: E402
from geoanim.format.container import unpack as ct_unpack  # noqa: E402
from geoanim.metrics import compare_clips  # noqa: E402
from geoanim.io.formats import read_clip, write_clip  # noqa: E402
from geoanim.io.gltf import read_gltf  # noqa: E402
from geoanim.decode import decode_bytes  # noqa: E402
from geoanim import metrics  # noqa: E402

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
    ap.add_argument("--mean-fit", action="store_true", help="add the mean-error-fit column")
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
    print("clip | frames | joints | E (% h) | geoanim keys / key times / bytes / vv_rel (metrics, rounds)"
          " | geoanim per-clip bytes | rotation key-tracks per-clip / per-bone"
          " | slerp keys / per-bone bytes / per-clip bytes / vv_rel"
          + (" | mean-fit keys" if a.mean_fit else "")
          + " | gltf-tf T / keys (keys/ch) / anim bytes / vv_rel | geoanim s / slerp s")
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
                vg = compare_clips(clip, decode_bytes(data))["vv_max"]
                t0 = time.perf_counter()
                ds, rs = keyselect.encode_bounded(clip, E, fit=False)
                sec_s = time.perf_counter() - t0
                vs = compare_clips(clip, decode_bytes(ds))["vv_max"]
                me, ms = rep["bounded"], rs["bounded"]
                if vg > E or vs > E:
                    print(f"# BOUND VIOLATED: {path.name} {pct} %: {vg / h:.6f} / {vs / h:.6f}")
                # the per-clip file: the smallest per-clip candidate (what encode_bounded(...,
                # per_bone=False) writes when its verification adds no key), else the chosen one's
                pc = min(x["bytes"] for x in me["candidates"]) if me["verify_rounds"] == 0 \
                    else me["bytes_per_clip"]
                kt = me["key_tracks"]
                kt_pb = kt["per-bone"] if me["key_times"] == "per-bone" else kt["per-clip"]
                how = f"{me['metrics_from']}, {me['metric_rounds']}"
                t = tot.setdefault(pct, {k: 0 for k in ("keys", "bytes", "pc", "ktc", "ktb", "sk", "sb",
                                                        "sc", "gb", "gk", "gn", "mf", "mfs", "rows", "pb")})
                t["rows"] += 1
                t["pb"] += me["key_times"] == "per-bone"
                mf = ""
                if a.mean_fit and clip.frames > 2 and rs["keyframes"] < clip.frames:
                    prob = keyselect.Problem(clip, "vv", None, 16)
                    ks0, _ = keyselect.select_keys(prob, prob.target(E))
                    fit = keyselect._fit(clip, ks0, 16, "geodesic", "hybrid")
                    kmf, _ = keyselect.select_keys(prob, prob.target(E), fit.beta, fit.gamma, fit.side)
                    mf = f" | {len(kmf)}"
                    t["mf"] += len(kmf)
                    t["mfs"] += len(ks0)
                col = "-"
                if exe:
                    try:
                        r = gltf_at_bound(exe, clip, E, cache, tmp, glb_in)
                    except Exception as e:  # noqa: BLE001
                        r, col = None, f"failed: {str(e)[:60]}"
                    if r is not None:
                        T, (vv, (keys, nch, nb)) = r
                        col = f"{T:.3g} / {keys} ({keys / nch:.1f}) / {nb} / {vv / h:.4f}"
                        t["gb"] += nb
                        t["gk"] += keys / nch
                        t["gn"] += 1
                    elif col == "-":
                        col = "not reached at T = 1e-6"
                t["keys"] += rep["keyframes"]
                t["bytes"] += len(data)
                t["pc"] += pc
                t["ktc"] += kt["per-clip"]
                t["ktb"] += kt_pb
                t["sk"] += rs["keyframes"]
                t["sb"] += len(ds)
                t["sc"] += ms["bytes_per_clip"]
                print(f"{path.name} | {clip.frames} | {clip.joints} | {pct:g} | {rep['keyframes']} / "
                      f"{me['key_times']} / {len(data)} / {vg / h:.4f} ({how}) | {pc} | "
                      f"{kt['per-clip']} / {kt_pb} | {rs['keyframes']} / {len(ds)} / "
                      f"{ms['bytes_per_clip']} / {vs / h:.4f}{mf} | {col} | {sec:.1f} / {sec_s:.1f}",
                      flush=True)
    for pct, t in tot.items():
        g = f", gltf-tf keys/ch sum {t['gk']:.0f} anim bytes {t['gb']} ({t['gn']} clips)" if t["gn"] else ""
        m = f", mean-fit {t['mf']} keys (its slerp {t['mfs']})" if t["mfs"] else ""
        print(f"# total at {pct:g} %: geoanim {t['keys']} keys {t['bytes']} B (per-bone chosen on "
              f"{t['pb']} of {t['rows']} rows; per-clip {t['pc']} B, per-bone/per-clip bytes "
              f"{t['bytes'] / max(t['pc'], 1):.3f}; rotation key-tracks {t['ktb']} of {t['ktc']}), "
              f"slerp {t['sk']} keys {t['sb']} B (per-clip {t['sc']} B), geoanim/slerp bytes "
              f"{t['bytes'] / max(t['sb'], 1):.3f}{m}{g}")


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
            e = metrics.frame_max_errors(prob.src, "vv", allf, rot, tra, sca)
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
