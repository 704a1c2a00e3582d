#!/usr/bin/env python3
"""Time of ``geoanim.format.v3.pack`` and ``v3.unpack`` on the containers the error-bounded
encoder builds.

For every clip (default: CMU 01_01 and games-105 run_forward) the script encodes it with
``encode_bounded_v3(clip, BOUND, shell=3.0)`` (default bound 0.0136 file units for 01_01,
"1%" of the skeleton height for the others), keeps every :class:`~geoanim.format.v3.Tracks`
the encoder packs, and times, best of ``--repeat`` loops, ``pack`` of all of them and as many
``unpack`` of the encoded file, in CPU time (process time: on a machine shared with other
work the wall time also counts waiting for a core) and in wall time.

With ``--reference MODULE`` (a module name on ``sys.path``, e.g. a copy of an older
``v3.py``) it times that module's ``pack`` / ``unpack`` on the same inputs too, and checks
that both give the same bytes.

Usage::

    python benchmarks/bench_v3pack.py [--corpus DIR] [--clips 01_01,run_forward] [--repeat 5]
                                      [--reference MODULE]
"""

from __future__ import annotations

import argparse
import copy
import importlib
import os
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "src"))

from geoanim.encoder.bounded3 import encode_bounded_v3  # noqa: E402
from geoanim.format import v3  # noqa: E402
from geoanim.io.formats import read_clip  # noqa: E402

CLIPS = {"01_01": ("bvh/cmu-cgspeed/01_01.bvh", 0.0136), "run_forward": ("bvh/games-105/run_forward.bvh", "1%")}


def best(fn, repeat: int) -> tuple:
    """(CPU seconds, wall seconds) of the fastest of ``repeat`` calls of ``fn``."""
    cpu = wall = float("inf")
    for _ in range(repeat):
        c, w = time.process_time(), time.perf_counter()
        fn()
        cpu, wall = min(cpu, time.process_time() - c), min(wall, time.perf_counter() - w)
    return cpu, wall


def workload(path: str, bound) -> tuple:
    """(encoded bytes, [Tracks the encoder packed])."""
    caught = []
    pack = v3.pack

    def spy(t):
        caught.append(copy.deepcopy(t))
        return pack(t)

    v3.pack = spy
    try:
        data, _ = encode_bounded_v3(read_clip(path), bound, shell=3.0)
    finally:
        v3.pack = pack
    return data, caught


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--corpus", default=os.environ.get("GEOANIM_CORPUS", ""))
    ap.add_argument("--clips", default=",".join(CLIPS))
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--reference", default="")
    a = ap.parse_args(argv)
    mods = [("v3", v3)] + ([(a.reference, importlib.import_module(a.reference))] if a.reference else [])
    for name in a.clips.split(","):
        rel, bound = CLIPS[name]
        data, tracks = workload(os.path.join(a.corpus, rel), bound)
        n = len(tracks)
        for label, mod in mods:
            p = best(lambda: [mod.pack(copy.copy(t)) for t in tracks], a.repeat)
            u = best(lambda: [mod.unpack(data) for _ in range(n)], a.repeat)
            print(f"{name} {label}: pack {n} calls {p[0] * 1e3:.1f} ms CPU ({p[1] * 1e3:.1f} wall), "
                  f"unpack {n} calls {u[0] * 1e3:.1f} ms CPU ({u[1] * 1e3:.1f} wall)")
        if len(mods) > 1:
            same = all(mods[1][1].pack(copy.copy(t)) == v3.pack(copy.copy(t)) for t in tracks)
            print(f"{name}: same bytes: {same}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
