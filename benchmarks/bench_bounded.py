"""Encode time, bytes and worst transform error of the error-bounded encoder (``--max-error``).

    python benchmarks/bench_bounded.py [--clips NAME ...] [--bounds E ...] [--repeat N] [--profile]

For each corpus clip and bound, the encode as ``geoanim encode CLIP -o OUT --max-error E``
does it (``encode_clip(clip, max_error=E)``), timed wall-clock (the best of ``--repeat``
runs; reading the file is not timed), then decoded with ``geoanim.decode.decode_bytes`` and
measured with ``metrics.clip_transform_error`` (every frame and joint): the line shows
``error_max <= E``.  Bounds in file units or ``P%`` of the skeleton height.  Also the bytes of
today's default (``--step 4``, smooth) for comparison.  Prints the command, the core count and
one line per run.  ``GEOANIM_CORPUS`` (default ``../shared/corpus``) locates the corpus.
"""

from __future__ import annotations

import argparse
import cProfile
import os
import pstats
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "src"))

from geoanim import metrics  # noqa: E402
from geoanim.decode import decode_bytes  # noqa: E402
from geoanim.encoder import encode as codec  # noqa: E402
from geoanim.io.formats import read_clip  # noqa: E402

CORPUS = Path(os.environ.get("GEOANIM_CORPUS", ROOT.parent / "shared" / "corpus"))
DEFAULT_CLIPS = ("bvh/cmu-cgspeed/01_01.bvh", "bvh/animated-drawings/rokoko_jesse_dance.bvh")


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--clips", nargs="*", default=list(DEFAULT_CLIPS),
                    help="corpus-relative paths (default: 01_01 and rokoko_jesse_dance)")
    ap.add_argument("--bounds", nargs="*", default=["0.01"], help="E values (default 0.01)")
    ap.add_argument("--repeat", type=int, default=1)
    ap.add_argument("--step4", action="store_true", help="also time today's --step 4 default")
    ap.add_argument("--profile", action="store_true", help="cProfile each encode (top 25, cumulative)")
    ap.add_argument("--memory", action="store_true",
                    help="peak memory of the default encode (0.1%%) of a 5-minute 120 fps 60-joint "
                         "clip: rokoko_jesse_dance (60 joints) repeated back and forth to 36 000 "
                         "frames at 120 fps, in a fresh process (ru_maxrss)")
    ap.add_argument("--before", metavar="SRC",
                    help="also time the encoder of another source tree (its src/ folder, e.g. an "
                         "exported earlier commit) in a subprocess; its file is measured here")
    a = ap.parse_args(argv)
    print("# python " + " ".join(["benchmarks/bench_bounded.py"] + sys.argv[1:]))
    print(f"# cores: {os.cpu_count()}, corpus {CORPUS}")
    if a.memory:
        p = subprocess.run([sys.executable, "-c", _MEMORY, str(ROOT / "src"),
                            str(CORPUS / "bvh/animated-drawings/rokoko_jesse_dance.bvh")],
                           capture_output=True, text=True)
        print(p.stdout.strip() or p.stderr.strip().splitlines()[-1])
        return
    print("clip | frames | joints | E | seconds | keys | bytes | error_max | error_mean | "
          "frame, joint | within | step4 bytes / s / error_max | before s / bytes / error_max")
    for rel in a.clips:
        path = CORPUS / rel
        if not path.exists():
            print(f"{rel}: missing (set GEOANIM_CORPUS)")
            continue
        clip = read_clip(str(path))
        s4 = ""
        if a.step4:
            t0 = time.perf_counter()
            d4, _ = codec.encode_clip(clip)
            dt4 = time.perf_counter() - t0
            m4 = metrics.clip_transform_error(clip, decode_bytes(d4, "<bench>", fps=clip.fps))
            s4 = f"{len(d4)} / {dt4:.2f} / {m4['error_max']:.4g}"
        for E in a.bounds:
            best = None
            for _ in range(max(1, a.repeat)):
                prof = cProfile.Profile() if a.profile else None
                t0 = time.perf_counter()
                if prof:
                    prof.enable()
                data, rep = codec.encode_clip(clip, max_error=E)
                if prof:
                    prof.disable()
                dt = time.perf_counter() - t0
                best = dt if best is None else min(best, dt)
            dec = decode_bytes(data, "<bench>", fps=clip.fps)
            m = metrics.clip_transform_error(clip, dec, rep["shell"])
            bound = rep["max_error"]
            before = ""
            if a.before:
                before = _before(a.before, path, E, clip, rep["shell"])
            print(f"{path.name} | {clip.frames} | {clip.joints} | {E} | {best:.2f} | {rep['keyframes']} | "
                  f"{len(data)} | {m['error_max']:.6g} | {m['error_mean']:.4g} | "
                  f"{m['error_frame']}, {clip.skeleton.names[m['error_joint']]} | "
                  f"{m['error_max'] <= bound} (E = {bound:.6g}) | {s4} | {before}", flush=True)
            if prof:
                pstats.Stats(prof).sort_stats("cumulative").print_stats(25)


_MEMORY = """
import resource, sys, time
sys.path.insert(0, sys.argv[1])
import numpy as np
from geoanim.clip import Clip
from geoanim.encoder import encode as codec
from geoanim.io.formats import read_clip
c = read_clip(sys.argv[2])
n = 36000
idx = np.arange(n) % (2 * c.frames - 2)
idx = np.where(idx < c.frames, idx, 2 * c.frames - 2 - idx)        # back and forth
big = Clip(c.skeleton, 120.0, c.rotations[idx], c.translations[idx], None, c.animated_rotation,
           c.animated_translation, None)
del c
base = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
t0 = time.perf_counter()
data, rep = codec.encode_clip(big, max_error="0.1%")
dt = time.perf_counter() - t0
peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
print(f"memory: {big.frames} frames x {big.joints} joints, --max-error 0.1%: {dt:.1f} s, "
      f"{rep['keyframes']} keys, {len(data)} B, error_max {rep['error_max']:.4g} <= {rep['max_error']:.4g}, "
      f"peak RSS {peak:.0f} MB (before the encode {base:.0f} MB)")
"""


_BEFORE = """
import sys, time
sys.path.insert(0, sys.argv[1])
from geoanim.encoder import encode as codec
from geoanim.io.formats import read_clip
clip = read_clip(sys.argv[2])
t0 = time.perf_counter()
data, rep = codec.encode_clip(clip, max_error=sys.argv[3])
print(time.perf_counter() - t0)
open(sys.argv[4], "wb").write(data)
"""


def _before(src, path, E, clip, shell):
    """``seconds / bytes / error_max`` of the encoder in ``src`` (a subprocess), measured here."""
    with tempfile.TemporaryDirectory() as d:
        out = os.path.join(d, "x.geoanim")
        p = subprocess.run([sys.executable, "-c", _BEFORE, src, str(path), str(E), out],
                           capture_output=True, text=True)
        if p.returncode:
            return "failed: " + p.stderr.strip().splitlines()[-1]
        dt = float(p.stdout.strip().splitlines()[-1])
        data = open(out, "rb").read()
    m = metrics.clip_transform_error(clip, decode_bytes(data, "<before>", fps=clip.fps), shell)
    return f"{dt:.2f} / {len(data)} / {m['error_max']:.6g}"


if __name__ == "__main__":
    main()
