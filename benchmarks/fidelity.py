#!/usr/bin/env python3
"""Fidelity of every interpolation method on the corpus -> docs/results.md.

Evaluates every BVH clip and every glTF animation of the corpus
(``$GEOANIM_CORPUS``, default ``../shared/corpus`` beside the checkout) with
:func:`geoanim.evaluate.methods.evaluate_clip` at key steps 2, 4, 8 (``--steps``), and
for glTF also with the model's own key times as keys when they are sparser
than the clip's frame grid (keyset ``source keys``: the union of the
animation's rotation-sampler input times, rounded to the nearest frame).  Each
model folder counts once (its ``glTF-Binary`` GLB, else its first ``.gltf``);
``odd/`` is skipped.  Writes a deterministic Markdown report (``--out``,
default ``docs/results.md``): the command, the core count, per-clip tables,
aggregates (BVH, glTF, all), a computed statement of where the fitted
geodesic rows are ahead of and behind the other methods and, when the
``smooth`` row is present, issue 10's criteria per key step (clips below squad
and below spline for ``q_rot_deg`` and ``q_loc_rel``, over the clips where the
metric is not the same for every method; geometric mean of the per-clip ratios
to slerp and ratio of the means).

Translations: every row uses its method's own rule (``evaluate_clip``'s
default ``translations="own"``; ``--translations linear``: linear for every
row).  With the ``smooth`` row in an ``own`` run, a second pass evaluates
slerp, squad, spline, smooth and ``exact`` (source rotations) with linear
translations for every row, and the smooth-mode section gives the criteria under
that convention too, with the number of clips where the exact rotations are
below squad and spline on ``q_loc_rel`` (on the others the translations decide).

Usage::

    python benchmarks/fidelity.py [--steps 2,4,8] [--quick] [--window N] [--out PATH]

``--quick``: a few clips, first 240 frames.  ``--window N``: evaluate the first
``N`` frames of longer clips (0 = whole clips, the default).
"""

from __future__ import annotations

import argparse
import math
import os
import pathlib
import sys
import time

import numpy as np

ROOT = pathlib.Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "src"))

from geoanim import errors  # noqa: E402
from geoanim.evaluate import methods as E  # noqa: E402
from geoanim.evaluate.aggregation import best_methods, better_key  # noqa: E402
from geoanim.curves import interpolation as ip  # noqa: E402
from geoanim.io.formats import read_clip  # noqa: E402

QUICK = ("bvh/games-105/walk60.bvh", "bvh/cmu-cgspeed/01_01.bvh", "bvh/animated-drawings/fair1_dab.bvh",
         "gltf/khronos/CesiumMan/glTF-Binary/CesiumMan.glb",
         "gltf/khronos/InterpolationTest/glTF-Binary/InterpolationTest.glb")
QUICK_WINDOW = 240
TIE = 1e-6          # relative difference below which two values count as a tie
SHOWN = ("q_rot_deg", "q_loc_rel", "vv_max")
LINEAR_PASS = ("slerp", "squad", "spline", "smooth", "exact")   # the shared-linear-translation pass


def corpus_root() -> pathlib.Path:
    return pathlib.Path(os.environ.get("GEOANIM_CORPUS", ROOT.parent / "shared" / "corpus")).resolve()


def find_files(corpus: pathlib.Path):
    """Sorted (relative path, kind) of the BVH files and one glTF/GLB per model folder."""
    out = [(p.relative_to(corpus).as_posix(), "bvh") for p in sorted((corpus / "bvh").rglob("*.bvh"))]
    models = {}
    for p in sorted((corpus / "gltf").rglob("*")):
        if p.suffix.lower() not in (".gltf", ".glb"):
            continue
        rel = p.relative_to(corpus)
        parts = rel.parts
        model = "/".join(parts[:3]) if len(parts) > 3 else str(rel.parent)
        rank = (0 if p.suffix.lower() == ".glb" else 1, rel.as_posix())
        if model not in models or rank < models[model][0]:
            models[model] = (rank, rel.as_posix())
    out += [(models[m][1], "gltf") for m in sorted(models)]
    return out


def gltf_animation_count(path: pathlib.Path) -> int:
    import pygltflib
    return len(pygltflib.GLTF2().load(str(path)).animations or [])


def window(clip, n):
    """The first ``n`` frames of ``clip`` (``n`` <= 0 or >= frames: the clip itself)."""
    if n <= 0 or clip.frames <= n:
        return clip
    return clip.window(0, n)


def source_keys(clip):
    """Frame indices of a glTF animation's own rotation key times, or None."""
    ex = clip.extra if isinstance(clip.extra, dict) else {}
    ch = ex.get("gltf_channels")
    if not ch:
        return None
    t0 = float(ex.get("gltf_time_offset", 0.0) or 0.0)
    ts = sorted({t for c in ch if c.get("path") == "rotation" for t in c.get("times", ())})
    if not ts:
        return None
    idx = np.unique(np.clip(np.round((np.asarray(ts) - t0) * clip.fps), 0, clip.frames - 1).astype(np.int64))
    return idx if len(idx) < clip.frames else None


def fmt(v, metric):
    if v is None:
        return "–"
    if metric in ("q_rot_deg", "max_rot_deg"):
        return f"{v:.4f}"
    if metric in ("q_loc_rel", "vv_max_rel", "q_hyb"):
        return f"{v:.3e}"
    if metric == "jerk_rel":
        return f"{v:.3f}"
    return f"{v:.4g}"


def best_set(rows, metric):
    return set(best_methods(rows, metric, rel_tol=TIE))


def md_table(rows, cols, extra_cols=()):
    """Markdown table grouped by keyset; best value per keyset and column in bold."""
    head = ["keys", "method"] + [h for _, h in extra_cols] + [h for _, h in cols]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * 2 + "---:|" * (len(head) - 2)]
    keysets = []
    for r in rows:
        if r["keyset"] not in keysets:
            keysets.append(r["keyset"])
    for ks in keysets:
        rs = [r for r in rows if r["keyset"] == ks]
        best = {m: (best_set(rs, m) if len(rs) > 1 else set()) for m, _ in cols}
        for r in rs:
            cells = [ks, r["method"]] + [str(r.get(k, "")) for k, _ in extra_cols]
            for m, _ in cols:
                s = fmt(r.get(m), m)
                if r["method"] in best[m] and r.get(m) is not None:
                    s = f"**{s}**"
                cells.append(s)
            lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def compare(results, mode, metric, keyset, against):
    """(ahead, behind, tied, ratios) of ``mode`` vs ``against`` over clips.

    ``against`` is a method name or ``"best other"`` (the best non-``mode`` row)."""
    ahead = behind = tied = 0
    ratios = []
    key = better_key(metric)
    for res in results:
        rs = {r["method"]: r for r in res["results"] if r["keyset"] == keyset}
        g = rs.get(mode)
        if g is None or g.get(metric) is None:
            continue
        if against == "best other":
            others = [r for m, r in rs.items() if m != mode and m != "container" and r.get(metric) is not None
                      and not m.startswith(mode + ":")]
            if not others:
                continue
            o = min(others, key=lambda r: (key(r[metric]), r["method"]))
        else:
            o = rs.get(against)
            if o is None or o.get(metric) is None:
                continue
        a, b = key(g[metric]), key(o[metric])
        if abs(a - b) <= TIE * max(abs(a), abs(b)) + 1e-15:
            tied += 1
        elif a < b:
            ahead += 1
        else:
            behind += 1
        if o[metric] and o[metric] > 0 and g[metric] is not None:
            ratios.append(g[metric] / o[metric])
    return ahead, behind, tied, ratios


def gmean(x):
    x = [v for v in x if v > 0]
    return math.exp(sum(math.log(v) for v in x) / len(x)) if x else None


def _tied(a, b):
    return abs(a - b) <= TIE * max(abs(a), abs(b)) + 1e-15


def verdict_section(results, agg, modes, keysets):
    out = ["## Where geodesic is ahead and where it is behind", "",
           "Computed from the per-clip numbers (aggregate clips only).  A cell `A/B/T ×r`: the mode is "
           "*ahead* (lower value) on A clips, *behind* on B, *tied* on T (relative difference ≤ "
           f"{TIE:g}); r = geometric mean of mode ÷ other over the clips where both are > 0 (< 1: the mode "
           "is lower).  "
           "*best other*: per clip, the best of all other methods.", ""]
    baselines = [m for m in ("slerp", "squad", "spline", "linear") if any(
        r["method"] == m for res in results for r in res["results"])]
    others = [m for m in modes]
    for mode in modes:
        vs = baselines + [m for m in others if m != mode] + ["best other"]
        out += [f"### {mode}", "",
                "| keys | metric | " + " | ".join(f"vs {b}" for b in vs) + " |",
                "|---|---|" + "---:|" * len(vs)]
        ahead, behind, level = [], [], []
        for ks in keysets:
            for metric in SHOWN:
                cells, any_cell = [], False
                for b in vs:
                    a, bh, t, rat = compare(results, mode, metric, ks, b)
                    if a + bh + t == 0:
                        cells.append("–")
                        continue
                    any_cell = True
                    g = gmean(rat)
                    cells.append(f"{a}/{bh}/{t}" + ("" if g is None else f" ×{g:.3f}"))
                    if b in ("slerp", "best other"):
                        n = a + bh + t
                        what = "slerp" if b == "slerp" else "the best other method"
                        txt = f"{ks}, {metric}: vs {what}: ahead on {a} of {n} clips, behind on {bh}, tied on {t}"
                        (ahead if a > bh else behind if bh > a else level).append(txt)
                if any_cell:
                    out.append(f"| {ks} | {metric} | " + " | ".join(cells) + " |")
        rows = {(r["method"], r["keyset"]): r for r in agg["rows"]}
        for ks in keysets:
            g = rows.get((mode, ks))
            if g is None:
                continue
            cand = [r for (m, k), r in rows.items() if k == ks and m != mode and not m.startswith(mode + ":")]
            for metric in ("q_rot_deg", "q_loc_rel", "vv_max_rel"):
                ok = [r for r in cand if r.get(metric) is not None]
                if g.get(metric) is None or not ok:
                    continue
                best = min(ok, key=lambda r: (r[metric], r["method"]))
                gv, bv = g[metric], best[metric]
                if _tied(gv, bv):
                    level.append(f"{ks}, mean {metric}: {fmt(gv, metric)}, tied with {best['method']}")
                elif gv < bv:
                    ahead.append(f"{ks}, mean {metric}: lowest of all methods ({fmt(gv, metric)}; "
                                 f"next {best['method']} {fmt(bv, metric)})")
                else:
                    behind.append(f"{ks}, mean {metric}: {fmt(gv, metric)}, behind {best['method']} "
                                  f"({fmt(bv, metric)}, ratio {gv / bv:.3f})" if bv else
                                  f"{ks}, mean {metric}: {fmt(gv, metric)}, behind {best['method']} ({fmt(bv, metric)})")
        for title, items in ((f"{mode} is ahead", ahead), (f"{mode} is behind", behind),
                             (f"{mode} is level", level)):
            out += ["", f"**{title}:**", ""]
            out += [f"- {x}" for x in items] or ["- nowhere"]
        out.append("")
    return out


ISSUE10_METRICS = ("q_rot_deg", "q_loc_rel")
ISSUE10_AGAINST = ("squad", "spline")


def issue10_section(results, keysets, mode="smooth"):
    """Issue 10's must-show criteria for ``mode``, per key setting (computed lines): with each
    row's own translations (``results``' rows) and, when present, with linear translations for
    every row (``linear_translations``)."""
    out = [f"## Smooth mode criteria ({mode})", "",
           f"Per key setting and metric, over the aggregate clips: *clips* = clips where the metric is "
           f"not the same for every method (within {TIE:g} relative; e.g. `q_loc_rel` is 0 for every "
           "method on single-joint glTF animations, and both metrics are 0 on a static clip: such clips "
           f"cannot be below anything and are left out); *below X* = clips where {mode} is strictly below "
           "X (not tied); *both* = below squad and below spline.  Criterion (≥ 90 %): *both* on at least "
           "90 % of the clips.  Ratio to slerp over clips with slerp > 0: *gmean* = geometric "
           f"mean of the per-clip ratios {mode} ÷ slerp, *ratio of means* = mean {mode} ÷ mean slerp; "
           "criterion: at least 30 % below slerp on average (≤ 0.70).", ""]
    own = [res for res in results if res.get("translations", "linear") == "own"]
    lin_key = "results" if len(own) < len(results) else "linear_translations"
    if own and len(own) == len(results):
        out += ["Translations: each row's own rule (`geoanim eval`'s default; `docs/evaluate.md`): "
                "squad and spline their flat-space forms, slerp linear, the smooth rows the smooth "
                "mode's cubic with slopes **fitted to the source and stored** in the file, which "
                "the key-only rules of the other rows cannot use: on `q_loc_rel` this table "
                "measures those stored slopes as much as the rotations.  The rotation-only "
                "comparison is the next table.", ""]
        out += _issue10_table(results, keysets, mode, "results", floor=False)
    lin = [res for res in results if res.get(lin_key)]
    if lin:
        out += ["### With linear translations for every row" if own else
                "Translations: linear for every row.", "",
                ("The same criteria, with" if own else "The criteria, with") +
                " every row interpolating the key translations linearly "
                "(`--translations linear`), so that rows differ only in rotations.  *exact below both* "
                "counts the clips where the `exact` row (the source rotations at every frame: no "
                "rotation error at all) is itself below squad and spline: on the other clips the "
                "position error of the linear translations decides the comparison, and no rotation "
                "interpolation can be below both there except by a cancellation of errors.", ""]
        out += _issue10_table(lin, keysets, mode, lin_key,
                              floor=any(r["method"] == "exact" for res in lin for r in res[lin_key]))
    return out


def _issue10_table(results, keysets, mode, key, floor):
    head = ("| keys | metric | clips | below squad | below spline | both | ≥ 90 % | gmean ÷ slerp | "
            "ratio of means ÷ slerp | ≤ 0.70 |" + (" exact below both |" if floor else ""))
    out = [head, "|---|---|---:|---:|---:|---:|---|---:|---:|---|" + ("---:|" if floor else "")]
    for ks in keysets:
        if not ks.startswith("step "):
            continue
        for metric in ISSUE10_METRICS:
            n = below_sq = below_sp = both = ex_both = 0
            rat, num, den = [], 0.0, 0.0
            for res in results:
                rs = {r["method"]: r for r in res[key] if r["keyset"] == ks}
                g = rs.get(mode)
                if g is None or g.get(metric) is None or any(
                        rs.get(b) is None or rs[b].get(metric) is None for b in ISSUE10_AGAINST):
                    continue
                vals = [r[metric] for m, r in rs.items() if m != "container"
                        and m not in E.REFERENCE_METHODS and r.get(metric) is not None]
                if all(_tied(v, vals[0]) for v in vals):
                    continue
                n += 1
                bl = [g[metric] < rs[b][metric] and not _tied(g[metric], rs[b][metric]) for b in ISSUE10_AGAINST]
                below_sq += bl[0]
                below_sp += bl[1]
                both += all(bl)
                ex = rs.get("exact", {}).get(metric)
                if ex is not None:
                    ex_both += all(ex < rs[b][metric] and not _tied(ex, rs[b][metric])
                                   for b in ISSUE10_AGAINST)
                sl = rs.get("slerp", {}).get(metric)
                if sl:
                    rat.append(g[metric] / sl)
                    num += g[metric]
                    den += sl
            if not n:
                continue
            gm = gmean(rat)
            rm = num / den if den else None
            ok90 = both >= 0.9 * n
            ok30 = gm is not None and rm is not None and gm <= 0.70 and rm <= 0.70
            out.append(f"| {ks} | {metric} | {n} | {below_sq} | {below_sp} | {both} | "
                       f"{'yes' if ok90 else 'no'} | {'–' if gm is None else f'{gm:.3f}'} | "
                       f"{'–' if rm is None else f'{rm:.3f}'} | {'yes' if ok30 else 'no'} |"
                       + ((f" {ex_both} |" if metric == "q_loc_rel" else " – |") if floor else ""))
    out.append("")
    return out


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--steps", default="2,4,8", help="comma-separated key steps (default 2,4,8)")
    ap.add_argument("--quick", action="store_true", help=f"a few clips, first {QUICK_WINDOW} frames")
    ap.add_argument("--window", type=int, default=None,
                    help="evaluate only the first N frames of each clip (0: whole clips; default 0, "
                         f"{QUICK_WINDOW} with --quick)")
    ap.add_argument("--methods", default=None, help="comma-separated methods (default: all)")
    ap.add_argument("--translations", choices=E.TRANSLATION_RULES, default="own",
                    help="each row's own translation rule (default) or linear for every row")
    ap.add_argument("--out", default=str(ROOT / "docs" / "results.md"), help="output Markdown file")
    ap.add_argument("--save-json", metavar="FILE", help="also save the raw per-clip results as JSON")
    ap.add_argument("--from-json", metavar="FILE",
                    help="rewrite the report from results saved by --save-json (no evaluation)")
    args = ap.parse_args(argv)
    if args.from_json:
        return report_from_json(args.from_json, args.out)
    steps = tuple(int(s) for s in args.steps.split(",") if s.strip())
    win = args.window if args.window is not None else (QUICK_WINDOW if args.quick else 0)
    methods = E.split_methods(args.methods) if args.methods else None   # keeps mode:B,G,S whole
    errors.set_quiet(True)

    shown, skip = [], False
    for a in (sys.argv[1:] if argv is None else list(argv)):
        if skip:
            skip = False
            continue
        if a in ("--out", "--save-json"):
            skip = True
            continue
        if not a.startswith(("--out=", "--save-json=")):
            shown.append(a)
    cmd = " ".join(["python benchmarks/fidelity.py"] + shown)   # --out does not change the report
    cores = os.cpu_count()
    print(f"command: {cmd}", flush=True)
    print(f"cores: {cores}", flush=True)
    corpus = corpus_root()
    if not corpus.is_dir():
        print(f"fidelity: corpus not found at {corpus} (set GEOANIM_CORPUS)", file=sys.stderr)
        return 2
    files = find_files(corpus)
    if args.quick:
        files = [f for f in files if f[0] in QUICK]

    clips_info, skipped = [], []
    t_all = time.perf_counter()
    for rel, kind in files:
        path = corpus / rel
        anims = range(gltf_animation_count(path)) if kind == "gltf" else [None]
        for a in anims:
            label = rel if a is None else f"{rel}#{a}"
            try:
                clip = read_clip(str(path), animation=a) if kind == "gltf" else read_clip(str(path))
            except errors.GeoanimError as e:
                skipped.append((label, f"not readable: {e.message}"))
                continue
            full = clip.frames
            clip = window(clip, win)
            key_sets = None
            if kind == "gltf":
                sk = source_keys(clip)
                if sk is not None:
                    key_sets = [("source keys", sk)]
            t0 = time.perf_counter()
            fits = {}                  # the metric fits, shared by both passes
            res = E.evaluate_clip(clip, steps=steps, methods=methods, key_sets=key_sets,
                                  translations=args.translations, fits=fits)
            if args.translations == "own" and any(r["method"] == "smooth" for r in res["results"]):
                res["linear_translations"] = E.evaluate_clip(
                    clip, steps=steps, methods=LINEAR_PASS, key_sets=key_sets,
                    translations="linear", fits=fits)["results"]
            dt = time.perf_counter() - t0
            res["clip"] = label + (f" ({clip.name})" if clip.name and kind == "gltf" else "")
            res["kind"] = kind
            res["full_frames"] = full
            print(f"  {label}: {clip.frames} frames x {clip.joints} joints, {dt:.1f} s", file=sys.stderr,
                  flush=True)
            clips_info.append(res)
    elapsed = time.perf_counter() - t_all
    print(f"evaluated {len(clips_info)} clips in {elapsed:.0f} s", file=sys.stderr)
    if args.save_json:
        import json
        pathlib.Path(args.save_json).write_text(json.dumps(
            {"cmd": cmd, "cores": cores, "steps": list(steps), "window": win, "quick": args.quick,
             "methods": methods, "clips": clips_info, "skipped": skipped}, sort_keys=True), encoding="utf-8")
    write_report(args.out, cmd, cores, steps, win, args.quick, methods, clips_info, skipped)
    return 0


def report_from_json(path, out):
    import json
    d = json.loads(pathlib.Path(path).read_text(encoding="utf-8"))
    write_report(out, d["cmd"], d["cores"], tuple(d["steps"]), d["window"], d["quick"], d["methods"],
                 d["clips"], [tuple(x) for x in d["skipped"]])
    return 0


def write_report(out_path, cmd, cores, steps, win, quick, methods, clips_info, skipped):
    """The Markdown report from per-clip results (see the module docstring)."""
    min_frames = max(steps) + 1 if steps else 3
    results = []
    skipped = list(skipped)
    usable_of = {}
    for res in clips_info:
        usable = res["animated_joints"] > 0 and res["frames"] >= min_frames
        usable_of[id(res)] = usable
        if usable:
            results.append(res)
        else:
            why = ("no animated rotation" if res["animated_joints"] == 0
                   else f"only {res['frames']} frames (fewer than {min_frames})")
            skipped.append((res["clip"], why))

    # ---- report -------------------------------------------------------------------
    keysets = []
    for res in results:
        for r in res["results"]:
            if r["keyset"] not in keysets:
                keysets.append(r["keyset"])
    modes = [m for m in (methods or E.default_methods()) if m in ip.GEODESIC_MODES
             and any(r["method"] == m for res in results for r in res["results"])]
    lines = ["# Fidelity of the interpolation methods on the corpus", "",
             f"Generated by `{cmd}` ({cores} cores) from `benchmarks/fidelity.py`; do not edit by hand.",
             "Metrics are defined in `docs/evaluate.md` (over in-between frames).  "
             + ("Translations: each row's own rule (squad and spline their flat-space forms, step "
                "held, the smooth rows the smooth mode's fitted cubic (the encoder's fit, offsets not "
                "quantized), the "
                "other rows linear); scales linear for every row.  "
                if (clips_info and clips_info[0].get("translations") == "own") else
                "Translations and scales are interpolated linearly for every method, so rows differ "
                "only in rotations.  ") +
             "`geodesic` fits a metric per bone at the row's keys (`geoanim.encoder.fit.fit_clip`, objective "
             "`hybrid`).  `smooth` is the smooth mode on rotations as `geoanim encode` writes it (the "
             "fitted metric and fitted key rates, `docs/smooth.md`) and `smooth:1,1,left` the same at "
             "beta = gamma = 1: both store a fitted key velocity with every key (6 numbers per key and "
             "bone instead of 3), so equal keys flatter them; sizes are compared in README (Results) "
             "and `benchmarks/rate_smooth.py`.  `linear` interpolates the stored channels: a BVH file's Euler angles as written "
             "(a wrap at ±180° is interpolated the long way), glTF quaternion components (nlerp).  "
             "Best value of each column per key setting in **bold**.", "",
             f"Key settings: steps {', '.join(map(str, steps))} (every step-th frame plus the last); for glTF also "
             "`source keys`, the model's own rotation key times rounded to frames, when they are sparser "
             "than the clip's frame grid.  glTF clips are read at their key rate when the keys are uniform "
             "(then the frame grid *is* the key grid and no `source keys` row appears).",
             ""]
    if win:
        lines.append(f"**Windows:** clips longer than {win} frames are evaluated on their first {win} frames.")
        lines.append("")
    if quick:
        lines.append("**Quick run:** a subset of the corpus only.")
        lines.append("")
    lines += [f"Clips enter the aggregates when they have a rotating joint and at least {min_frames} frames "
              "(the largest step + 1).", ""]
    lines += ["## Clips", "", "| clip | frames (evaluated / file) | fps | joints (rotating) | height | in aggregates |",
              "|---|---:|---:|---:|---:|---|"]
    for res in clips_info:
        usable = usable_of[id(res)]
        lines.append(f"| {res['clip']} | {res['frames']} / {res['full_frames']} | {res['fps']:.6g} | "
                     f"{res['joints']} ({res['animated_joints']}) | {res['height']:.4g} | "
                     f"{'yes' if usable else 'no'} |")
    if skipped:
        lines += ["", "Not in the aggregates:", ""] + [f"- `{c}`: {why}" for c, why in skipped]
    lines.append("")

    cols_agg = [("q_rot_deg", "q_rot°"), ("q_loc_rel", "q_loc_rel"), ("vv_max_rel", "vv_max_rel"),
                ("jerk_rel", "jerk_rel")]
    lines += ["## Aggregates", "",
              "Mean over clips of each metric (`vv_max` is in file units, so its mean is given relative "
              "to the skeleton height, `vv_max_rel`); *wins*: clips where the method is best "
              "(ties: each tied method wins).", ""]
    groups = [("BVH clips", [r for r in results if r["kind"] == "bvh"]),
              ("glTF clips", [r for r in results if r["kind"] == "gltf"]),
              ("all clips", results)]
    agg_all = None
    for title, rs in groups:
        if not rs:
            continue
        agg = E.aggregate(rs)
        if title == "all clips":
            agg_all = agg
        rows = []
        for r in agg["rows"]:
            d = dict(r)
            for m in SHOWN:
                d[f"w_{m}"] = agg["wins"][m].get(r["keyset"], {}).get(r["method"], "–")
            rows.append(d)
        lines += [f"### {title} ({len(rs)})", "",
                  md_table(rows, cols_agg, extra_cols=[("clips", "clips"), ("w_q_rot_deg", "wins q_rot"),
                                                       ("w_q_loc_rel", "wins q_loc"),
                                                       ("w_vv_max", "wins vv_max")]), ""]
    if agg_all is not None and modes:
        lines += verdict_section(results, agg_all, modes, keysets)
    if "smooth" in modes:
        lines += issue10_section(results, keysets)

    lines += ["## Per clip", ""]
    cols_clip = [("q_rot_deg", "q_rot°"), ("max_rot_deg", "max_rot°"), ("q_loc_rel", "q_loc_rel"),
                 ("vv_max", "vv_max"), ("jerk_rel", "jerk_rel")]
    for res in clips_info:
        lines += [f"### {res['clip']}", "",
                  f"{res['frames']} frames at {res['fps']:.6g} fps, {res['joints']} joints "
                  f"({res['animated_joints']} rotating), height {res['height']:.4g}, vv shell "
                  f"{res['shell']:.4g} (file units).", ""]
        fb = [f"{r['keyset']}: {r['log_fallbacks']}" for r in res["results"]
              if r.get("log_fallbacks")]
        lines.append(md_table(res["results"], cols_clip))
        if fb:
            lines += ["", "geodesic log fallbacks to slerp (segments × joints): " + ", ".join(fb)]
        lines.append("")
    text = "\n".join(lines).rstrip() + "\n"
    out = pathlib.Path(out_path)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(text, encoding="utf-8")
    print(f"wrote {out}", flush=True)
    if out.resolve() == (ROOT / "docs" / "results.md").resolve():
        import readme_summary               # the README's summary lines read the new tables
        readme_summary.main([])


if __name__ == "__main__":
    sys.exit(main())
