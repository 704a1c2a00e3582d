#!/usr/bin/env python3
"""Time per pose (every joint's rotation, translation and scale) at random times:
the C reader src/libgeoanim, the Python reader ``geoanim.open(...).sample`` and,
when configured, ACL's decompression.

For every clip (default: CMU 01_01 and three other corpus BVH clips of 20 to 65
joints) the script

* encodes it with ``python -m geoanim encode CLIP -o CLIP.geoanim`` (it must
  give a version-3 container);
* builds src/libgeoanim with its Makefile in a copy under ``--out-dir`` and runs
  ``geoanim-bench CLIP.geoanim N`` (src/libgeoanim/bench.c: N random times in
  [0, duration], every joint sampled with ``geoanim_sample``, best of 5 loops,
  nanoseconds per pose in wall time and in the process's CPU time; the open time
  separately);
* times ``geoanim.open(CLIP.geoanim).sample([t])``, one pose per call, at
  ``--python-poses`` random times (best of 3 loops, wall and CPU time);
* with ``GEOANIM_ACL_COMPRESSOR`` and ``GEOANIM_ACL_SOURCE`` set (as for
  benchmarks/compare_acl.py), converts the clip to ACL's SJSON at precision 0.01
  (``compare_acl.clip_to_sjson``, shell distance 3), compresses it with
  ``acl_compressor -out=CLIP.acl -level=medium`` and times ACL's decompression
  of one pose at N random times with ``acl_bench`` (benchmarks/acl_bench.cpp,
  built with g++ against ACL's headers; ``sample_rounding_policy::none``);

then prints per clip the times and the ratios Python / C and C / ACL, in CPU time
(on a machine shared with other work the wall times also count waiting for a
core; they are printed per clip).

Usage::

    python benchmarks/bench_sample.py [--corpus DIR] [--clips 01_01,walk60] [--poses 200000]
                                      [--python-poses 2000] [--out-dir DIR]

Scratch files go to ``--out-dir`` (default ``$TMPDIR/geoanim-bench-sample``).
"""

from __future__ import annotations

import argparse
import os
import pathlib
import platform
import random
import shlex
import shutil
import struct
import subprocess
import sys
import tempfile
import time

ROOT = pathlib.Path(__file__).resolve().parent.parent
HERE = pathlib.Path(__file__).resolve().parent
for _p in (str(ROOT / "src"), str(HERE)):
    if _p not in sys.path:
        sys.path.insert(0, _p)

CLIPS = ("cmu-cgspeed/01_01.bvh", "pymo/AV_8Walk_Meredith_HVHA_Rep1.bvh",
         "animated-drawings/rokoko_jesse_dance.bvh", "assimp/Boxing_Toes.bvh")
ACL_PRECISION = 0.01
ACL_SHELL = 3.0


def env_with_src():
    env = dict(os.environ)
    env["PYTHONPATH"] = str(ROOT / "src") + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
    return env


def run(cmd, **kw):
    print("  $ " + shlex.join(str(c) for c in cmd), flush=True)
    p = subprocess.run([str(c) for c in cmd], capture_output=True, text=True, **kw)
    if p.returncode != 0:
        raise SystemExit(f"bench_sample: {cmd[0]} exited {p.returncode}:\n{p.stdout[-2000:]}{p.stderr[-2000:]}")
    return p.stdout


def keyvals(text):
    out = {}
    for line in text.splitlines():
        k, _, v = line.partition(" ")
        out[k] = v
    return out


def build_c(out_dir: pathlib.Path) -> pathlib.Path:
    d = out_dir / "libgeoanim"
    if d.exists():
        shutil.rmtree(d)
    d.mkdir(parents=True)
    for p in (ROOT / "src" / "libgeoanim").iterdir():
        if p.suffix in (".c", ".h") or p.name == "Makefile":
            shutil.copy(p, d / p.name)
    run(["make", "-C", d, "geoanim-bench"])
    return d / "geoanim-bench"


def build_acl_bench(source: str, out_dir: pathlib.Path) -> pathlib.Path:
    src = pathlib.Path(source)
    exe = out_dir / "acl_bench"
    run(["g++", "-O2", "-std=c++11", f"-I{src / 'includes'}", f"-I{src / 'external' / 'rtm' / 'includes'}",
         HERE / "acl_bench.cpp", "-o", exe])
    return exe


def python_ns_per_pose(path: pathlib.Path, n: int, duration: float) -> tuple:
    """(wall ns per pose of geoanim.open(path).sample([t]), CPU ns per pose, open
    seconds)."""
    import geoanim
    t0 = time.perf_counter()
    anim = geoanim.open(str(path))
    t_open = time.perf_counter() - t0
    rng = random.Random(1)
    times = [rng.uniform(0.0, duration) for _ in range(n)]
    best = best_cpu = float("inf")
    for _ in range(3):
        t0 = time.perf_counter()
        c0 = time.process_time()
        for t in times:
            anim.sample([t])
        best = min(best, time.perf_counter() - t0)
        best_cpu = min(best_cpu, time.process_time() - c0)
    return 1e9 * best / n, 1e9 * best_cpu / n, t_open


def main(argv=None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--corpus", default=os.environ.get("GEOANIM_CORPUS", str(ROOT.parent / "shared" / "corpus")))
    ap.add_argument("--clips", default="", help="comma-separated stems or corpus paths under bvh/ "
                    f"(default {','.join(CLIPS)})")
    ap.add_argument("--poses", type=int, default=200000, help="random times of the C and ACL loops")
    ap.add_argument("--python-poses", type=int, default=2000, help="random times of the Python loop")
    ap.add_argument("--out-dir", default=str(pathlib.Path(tempfile.gettempdir()) / "geoanim-bench-sample"))
    a = ap.parse_args(argv)

    shown = shlex.join(["python", "benchmarks/bench_sample.py"] + argv)
    print(f"command: {shown}")
    cpu = platform.processor() or platform.machine()
    try:
        for line in pathlib.Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    print(f"cores: {os.cpu_count()} ({cpu}); python {platform.python_version()}")
    if hasattr(os, "getloadavg"):
        print("load average at start: " + ", ".join(f"{x:.2f}" for x in os.getloadavg()))

    corpus = pathlib.Path(a.corpus)
    bvh = corpus / "bvh"
    if not bvh.is_dir():
        print(f"bench_sample: no corpus at {bvh} (set GEOANIM_CORPUS or --corpus)", file=sys.stderr)
        return 2
    wanted = [c for c in a.clips.split(",") if c.strip()] or list(CLIPS)
    clips = []
    for w in wanted:
        p = bvh / w
        found = [p] if p.is_file() else sorted(q for q in bvh.rglob("*.bvh") if q.stem == w or q.name == w)
        if not found:
            print(f"bench_sample: no corpus clip {w}", file=sys.stderr)
            return 2
        clips.append(found[0])

    out_dir = pathlib.Path(a.out_dir).resolve()
    out_dir.mkdir(parents=True, exist_ok=True)
    bench = build_c(out_dir)
    compressor = os.environ.get("GEOANIM_ACL_COMPRESSOR")
    acl_source = os.environ.get("GEOANIM_ACL_SOURCE")
    acl_exe = None
    if compressor and acl_source:
        acl_exe = build_acl_bench(acl_source, out_dir)
    else:
        print("ACL: not configured (set GEOANIM_ACL_COMPRESSOR and GEOANIM_ACL_SOURCE); ACL is skipped")

    rows = []
    for clip_path in clips:
        rel = clip_path.relative_to(corpus)
        print(f"{rel}:", flush=True)
        ga = out_dir / (clip_path.stem + ".geoanim")
        run([sys.executable, "-m", "geoanim", "encode", clip_path, "-o", ga, "-q"], env=env_with_src())
        major, minor = struct.unpack_from("<HH", ga.read_bytes(), 8)
        if major != 3:
            print(f"bench_sample: the encoder wrote version {major}.{minor}, not 3", file=sys.stderr)
            return 2
        c = keyvals(run([bench, ga, a.poses]))
        J, F = int(c["joints"]), int(c["frames"])
        from geoanim.io.formats import read_clip
        src = read_clip(str(clip_path))
        duration = (F - 1) / float(src.fps)
        py_wall, py_ns, py_open = python_ns_per_pose(ga, a.python_poses, duration)
        row = {"clip": str(rel), "J": J, "F": F, "bytes": ga.stat().st_size, "c_ns": float(c["cpu_ns_per_pose"]),
               "c_wall": float(c["ns_per_pose"]), "c_open_ms": float(c["open_ms"]), "py_ns": py_ns,
               "py_wall": py_wall, "py_open_ms": 1e3 * py_open}
        if acl_exe is not None:
            import compare_acl
            sj = out_dir / (clip_path.stem + ".acl.sjson")
            sj.write_text(compare_acl.clip_to_sjson(src, ACL_PRECISION, ACL_SHELL))
            acl_bin = out_dir / (clip_path.stem + ".acl")
            run([compressor, f"-acl={sj}", f"-out={acl_bin}", f"-level={compare_acl.LEVEL}"])
            r = keyvals(run([acl_exe, acl_bin, a.poses]))
            row["acl_ns"] = float(r["cpu_ns_per_pose"])
            row["acl_wall"] = float(r["ns_per_pose"])
            row["acl_bytes"] = acl_bin.stat().st_size
        print(f"  CPU (wall) ns per pose: C {row['c_ns']:.0f} ({row['c_wall']:.0f}), open "
              f"{row['c_open_ms']:.2f} ms; Python {row['py_ns']:.0f} ({row['py_wall']:.0f}), open "
              f"{row['py_open_ms']:.1f} ms"
              + (f"; ACL {row['acl_ns']:.0f} ({row['acl_wall']:.0f})" if "acl_ns" in row else ""), flush=True)
        rows.append(row)

    print()
    head = "| clip | joints | frames | geoanim B | C ns/pose | Python ns/pose | Python / C |"
    print("CPU time per pose:")
    sep = "|---|---:|---:|---:|---:|---:|---:|"
    if acl_exe is not None:
        head += " ACL B (0.01) | ACL ns/pose | C / ACL |"
        sep += "---:|---:|---:|"
    print(head)
    print(sep)
    for r in rows:
        line = (f"| {r['clip']} | {r['J']} | {r['F']} | {r['bytes']} | {r['c_ns']:.0f} | {r['py_ns']:.0f} | "
                f"{r['py_ns'] / r['c_ns']:.0f} |")
        if "acl_ns" in r:
            line += f" {r['acl_bytes']} | {r['acl_ns']:.0f} | {r['c_ns'] / r['acl_ns']:.2f} |"
        print(line)
    if hasattr(os, "getloadavg"):
        print("load average at the end: " + ", ".join(f"{x:.2f}" for x in os.getloadavg()))
    print(f"\nC and ACL: {a.poses} random times, best of 5 loops; Python: {a.python_poses} calls of "
          "sample([t]), best of 3 loops; one pose = every joint's rotation, translation and scale.")
    return 0


if __name__ == "__main__":
    sys.exit(main())
