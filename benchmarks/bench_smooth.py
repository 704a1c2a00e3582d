#!/usr/bin/env python3
"""The smooth mode: decode cost and fidelity on the corpus.

Two parts (both print the command and the core count first):

``decode``
    Encodes one clip with ``interp="smooth"`` (fitted metrics), then decodes the
    *same* container twice per repeat: as stored (smooth) and with its mode
    byte switched to the piecewise geodesic (same keys, same metrics).  Prints
    the best-of-``--repeat`` wall times and their ratio (target <= 3).

``fidelity``
    For every BVH clip and glTF animation of the corpus (the files
    ``benchmarks/fidelity.py`` uses), at each ``--steps``: ``q_rot_deg`` (mean
    local angle, in-between frames, animated joints, degrees) and
    ``q_loc_rel`` (mean world joint position error / skeleton height, in-between
    frames) of ``slerp``, ``squad``, ``spline``, ``smooth:1,1`` (beta = gamma = 1,
    scale 1), ``smooth`` (metric fitted per bone by ``geoanim.encoder.fit``, scale 1),
    ``smooth+scale`` (plus the per-bone choice of metric, key-velocity rule and
    scale of :func:`geoanim.encoder.bone_curves.choose_bone_curves`, judged in the
    decoded pose: what the codec stores).  Then, per step, the number of clips where each
    smooth row is below both squad and spline (each metric), its mean ratio to
    slerp and the geometric mean of its per-clip ratios to slerp.
    ``--proxy``: the development proxy, 8 BVH clips (:data:`PROXY`) on 300-frame
    windows.

Usage::

    python benchmarks/bench_smooth.py decode [--clip REL] [--step 4] [--repeat 5]
    python benchmarks/bench_smooth.py fidelity [--steps 4,8] [--window N] [--objective hybrid]
                                               [--clips REL,REL] [--proxy] [--position-weight W]
"""

from __future__ import annotations

import argparse
import copy
import os
import pathlib
import sys
import time

import numpy as np

ROOT = pathlib.Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "src"))
sys.path.insert(0, str(ROOT / "benchmarks"))

from geoanim.encoder import encode as codec  # noqa: E402
from geoanim.format import container  # noqa: E402
from geoanim import errors  # noqa: E402
from geoanim.encoder import fit  # noqa: E402
from geoanim.curves import smooth  # noqa: E402
from geoanim.curves import interpolation as ip  # noqa: E402
from geoanim.core import quaternion as qm  # noqa: E402
from geoanim.io.formats import read_clip  # noqa: E402
from geoanim.core.kinematics import forward  # noqa: E402
from geoanim.decode import decode_contents  # noqa: E402
from geoanim.encoder import bone_curves, smooth_fit  # noqa: E402


def corpus_root() -> pathlib.Path:
    return pathlib.Path(os.environ.get("GEOANIM_CORPUS", ROOT.parent / "shared" / "corpus")).resolve()


def header(argv):
    print("command: python benchmarks/bench_smooth.py " + " ".join(argv), flush=True)
    print(f"cores: {os.cpu_count()}", flush=True)


# ---------------------------------------------------------------------------
# decode cost
# ---------------------------------------------------------------------------

def run_decode(args):
    path = corpus_root() / args.clip
    clip = read_clip(str(path))
    if args.window and clip.frames > args.window:
        import fidelity
        clip = fidelity.window(clip, args.window)
    t0 = time.perf_counter()
    data, rep = codec.encode_clip(clip, step=args.step, interp="smooth")
    print(f"clip: {args.clip}  frames {clip.frames}  joints {clip.joints}  step {args.step}  "
          f"bones fitted {rep['fit']['bones_fitted']}  encode {time.perf_counter() - t0:.1f} s")
    c = container.unpack(data, "<bench>")
    g = copy.copy(c)
    g.interp = "geodesic"
    best = {"smooth": np.inf, "geodesic": np.inf}
    for _ in range(args.repeat):
        for name, cc in (("geodesic", g), ("smooth", c)):
            t = time.perf_counter()
            decode_contents(cc)
            best[name] = min(best[name], time.perf_counter() - t)
    ratio = best["smooth"] / best["geodesic"]
    print(f"decode (best of {args.repeat}): geodesic {best['geodesic'] * 1e3:.1f} ms, "
          f"smooth {best['smooth'] * 1e3:.1f} ms, ratio {ratio:.2f} (target <= 3)")
    return 0


# ---------------------------------------------------------------------------
# fidelity
# ---------------------------------------------------------------------------

def metrics(clip, rot_hat, tra_hat, sca_hat, inb, src_pos, height):
    anim = clip.animated_rotation
    ang = np.degrees(qm.angle(clip.rotations[inb][:, anim], rot_hat[inb][:, anim]))
    pos, _, _ = forward(clip.skeleton.parents, rot_hat[inb], tra_hat[inb],
                        None if sca_hat is None else sca_hat[inb])
    loc = np.linalg.norm(pos - src_pos[inb], axis=-1)
    return float(ang.mean()) if ang.size else None, float(loc.mean() / height) if loc.size else None


ROWS = ("slerp", "squad", "spline", "smooth:1,1", "smooth", "smooth+scale")
PROXY = ("bvh/games-105/walk60.bvh", "bvh/animated-drawings/fair1_zombie.bvh", "bvh/assimp/Boxing_Toes.bvh",
         "bvh/games-105/idle.bvh", "bvh/pymo/AV_8Walk_Meredith_HVHA_Rep1.bvh", "bvh/cmu-cgspeed/01_01.bvh",
         "bvh/animated-drawings/fair1_dab.bvh", "bvh/animated-drawings/cmu1_jumping_jacks.bvh")
PROXY_WINDOW = 300


def evaluate(clip, step, objective, position_weight=None):
    F, J = clip.frames, clip.joints
    ki = ip.keyframe_indices(F, step=step)
    inb = np.setdiff1d(np.arange(F), ki)
    if len(inb) == 0 or len(ki) < 3:
        return None
    times = clip.times
    kt, kq = times[ki], clip.rotations[ki]
    tra = ip.interpolate_vectors(kt, clip.translations[ki], times)
    sca = ip.interpolate_vectors(kt, clip.scales[ki], times) if clip.scales is not None else None
    src_pos, _, _ = forward(clip.skeleton.parents, clip.rotations, clip.translations, clip.scales)
    h = clip.skeleton.height()
    out = {}
    for m in ("slerp", "squad", "spline"):
        out[m] = metrics(clip, ip.interpolate(m, kt, kq, times), tra, sca, inb, src_pos, h)
    one = np.ones(J)
    out["smooth:1,1"] = metrics(clip, smooth.smooth_interpolate(kt, kq, times, one, one, 0),
                                tra, sca, inb, src_pos, h)
    fr = smooth_fit.fit_clip_smooth(clip, ki, objective=objective)
    rot = smooth.smooth_interpolate(kt, kq, times, fr.beta, fr.gamma, fr.side)
    out["smooth"] = metrics(clip, rot, tra, sca, inb, src_pos, h)
    sc = bone_curves.choose_bone_curves(clip, ki, kq, fr.beta, fr.gamma, fr.side, objective=objective,
                                   position_weight=position_weight)
    rot = smooth.smooth_interpolate(kt, kq, times, sc["beta"], sc["gamma"], sc["side"],
                                    scale=sc["scale"], rule=sc["rule"], rate_offsets=sc["rate_offsets"])
    out["smooth+scale"] = metrics(clip, rot, tra, sca, inb, src_pos, h)
    return out


def run_fidelity(args):
    import fidelity
    errors.set_quiet(True)
    steps = tuple(int(s) for s in args.steps.split(",") if s.strip())
    corpus = corpus_root()
    files = fidelity.find_files(corpus)
    if args.proxy:
        args.clips = args.clips or ",".join(PROXY)
        args.window = args.window or PROXY_WINDOW
    if args.clips:
        want = [c.strip() for c in args.clips.split(",") if c.strip()]
        files = [f for f in files if f[0] in want]
    table = {s: [] for s in steps}
    t_all = time.perf_counter()
    for rel, kind in files:
        path = corpus / rel
        anims = range(fidelity.gltf_animation_count(path)) if kind == "gltf" else [None]
        for a in anims:
            label = rel if a is None else f"{rel}#{a}"
            try:
                clip = read_clip(str(path), animation=a) if kind == "gltf" else read_clip(str(path))
            except errors.GeoanimError as e:
                print(f"skip {label}: {e.message}", flush=True)
                continue
            clip = fidelity.window(clip, args.window)
            for s in steps:
                t0 = time.perf_counter()
                with np.errstate(all="ignore"):
                    r = evaluate(clip, s, args.objective, args.position_weight)
                if r is None:
                    continue
                if r["slerp"][0] is None or r["slerp"][0] <= 0:
                    print(f"skip {label} step {s}: slerp is exact", flush=True)
                    continue
                table[s].append((label, r))
                cells = "  ".join(f"{m} {r[m][0]:.4f}/{r[m][1]:.3e}" for m in ROWS)
                print(f"step {s} {label} ({clip.frames} fr, {time.perf_counter() - t0:.0f} s): {cells}",
                      flush=True)
    print(f"\nall clips: {time.perf_counter() - t_all:.0f} s\n")
    print("| step | row | clips | below squad & spline: q_rot_deg | q_loc_rel | both | "
          "mean ratio to slerp: q_rot_deg | q_loc_rel | gmean ratio: q_rot_deg | q_loc_rel |")
    print("|---|---|---:|---:|---:|---:|---:|---:|---:|---:|")
    for s in steps:
        rows = table[s]
        n = len(rows)
        for m in ("smooth:1,1", "smooth", "smooth+scale", "squad", "spline"):
            br = [r[m][0] < min(r["squad"][0], r["spline"][0]) for _, r in rows]
            bl = [r[m][1] < min(r["squad"][1], r["spline"][1]) for _, r in rows]
            both = [x and y for x, y in zip(br, bl)]
            rr = np.mean([r[m][0] / r["slerp"][0] for _, r in rows])
            rl = np.mean([r[m][1] / r["slerp"][1] for _, r in rows if r["slerp"][1]])
            gr = np.exp(np.mean([np.log(r[m][0] / r["slerp"][0]) for _, r in rows]))
            gl = np.exp(np.mean([np.log(r[m][1] / r["slerp"][1]) for _, r in rows if r["slerp"][1]]))
            if m in ("squad", "spline"):
                print(f"| {s} | {m} | {n} | – | – | – | {rr:.3f} | {rl:.3f} | {gr:.3f} | {gl:.3f} |")
            else:
                print(f"| {s} | {m} | {n} | {sum(br)}/{n} | {sum(bl)}/{n} | {sum(both)}/{n} | "
                      f"{rr:.3f} | {rl:.3f} | {gr:.3f} | {gl:.3f} |")
    return 0


def main(argv=None):
    argv = sys.argv[1:] if argv is None else list(argv)
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    sub = ap.add_subparsers(dest="part", required=True)
    d = sub.add_parser("decode")
    d.add_argument("--clip", default="bvh/pymo/AV_8Walk_Meredith_HVHA_Rep1.bvh")
    d.add_argument("--step", type=int, default=4)
    d.add_argument("--repeat", type=int, default=5)
    d.add_argument("--window", type=int, default=0)
    f = sub.add_parser("fidelity")
    f.add_argument("--steps", default="4,8")
    f.add_argument("--window", type=int, default=0, help="first N frames of each clip (0: whole)")
    f.add_argument("--objective", default="hybrid")
    f.add_argument("--clips", default="", help="comma-separated corpus paths (default: all)")
    f.add_argument("--position-weight", type=float, default=None,
                   help="w of the pose-context objective q_rot/R0 + w q_loc_rel/L0 (default "
                        "geoanim.encoder.bone_curves.POSITION_WEIGHT)")
    f.add_argument("--proxy", action="store_true",
                   help=f"the development proxy: {len(PROXY)} BVH clips, first {PROXY_WINDOW} frames")
    args = ap.parse_args(argv)
    header(argv)
    return run_decode(args) if args.part == "decode" else run_fidelity(args)


if __name__ == "__main__":
    sys.exit(main())
