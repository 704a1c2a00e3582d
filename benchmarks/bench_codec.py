#!/usr/bin/env python3
"""Codec speed: encode (with the full metric fit) and decode, CLI and library.

Default clip: ``$GEOANIM_CORPUS/bvh/cmu-cgspeed/01_01.bvh`` (31 joints, 2752
frames at 120 fps), ``--step 8``.  Prints the commands, the core count and,
from the same run:

* wall time and peak resident memory of ``geoanim encode`` and of
  ``geoanim decode`` at the source rate and at 4x the source rate (each a fresh
  process, measured with ``/usr/bin/time`` when available, else ``getrusage``);
* in-process times of ``codec.encode_clip`` and ``decode_bytes`` (120 and
  480 fps), and of a plain SLERP decode of the same (quantized) keys with
  ``scipy.spatial.transform.Slerp`` (one Slerp per joint), for the ratio;
* the container size and the entropy-stage measurement (none / zlib / xz,
  with and without the delta filter).

Usage::

    python benchmarks/bench_codec.py [CLIP] [--step 8] [--repeat 1]

Targets (issue 4): encode <= 10 s, decode to 120 fps <= 1 s, to 480 fps <= 2 s,
peak memory <= 500 MB.  The machine is shared: compare ratios within one run.
"""

from __future__ import annotations

import argparse
import os
import pathlib
import resource
import subprocess
import sys
import tempfile
import time

ROOT = pathlib.Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "src"))

import numpy as np  # noqa: E402
from scipy.spatial.transform import Rotation, Slerp  # noqa: E402

from geoanim.encoder import encode as codec  # noqa: E402
from geoanim.io import formats  # noqa: E402
from geoanim.format import container as ct  # noqa: E402
from geoanim.core import quaternion as qm  # noqa: E402
from geoanim.decode import _output_positions, decode_bytes, decode_contents  # noqa: E402

CORPUS = pathlib.Path(os.environ.get("GEOANIM_CORPUS", ROOT.parent / "shared" / "corpus"))


def run(cmd, env):
    """Wall seconds, CPU seconds (user + sys) and peak RSS (MB) of one command in a fresh process."""
    gtime = "/usr/bin/time" if os.path.exists("/usr/bin/time") else None
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    with tempfile.NamedTemporaryFile("r", suffix=".txt") as tf:
        full = ([gtime, "-f", "%M", "-o", tf.name] if gtime else []) + cmd
        t = time.perf_counter()
        p = subprocess.run(full, capture_output=True, env=env)
        wall = time.perf_counter() - t
        if p.returncode != 0:
            sys.stderr.write(p.stderr.decode(errors="replace"))
            raise SystemExit(f"command failed: {' '.join(cmd)}")
        after = resource.getrusage(resource.RUSAGE_CHILDREN)
        cpu = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
        if gtime:
            lines = [x for x in tf.read().split() if x.strip().isdigit()]
            peak = int(lines[-1]) / 1024.0 if lines else float("nan")
        else:
            peak = after.ru_maxrss / 1024.0
    return wall, cpu, peak


def scipy_slerp_decode(c, fps):
    """Plain SLERP of the same keys with scipy, one Slerp per keyed joint."""
    x = _output_positions(c.frames, c.fps, fps)
    out = np.empty((len(x), c.joints, 4))
    kt = c.key_frames.astype(np.float64)
    for j in range(c.joints):
        if c.rot_const[j]:
            out[:, j] = c.rotations[0, j]
            continue
        s = Slerp(kt, Rotation.from_quat(np.roll(c.rotations[:, j], -1, axis=-1)))
        out[:, j] = np.roll(s(x).as_quat(), 1, axis=-1)
    return out


def best(f, repeat):
    ts = []
    for _ in range(repeat):
        t = time.perf_counter()
        r = f()
        ts.append(time.perf_counter() - t)
    return min(ts), r


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("clip", nargs="?", default=str(CORPUS / "bvh" / "cmu-cgspeed" / "01_01.bvh"))
    ap.add_argument("--step", type=int, default=8)
    ap.add_argument("--repeat", type=int, default=1, help="in-process repetitions (min is shown)")
    a = ap.parse_args(argv)
    clip_path = pathlib.Path(a.clip)
    if not clip_path.is_file():
        raise SystemExit(f"clip not found: {clip_path} (set GEOANIM_CORPUS)")
    env = dict(os.environ)
    env["PYTHONPATH"] = str(ROOT / "src") + os.pathsep + env.get("PYTHONPATH", "")
    geo = [sys.executable, "-m", "geoanim"]
    print(f"command: python {' '.join(sys.argv)}")
    print(f"cores: {os.cpu_count()}   python {sys.version.split()[0]}   numpy {np.__version__}")
    print(f"clip: {clip_path}")
    with tempfile.TemporaryDirectory() as d:
        g = os.path.join(d, "clip.geoanim")
        cmds = [
            ("encode", geo + ["encode", str(clip_path), "-o", g, "--step", str(a.step), "-q"]),
            ("decode 1x", geo + ["decode", g, "-o", os.path.join(d, "x1.bvh"), "-q"]),
            ("decode 4x", None),
        ]
        print("\nCLI (fresh process each, wall incl. start-up and file I/O):")
        rows = []
        for name, cmd in cmds:
            if cmd is None:
                fps4 = 4 * ct.unpack(open(g, "rb").read()).fps
                cmd = geo + ["decode", g, "-o", os.path.join(d, "x4.bvh"), "--fps", repr(fps4), "-q"]
            wall, cpu, peak = run(cmd, env)
            rows.append((name, wall, peak, cpu))
            print(f"  {name:10s} {wall:7.2f} s wall  {cpu:6.2f} s cpu   peak {peak:6.1f} MB"
                  f"   $ geoanim {' '.join(cmd[3:])}")
        data = open(g, "rb").read()

    print("\nlibrary (in-process):")
    clip = formats.read_clip(str(clip_path))
    c0 = time.process_time()
    t_enc, (data2, rep) = best(lambda: codec.encode_clip(clip, step=a.step), 1)
    cpu_enc = time.process_time() - c0
    assert data2 == data, "CLI and library containers differ"
    c = ct.unpack(data)
    fps = c.fps
    c0 = time.process_time()
    t1, d1 = best(lambda: decode_bytes(data, "x"), a.repeat)
    cpu1 = (time.process_time() - c0) / a.repeat
    c0 = time.process_time()
    t4, d4 = best(lambda: decode_bytes(data, "x", fps=4 * fps), a.repeat)
    cpu4 = (time.process_time() - c0) / a.repeat
    tw1, _ = best(lambda: formats.write_clip(d1, "bvh"), 1)
    tw4, _ = best(lambda: formats.write_clip(d4, "bvh"), 1)
    s1, q1 = best(lambda: scipy_slerp_decode(c, fps), a.repeat)
    s4, q4 = best(lambda: scipy_slerp_decode(c, 4 * fps), a.repeat)
    tsl, dsl = best(lambda: decode_contents(c, metric=(1, 1, 0), interp="geodesic"), a.repeat)
    agree = float(np.max(qm.angle(dsl.rotations, q1)))
    print(f"  encode_clip          {t_enc:7.2f} s wall {cpu_enc:6.2f} s cpu  ({clip.joints} joints, "
          f"{clip.frames} frames, {rep['keyframes']} keys, fit {rep['fit']['evaluations']} bone-candidates)")
    print(f"  decode_bytes  {fps:6.1f} fps {t1:7.3f} s wall {cpu1:6.3f} s cpu   scipy Slerp {s1:7.3f} s"
          f"   ratio {t1 / s1:5.2f}   (then write_clip bvh {tw1:.3f} s)")
    print(f"  decode_bytes  {4 * fps:6.1f} fps {t4:7.3f} s wall {cpu4:6.3f} s cpu   scipy Slerp {s4:7.3f} s"
          f"   ratio {t4 / s4:5.2f}   (then write_clip bvh {tw4:.3f} s)")
    print(f"  decode as SLERP (metric 1,1,left, piecewise) {tsl:7.3f} s (max angle to scipy Slerp "
          f"{agree:.1e} rad)")
    print(f"\ncontainer: {len(data)} B, raw {rep['raw_bytes']} B (ratio {rep['raw_bytes'] / len(data):.1f}x), "
          f"source {clip_path.stat().st_size} B; {rep['compression']}")
    print(f"errors at in-betweens: {rep['interp']} {rep['decoded']['q_rot_deg']:.4f} deg / "
          f"{rep['decoded']['q_loc']:.4f} units; slerp {rep['slerp']['q_rot_deg']:.4f} deg / "
          f"{rep['slerp']['q_loc']:.4f} units")
    cc = ct.unpack(data)                   # the container's own contents (rates included)
    sizes = {}
    for f in (0, 1):
        cc.filter = f
        sizes[f] = ct.payload_sizes(cc)
    print("entropy stage: " + ", ".join(f"{m} {sizes[0][m]}" for m in ("none", "zlib", "xz"))
          + " | with delta filter: " + ", ".join(f"{m} {sizes[1][m]}" for m in ("none", "zlib", "xz")))
    enc = rows[0][1]
    print(f"\ntargets (CLI wall / cpu): encode {enc:.2f} / {rows[0][3]:.2f} s (<= 10), "
          f"decode 1x {rows[1][1]:.2f} / {rows[1][3]:.2f} s (<= 1), "
          f"decode 4x {rows[2][1]:.2f} / {rows[2][3]:.2f} s (<= 2), "
          f"peak {max(r[2] for r in rows):.0f} MB (<= 500); load average {os.getloadavg()[0]:.1f}")


if __name__ == "__main__":
    main()
