"""Whole-model glTF output: ``geoanim encode X.glb -o Y.glb`` against ``gltfpack -cc``.

For every corpus glTF model (``$GEOANIM_CORPUS/gltf/khronos/*/glTF-Binary/*.glb``), the sample
``samples/walk.glb`` and a generated model with a mesh and three animations
(``samples/make_samples.py``, ``three_animation_model``):

1. ``gltfpack -i X.glb -o P.glb -cc -kn`` (its default animation settings: 30 Hz resampling,
   12-bit rotations), decoded with ``gltf-transform copy`` to read it back;
2. every skeletal animation of X (the reference, read by geoanim at its key rate) against the same
   animation of P, by name: ``vv_max`` (worst virtual-vertex error, shell 2 % of the height);
3. ``geoanim encode X.glb -o Y.glb --max-error E`` with E = the smallest ``vv_max`` gltfpack reached
   over the model's animations, at most 1 % of the skeleton height (so geoanim's bound is at most
   gltfpack's error on every animation),
   read back and measured the same way, and the same with ``--meshopt``
   (``encode_model(..., meshopt=True)``) and with CUBICSPLINE samplers
   (``encode_model(..., cubic=True)``);
4. animation bytes of both files (``compare_peers.animation_bytes``: the bufferViews holding
   animation accessors, as stored, meshopt-compressed length for gltfpack).

Writes ``docs/glb-output.md`` (``--out-md``); prints every peer command.  Peers as for
``compare_peers.py`` (``--tools DIR``, ``GEOANIM_PEERS``, default /opt/geoanim-peers).
"""

from __future__ import annotations

import argparse
import os
import pathlib
import subprocess
import sys
import tempfile
import time

ROOT = pathlib.Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "src"))
sys.path.insert(0, str(ROOT / "benchmarks"))
sys.path.insert(0, str(ROOT / "samples"))

import compare_peers as cp  # noqa: E402
from geoanim import __version__  # noqa: E402
from geoanim.io.gltf import read_gltf  # noqa: E402
from geoanim.io.gltf_model import encode_model, skeletal_animations  # noqa: E402

BEGIN, END = "<!-- glb-output:begin -->", "<!-- glb-output:end -->"


def models(corpus: pathlib.Path, work: pathlib.Path) -> list:
    """``(name, path, from the corpus)`` of every model compared."""
    out = [(p.stem, p, True) for p in sorted(corpus.glob("gltf/khronos/*/glTF-Binary/*.glb"))]
    out.append(("walk (samples)", ROOT / "samples" / "walk.glb", False))
    import make_samples
    three = work / "three_animations.glb"
    three.write_bytes(make_samples.three_animation_model())
    out.append(("three animations (generated)", three, False))
    return out


def measure(ref_clips, path: pathlib.Path) -> list:
    """vv_max per reference animation of the file at ``path`` (animations matched by name)."""
    data = path.read_bytes()
    res = []
    for i, ref in ref_clips:
        sel = ref.name if ref.name else i
        cand = read_gltf(data, str(path), animation=sel, fps=ref.fps, base_dir=str(path.parent))
        cand, _ = cp.align_candidate(ref, cand)
        res.append(cp.metrics(ref, cand)["vv_max"])
    return res


def run_model(name, src: pathlib.Path, work: pathlib.Path, tools: dict) -> dict:
    mdir = work / name.split()[0]
    mdir.mkdir(parents=True, exist_ok=True)
    data = src.read_bytes()
    refs = skeletal_animations(data, str(src), base_dir=str(src.parent))
    pk, dec = mdir / "gltfpack.glb", mdir / "gltfpack.dec.glb"
    for cmd in ([tools["gltfpack"], "-i", str(src), "-o", str(pk), "-cc", "-kn"],
                [tools["gltf-transform"], "copy", str(pk), str(dec)]):
        print("$", " ".join(os.path.basename(c) if k == 0 else c for k, c in enumerate(cmd)), flush=True)
        subprocess.run(cmd, check=True, capture_output=True, timeout=600)
    plain = mdir / "gltfpack-plain.glb"                # the same without meshopt compression
    cmd = [tools["gltfpack"], "-i", str(src), "-o", str(plain), "-kn"]
    print("$", " ".join(["gltfpack"] + cmd[1:]), flush=True)
    subprocess.run(cmd, check=True, capture_output=True, timeout=600)
    plain_bytes = cp.animation_bytes(cp.gltf_json(plain.read_bytes()))["bytes"]
    pk_err = measure(refs, dec)
    pk_bytes = cp.animation_bytes(cp.gltf_json(pk.read_bytes()))["bytes"]
    # E: gltfpack's lowest worst error over the animations, capped at geoanim's default bound
    h = min(r.skeleton.height() for _, r in refs)
    from geoanim.io.gltf_compact import DEFAULT_BOUND_REL
    bound = max(min(min(e for e in pk_err if e is not None), 10 * DEFAULT_BOUND_REL * h), 1e-9)
    t = time.perf_counter()
    out, rep = encode_model(data, str(src), max_error=bound)
    el = time.perf_counter() - t
    y = mdir / "geoanim.glb"
    y.write_bytes(out)
    ga_err = measure(refs, y)
    ga_bytes = cp.animation_bytes(cp.gltf_json(out))["bytes"]
    t = time.perf_counter()                          # the same with --meshopt
    mout, _ = encode_model(data, str(src), max_error=bound, meshopt=True)
    mel = time.perf_counter() - t
    z = mdir / "geoanim-meshopt.glb"
    z.write_bytes(mout)
    mo_err = measure(refs, z)
    mo_bytes = cp.animation_bytes(cp.gltf_json(mout))["bytes"]
    t = time.perf_counter()                          # the same with CUBICSPLINE samplers
    cout, _ = encode_model(data, str(src), max_error=bound, cubic=True)
    cel = time.perf_counter() - t
    c = mdir / "geoanim-cubic.glb"
    c.write_bytes(cout)
    cu_err = measure(refs, c)
    cu_bytes = cp.animation_bytes(cp.gltf_json(cout))["bytes"]
    src_bytes = cp.animation_bytes(cp.gltf_json(data))["bytes"]
    return {"name": name, "x": len(data), "y": len(out), "p": pk.stat().st_size,
            "anims": len(refs), "src_anim": src_bytes, "ga_anim": ga_bytes, "pk_anim": pk_bytes,
            "pk_plain": plain_bytes,
            "ga_vv": max(ga_err), "pk_vv": max(pk_err), "pk_vv_min": bound,
            "ok": all(g <= p * (1 + 1e-9) for g, p in zip(ga_err, pk_err)), "seconds": el,
            "z": len(mout), "mo_anim": mo_bytes, "mo_vv": max(mo_err), "mo_seconds": mel,
            "mo_ok": all(g <= p * (1 + 1e-9) for g, p in zip(mo_err, pk_err)),
            "c": len(cout), "cu_anim": cu_bytes, "cu_vv": max(cu_err), "cu_seconds": cel,
            "cu_ok": all(g <= p * (1 + 1e-9) for g, p in zip(cu_err, pk_err))}


def table(rows) -> str:
    L = [BEGIN, "",
         "| model | animations | X bytes | Y bytes (geoanim) | gltfpack -cc file | anim bytes X | "
         "anim bytes Y | anim bytes gltfpack -cc | Y / gltfpack -cc | anim bytes gltfpack (no -c) | "
         "worst vv Y | worst vv gltfpack | Y ≤ gltfpack error on every animation | encode s | "
         "anim bytes Y --meshopt | Y --meshopt / gltfpack -cc | worst vv Y --meshopt | "
         "Y --meshopt ≤ gltfpack error on every animation | encode --meshopt s | "
         "anim bytes Y cubic | Y cubic / gltfpack -cc | worst vv Y cubic | "
         "Y cubic ≤ gltfpack error on every animation | encode cubic s |",
         "|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---|---:|---:|---:|---:|---|---:|"
         "---:|---:|---:|---|---:|"]
    for r in rows:
        L.append(f"| {r['name']} | {r['anims']} | {r['x']:,} | {r['y']:,} | {r['p']:,} | "
                 f"{r['src_anim']:,} | {r['ga_anim']:,} | {r['pk_anim']:,} | "
                 f"{100 * r['ga_anim'] / max(r['pk_anim'], 1):.0f} % | {r['pk_plain']:,} | {r['ga_vv']:.3g} | "
                 f"{r['pk_vv']:.3g} | {'yes' if r['ok'] else 'no'} | {r['seconds']:.1f} | "
                 + (f"{r['mo_anim']:,} | {100 * r['mo_anim'] / max(r['pk_anim'], 1):.0f} % | "
                    f"{r['mo_vv']:.3g} | {'yes' if r['mo_ok'] else 'no'} | {r['mo_seconds']:.1f} |"
                    if "mo_anim" in r else "| | | | |")
                 + (f" {r['cu_anim']:,} | {100 * r['cu_anim'] / max(r['pk_anim'], 1):.0f} % | "
                    f"{r['cu_vv']:.3g} | {'yes' if r['cu_ok'] else 'no'} | {r['cu_seconds']:.1f} |"
                    if "cu_anim" in r else " | | | | |"))
    fewer = sum(r["ga_anim"] < r["pk_anim"] for r in rows)
    smaller = sum(r["y"] < r["x"] for r in rows)
    plain = sum(r["ga_anim"] < r["pk_plain"] for r in rows)
    L += ["", f"geoanim's animation bytes are fewer than gltfpack -cc's on {fewer} of {len(rows)} "
          f"models and fewer than gltfpack's without meshopt compression on {plain} of {len(rows)}, "
          "each "
          f"at a worst virtual-vertex error at most gltfpack's on "
          f"{sum(r['ok'] for r in rows)} of {len(rows)}; Y is smaller than X on {smaller} of "
          f"{len(rows)}."]
    corpus = [r for r in rows if r.get("corpus")]
    if corpus:
        L[-1] += (f"  On the corpus models alone, fewer than gltfpack -cc's on "
                  f"{sum(r['ga_anim'] < r['pk_anim'] and r['ok'] for r in corpus)} of {len(corpus)} at "
                  f"a worst error at most gltfpack's.")
    mo_rows = [r for r in rows if "mo_anim" in r]
    if mo_rows:
        L += ["", f"With `--meshopt` (EXT_meshopt_compression, a required extension: three.js with its "
              f"MeshoptDecoder, not Blender 3.4), geoanim's animation bytes are fewer than gltfpack "
              f"-cc's on {sum(r['mo_anim'] < r['pk_anim'] for r in mo_rows)} of {len(mo_rows)} models, "
              f"each at a worst virtual-vertex error at most gltfpack's on "
              f"{sum(r['mo_ok'] for r in mo_rows)} of {len(mo_rows)}; that file is smaller than X on "
              f"{sum(r['z'] < r['x'] for r in mo_rows)} of {len(mo_rows)}."]
    cu_rows = [r for r in rows if "cu_anim" in r]
    if cu_rows:
        L += ["", f"With CUBICSPLINE samplers (`encode_model(..., cubic=True)`; played with their "
              f"tangents by three.js, not by Blender 3.4's importer, which drops them), geoanim's "
              f"animation bytes are fewer than gltfpack -cc's on "
              f"{sum(r['cu_anim'] < r['pk_anim'] for r in cu_rows)} of {len(cu_rows)} models and fewer "
              f"than the default's on {sum(r['cu_anim'] < r['ga_anim'] for r in cu_rows)} of "
              f"{len(cu_rows)}, each at a worst virtual-vertex error at most gltfpack's on "
              f"{sum(r['cu_ok'] for r in cu_rows)} of {len(cu_rows)}."]
    L += ["", END]
    return "\n".join(L)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--corpus", default=None)
    ap.add_argument("--tools", default=os.environ.get("GEOANIM_PEERS", cp.DEFAULT_TOOLS))
    ap.add_argument("--out-md", default=str(ROOT / "docs" / "glb-output.md"))
    args = ap.parse_args(argv)
    tools = cp.find_tools(args.tools)
    versions = cp.tool_versions(tools)
    rows = []
    with tempfile.TemporaryDirectory(prefix="geoanim-glb-") as tmp:
        work = pathlib.Path(tmp)
        for name, src, in_corpus in models(cp.corpus_root(args.corpus), work):
            rows.append(dict(run_model(name, src, work, tools), corpus=in_corpus))
    block = table(rows)
    text = ["# Whole-model glTF output against gltfpack", "",
            "Generated by `python benchmarks/compare_glb.py` (do not edit by hand).  "
            f"geoanim {__version__}; gltfpack {versions.get('gltfpack')}, "
            f"@gltf-transform/cli {versions.get('gltf-transform')}, node {versions.get('node')}.", "",
            "Commands: `gltfpack -i X.glb -o P.glb -cc -kn` (read back after `gltf-transform copy`), "
            "`geoanim encode X.glb -o Y.glb --max-error E` with E the smallest worst virtual-vertex "
            "error gltfpack reached on the model's animations (at most 1 % of the skeleton height). "
            "*no -c*: `gltfpack -i X.glb -o P.glb -kn`, the same quantized animation without "
            "meshopt compression (a file any glTF runtime reads without a decoder, as Y).  *anim bytes*: the bufferViews "
            "holding animation accessors as stored (meshopt-compressed length for gltfpack); the "
            "other columns are whole files (gltfpack also compresses meshes and textures' "
            "containers, geoanim keeps them as they are).  *worst vv*: largest virtual-vertex "
            "displacement over every source frame and animation (shell 2 % of the height, file "
            "units), each animation read back by name.  *--meshopt*: `geoanim encode X.glb -o Y.glb "
            "--meshopt --max-error E`, the animation data in EXT_meshopt_compression (attribute "
            "codec, QUATERNION / EXPONENTIAL filters; docs/gltf.md), counted as stored (compressed).  "
            "*cubic*: `geoanim encode X.glb -o Y.glb --cubic --max-error E` "
            "(`encode_model(X, max_error=E, cubic=True)`), CUBICSPLINE samplers where they take fewer bytes than LINEAR (docs/gltf.md).",
            "", block, ""]
    pathlib.Path(args.out_md).write_text("\n".join(text), encoding="utf-8")
    print(block)
    return 0


if __name__ == "__main__":
    sys.exit(main())
