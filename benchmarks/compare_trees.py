"""Encode time of the error-bounded encoder in two or more source trees, interleaved.

    python benchmarks/compare_trees.py TREE [TREE ...] [--clips PATH ...] [--bounds E ...] [--repeat N]

Each tree (a checkout with ``src/geoanim``, its C extension built or copied in) runs in its own
worker process, which reads each clip once and times ``encode_clip(clip, max_error=E)``
in-process (the file read is not timed).  For every clip and bound the trees take turns, one
warm-up encode each and then ``--repeat`` rounds in alternating order, so that a noisy shared
machine slows every tree alike; the best time of each tree is printed, with the first tree's
time over the last tree's and whether the bytes were the same (md5) in every tree.  Clip paths
are relative to the corpus (``GEOANIM_CORPUS``, default ``../shared/corpus``); bounds in file
units or ``P%`` of the skeleton height.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
CORPUS = Path(os.environ.get("GEOANIM_CORPUS", ROOT.parent / "shared" / "corpus"))
DEFAULT_CLIPS = ("bvh/games-105/run_forward.bvh", "bvh/bvh-python/test_freebvh.bvh", "bvh/games-105/walk60.bvh",
                 "bvh/games-105/idle.bvh", "bvh/animated-drawings/cmu1_jumping_jacks.bvh")

WORKER = r"""
import hashlib, json, sys, time
sys.path.insert(0, sys.argv[1] + "/src")
from geoanim.encoder.encode import encode_clip
from geoanim.io.formats import read_clip
clips = {}
for line in sys.stdin:
    path, bound = json.loads(line)
    if path not in clips:
        clips = {path: read_clip(path)}
    t = time.perf_counter()
    data, _ = encode_clip(clips[path], max_error=bound)
    print(json.dumps([time.perf_counter() - t, hashlib.md5(data).hexdigest()]), flush=True)
"""


def bound_of(text):
    return text if text.endswith("%") else float(text)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("trees", nargs="+", help="source trees (each with src/geoanim)")
    ap.add_argument("--clips", nargs="+", default=list(DEFAULT_CLIPS))
    ap.add_argument("--bounds", nargs="+", default=["0.01", "0.1"])
    ap.add_argument("--repeat", type=int, default=5)
    a = ap.parse_args(argv)
    workers = [subprocess.Popen([sys.executable, "-c", WORKER, str(Path(t).resolve())], stdin=subprocess.PIPE,
                                stdout=subprocess.PIPE, text=True) for t in a.trees]

    def run(w, path, bound):
        w.stdin.write(json.dumps([path, bound]) + "\n")
        w.stdin.flush()
        line = w.stdout.readline()
        if not line:
            raise SystemExit(f"a worker stopped on {path} at {bound}")
        return json.loads(line)

    print("clip bound " + " ".join(f"s[{i}]" for i in range(len(a.trees))) + " s[0]/s[-1] bytes  (best of "
          f"{a.repeat}; " + ", ".join(f"{i}: {t}" for i, t in enumerate(a.trees)) + ")")
    try:
        for clip in a.clips:
            path = str(CORPUS / clip)
            for b in a.bounds:
                bound = bound_of(b)
                best = [float("inf")] * len(workers)
                sums = set()
                for w in workers:
                    sums.add(run(w, path, bound)[1])
                for r in range(a.repeat):
                    order = range(len(workers)) if r % 2 == 0 else reversed(range(len(workers)))
                    for i in order:
                        dt, md5 = run(workers[i], path, bound)
                        best[i] = min(best[i], dt)
                        sums.add(md5)
                print(f"{clip} {b} " + " ".join(f"{x:.4f}" for x in best)
                      + f" {best[0] / best[-1]:.2f} {'same' if len(sums) == 1 else 'DIFFERENT'}", flush=True)
    finally:
        for w in workers:
            w.stdin.close()
            w.wait()


if __name__ == "__main__":
    main()
