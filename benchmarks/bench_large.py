#!/usr/bin/env python3
"""Large input (issue 7): time and peak memory of each stage on a generated clip.

The clip is the one of ``tests/test_large_input.py``: a body-like 60-joint skeleton,
100 000 frames at 60 fps, smooth sinusoidal motion on every channel (~150 MB of BVH).
Every stage runs in a fresh process; the figure is that process's peak RSS
(``ru_maxrss``) and its wall time.

Stages (``--stages``, comma-separated, in this order):

``read``       ``geoanim info --json big.bvh`` (parse + Euler conversion).
``container``  read + write a container of the clip without the fit (keys every
               ``--step`` frames, SLERP metrics) -- the input of the decode stages.
``decode-glb`` ``geoanim decode`` of that container at the source rate to GLB.
``decode-bvh`` the same to BVH.
``encode``     ``geoanim encode big.bvh --step S`` (read, per-bone fit, pack, verify);
               minutes at 100 000 frames, so not in the default list.
``roundtrip``  ``geoanim decode`` of the encoded container to BVH (needs ``encode``).

Usage::

    python benchmarks/bench_large.py [--frames 100000] [--joints 60] [--step 4]
                                     [--stages read,container,decode-glb,decode-bvh]
                                     [--interp geodesic|smooth]
                                     [--dir /tmp/geoanim-large]

Prints the command line, the core count, then one line per stage:
``stage  seconds  peak MB  peak B/sample`` (sample = frame x joint).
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
sys.path.insert(0, str(ROOT / "tests"))
sys.path.insert(0, str(ROOT / "src"))

from test_large_input import _CONTAINER_SCRIPT, run_measured, write_large_bvh  # noqa: E402


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=100_000)
    ap.add_argument("--joints", type=int, default=60)
    ap.add_argument("--step", type=int, default=4)
    ap.add_argument("--interp", default=None, help="encode: --interp MODE (default: the CLI's)")
    ap.add_argument("--stages", default="read,container,decode-glb,decode-bvh")
    ap.add_argument("--dir", default=None, help="work folder (default: a temporary one)")
    args = ap.parse_args(argv)
    stages = [s.strip() for s in args.stages.split(",") if s.strip()]
    print("command:", " ".join([os.path.basename(sys.executable)] + sys.argv))
    print("cores:", len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count())
    work = pathlib.Path(args.dir or tempfile.mkdtemp(prefix="geoanim-large-"))
    work.mkdir(parents=True, exist_ok=True)
    src = work / f"large{args.joints}x{args.frames}.bvh"
    t0 = time.perf_counter()
    size = write_large_bvh(src, joints=args.joints, frames=args.frames)
    print(f"generated {src} ({size / 1e6:.1f} MB) in {time.perf_counter() - t0:.1f} s")
    samples = args.frames * args.joints
    cont = work / "large.geoanim"
    enc = work / "encoded.geoanim"

    def report(stage, rc, err, peak, dt):
        status = "" if rc == 0 else f"  FAILED (status {rc}): {err.strip().splitlines()[-2:]}"
        print(f"{stage:12s} {dt:8.1f} s {peak / 2 ** 20:9.0f} MB {peak / samples:8.0f} B/sample{status}",
              flush=True)

    env = dict(os.environ)
    env.setdefault("PYTHONPATH", str(ROOT / "src"))
    for stage in stages:
        if stage == "read":
            report(stage, *run_measured("info", "--json", src, timeout=3600))
        elif stage == "container":
            t = time.perf_counter()
            p = subprocess.run([sys.executable, "-c", _CONTAINER_SCRIPT, str(src), str(cont), str(args.step)],
                               capture_output=True, env=env, timeout=3600)
            err = p.stderr.decode(errors="replace")
            kb = int(err.split("PEAK_RSS_KB")[-1].split()[0]) if "PEAK_RSS_KB" in err else 0
            report(stage, p.returncode, err, kb * 1024, time.perf_counter() - t)
        elif stage in ("decode-glb", "decode-bvh"):
            out = work / ("back.glb" if stage == "decode-glb" else "back.bvh")
            report(stage, *run_measured("decode", cont, "-o", out, timeout=3600))
        elif stage == "encode":
            extra = ("--interp", args.interp) if args.interp else ()
            report(stage, *run_measured("-q", "encode", src, "-o", enc, "--step", args.step, *extra,
                                        timeout=7200))
        elif stage == "roundtrip":
            report(stage, *run_measured("decode", enc, "-o", work / "roundtrip.bvh", timeout=3600))
        else:
            ap.error(f"unknown stage {stage!r}")
    print(f"files in {work}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
