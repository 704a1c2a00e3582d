"""Issue 10: the smooth mode against the piecewise geodesic at equal file size.

The smooth mode stores fitted key rates (rotations: VRAT; translations: TRAT) besides the keys,
so comparing it with other methods on the *same keys* flatters it.  This benchmark compares
containers by size: for every corpus BVH clip (cut to a window of ``--window`` frames around the
middle) and every key step of each mode (``--geodesic-steps``, ``--smooth-steps``) it writes the
container with ``codec.encode_clip(clip, step=S, interp=MODE)`` (default flags otherwise),
decodes it at the source rate and measures over **all** frames (keys too, so that different key
sets are comparable) with ``metrics.compare_clips``: ``q_rot_deg``, ``q_loc_rel`` and
``vv_max_rel`` (the virtual-vertex maximum / height).

Equal-size comparison: for each smooth container, the geodesic error at the same byte count is
interpolated (piecewise linear in log bytes and log error) between the geodesic containers of the
clip; rows outside the geodesic byte range are left out.  Printed per clip and, per smooth step,
the geometric mean over clips of smooth error / geodesic error at equal bytes (below 1: the
smooth mode is more accurate for the same size) and the number of clips where it is below 1.

Against Squad and RotationSpline at equal size: each geodesic container's keys (quantized, as
decoded) are also interpolated by ``squad`` and ``spline``, with their own translation rules
(``interpolation.interpolate_vectors``, as ``geoanim eval`` does by default), and charged the
size of that container with one metric for every bone (``beta = gamma = 1``: what a key-only
codec would store; the per-bone metric section then compresses to almost nothing).  The smooth
error is compared with theirs at equal bytes in the same way.

``--fixed-rate-steps``: store the smooth mode's rates with the fixed steps ``2^-7`` rad and
``2^-12 · translation_scale`` at every key spacing (the rule before ``quantize.rate_quanta``), to
compare the two rules.

Run:  python benchmarks/rate_smooth.py [--window 600] [--clips SUBSTR,...]
      [--geodesic-steps 2,3,4,6,8,12] [--smooth-steps 4,6,8,12,16] [--fixed-rate-steps]
"""

from __future__ import annotations

import argparse
import os
import pathlib
import sys
import time
import warnings

import numpy as np

ROOT = pathlib.Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "src"))

from geoanim.encoder import encode as codec  # noqa: E402
from geoanim.format import container as ct  # noqa: E402
from geoanim.curves import interpolation as ip  # noqa: E402
from geoanim.metrics import compare_clips  # noqa: E402
from geoanim.io.formats import read_clip  # noqa: E402
from geoanim.decode import decode_bytes  # noqa: E402
from geoanim.encoder import contents
from geoanim.format import quantize  # noqa: E402
from geoanim import metrics  # noqa: E402

CORPUS = pathlib.Path(os.environ.get("GEOANIM_CORPUS", ROOT.parent / "shared" / "corpus")).resolve()
METRICS = ("q_rot_deg", "q_loc_rel", "vv_max_rel")
KEY_ONLY = ("squad", "spline")


def errors_of(clip, rec):
    m = compare_clips(clip, rec)
    h = clip.skeleton.height()
    return {"q_rot_deg": m["q_rot_deg"], "q_loc_rel": m["q_loc_rel"],
            "vv_max_rel": m["vv_max"] / h if h > 0 else m["vv_max"]}


def key_only(clip, data):
    """``{method: row}`` for Squad and RotationSpline on the keys of the (geodesic) container
    ``data``, each row with the bytes of that container at ``beta = gamma = 1``."""
    c = ct.unpack(data)
    c.beta, c.gamma, c.side = np.ones_like(c.beta), np.ones_like(c.gamma), np.zeros_like(c.side)
    size = len(ct.pack(c))
    dec = decode_bytes(data)                  # at the source rate: the keys exactly
    kf = np.asarray(c.key_frames)
    t = clip.times
    kt = t[kf]
    out = {}
    for m in KEY_ONLY:
        rec = clip.copy_with(
            rotations=ip.interpolate(m, kt, dec.rotations[kf], t),
            translations=ip.interpolate_vectors(kt, dec.translations[kf], t, method=m),
            scales=None if dec.scales is None else ip.interpolate_vectors(kt, dec.scales[kf], t))
        out[m] = dict(errors_of(clip, rec), bytes=size)
    return out


def measure(clip, mode, step):
    t0 = time.perf_counter()
    data, _ = codec.encode_clip(clip, step=step, interp=mode)
    enc = time.perf_counter() - t0
    row = dict(errors_of(clip, decode_bytes(data)), bytes=len(data), encode_s=enc)
    if mode == "geodesic":
        row["key_only"] = key_only(clip, data)
    return row


def at_bytes(rows, b, metric):
    """Geodesic ``metric`` at ``b`` bytes: log-log interpolation between the geodesic rows
    (None outside their byte range or where an error is 0)."""
    pts = sorted((r["bytes"], r[metric]) for r in rows)
    xs = np.log([p[0] for p in pts])
    ys = [p[1] for p in pts]
    if not (xs[0] <= np.log(b) <= xs[-1]) or min(ys) <= 0:
        return None
    return float(np.exp(np.interp(np.log(b), xs, np.log(ys))))


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--window", type=int, default=600)
    ap.add_argument("--clips", default="", help="comma-separated substrings of corpus paths")
    ap.add_argument("--geodesic-steps", default="2,3,4,6,8,12")
    ap.add_argument("--smooth-steps", default="4,6,8,12,16")
    ap.add_argument("--fixed-rate-steps", action="store_true",
                    help="the fixed rate steps of earlier versions instead of quantize.rate_quanta")
    args = ap.parse_args(argv)
    if args.fixed_rate_steps:
        def fixed(kf, clip, key_t, keyed):
            return (ct.RATE_QUANTUM, min(quantize.TRANSLATION_RATE_QUANTUM
                                         * quantize.translation_scale(clip, key_t, keyed), ct.TRAT_QUANTUM_MAX))
        quantize.rate_quanta = fixed
    print("$ python benchmarks/rate_smooth.py " + " ".join(argv if argv is not None else sys.argv[1:]))
    print(f"cores: {os.cpu_count()}", flush=True)
    if not CORPUS.is_dir():
        sys.exit(f"corpus not found: {CORPUS} (set GEOANIM_CORPUS)")
    gsteps = [int(s) for s in args.geodesic_steps.split(",")]
    ssteps = [int(s) for s in args.smooth_steps.split(",")]
    want = [s for s in args.clips.split(",") if s]
    paths = [p for p in sorted((CORPUS / "bvh").rglob("*.bvh"))
             if not want or any(w in str(p) for w in want)]
    ratios = {s: {m: [] for m in METRICS} for s in ssteps}
    vs_key = {k: {s: {m: [] for m in METRICS} for s in ssteps} for k in KEY_ONLY}
    enc_t = {"geodesic": 0.0, "smooth": 0.0}
    for p in paths:
        rel = p.relative_to(CORPUS)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            try:
                clip = read_clip(str(p))
            except Exception as e:                       # noqa: BLE001 (report and go on)
                print(f"{rel}: skipped ({e})")
                continue
        if clip.frames > args.window:
            a = (clip.frames - args.window) // 2
            clip = clip.window(a, a + args.window)
        if clip.frames < 2 * max(ssteps + gsteps) or not np.any(clip.animated_rotation):
            print(f"{rel}: skipped ({clip.frames} frames)")
            continue
        geo = [measure(clip, "geodesic", s) for s in gsteps]
        smo = [measure(clip, "smooth", s) for s in ssteps]
        enc_t["geodesic"] += sum(r["encode_s"] for r in geo)
        enc_t["smooth"] += sum(r["encode_s"] for r in smo)
        print(f"{rel} ({clip.frames} frames, {clip.joints} joints)")
        for mode, steps, rows in (("geodesic", gsteps, geo), ("smooth", ssteps, smo)):
            for s, r in zip(steps, rows):
                line = (f"  {mode:8s} step {s:2d} {r['bytes']:7d} B  q_rot {r['q_rot_deg']:.4f}  "
                        f"q_loc_rel {r['q_loc_rel']:.3e}  vv_max_rel {r['vv_max_rel']:.3e}")
                if mode == "smooth":
                    rr = []
                    for m in METRICS:
                        g = at_bytes(geo, r["bytes"], m)
                        if g is not None and r[m] > 0:
                            ratios[s][m].append(r[m] / g)
                            rr.append(f"{m} {r[m] / g:.3f}")
                    if rr:
                        line += "  | vs geodesic at equal bytes: " + ", ".join(rr)
                    for k in KEY_ONLY:
                        rows = [g["key_only"][k] for g in geo]
                        for m in METRICS:
                            o = at_bytes(rows, r["bytes"], m)
                            if o is not None and r[m] > 0:
                                vs_key[k][s][m].append(r[m] / o)
                print(line, flush=True)
                if mode == "geodesic":
                    for k in KEY_ONLY:
                        o = r["key_only"][k]
                        print(f"    {k:6s} same keys {o['bytes']:7d} B  q_rot {o['q_rot_deg']:.4f}  "
                              f"q_loc_rel {o['q_loc_rel']:.3e}  vv_max_rel {o['vv_max_rel']:.3e}")
    print("\n# smooth / geodesic error at equal bytes (gmean over clips; below 1: smooth better)")
    for s in ssteps:
        cells = []
        for m in METRICS:
            v = ratios[s][m]
            if v:
                cells.append(f"{m} {float(np.exp(np.mean(np.log(v)))):.3f} "
                             f"(below 1 on {sum(x < 1 for x in v)} of {len(v)})")
        print(f"smooth step {s:2d}: " + ("; ".join(cells) if cells else "outside the geodesic range"))
    for k in KEY_ONLY:
        print(f"\n# smooth / {k} error at equal bytes ({k} on the keys of a geodesic container at "
              "beta = gamma = 1, own translations; gmean over clips; below 1: smooth better)")
        for s in ssteps:
            cells = []
            for m in METRICS:
                v = vs_key[k][s][m]
                if v:
                    cells.append(f"{m} {float(np.exp(np.mean(np.log(v)))):.3f} "
                                 f"(below 1 on {sum(x < 1 for x in v)} of {len(v)})")
            print(f"smooth step {s:2d}: " + ("; ".join(cells) if cells else f"outside the {k} range"))
    print(f"# encode time, all rows: geodesic {enc_t['geodesic']:.1f} s, smooth {enc_t['smooth']:.1f} s")


if __name__ == "__main__":
    main()
