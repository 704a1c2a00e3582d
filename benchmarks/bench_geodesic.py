"""Speed of geoanim.core.geodesic (not a unit test).

    python benchmarks/bench_geodesic.py [--n 100000] [--repeat 3] [--seed 0] [--vs-geomstats]
                                        [--before OLD_GEODESIC_PY] [--numpy]

A batch of ``--n`` keyframe pairs drawn like real animation: p uniform on SO(3),
q = p · Exp(angle · axis) with the relative angle half-normal (σ = 0.3 rad) and a
uniform axis, beta and gamma log-uniform in [0.1, 10], side 0/1 at random.

Prints the command, the core count and load, which path ran (the C kernel
``geoanim.core._ckernel`` or NumPy; ``--numpy`` or ``GEOANIM_NO_CKERNEL=1`` force NumPy), then
  * log solves per second (one batched ``log`` call over the whole batch),
  * geodesic samples per second: ``sample`` at 10 random times per pair on the
    solved geodesics, gathered per sample (the decoder's access pattern), and
    the same samples through the prepared ``Geodesics(...).sample(t, index)``,
  * ``geodesic`` (log + 10 samples per pair) pairs per second.
Both wall-clock and process CPU time are shown: on a shared machine the CPU
figure is the stable one.  Best of ``--repeat`` runs.

``--vs-geomstats``: the first 20 pairs through geomstats 2.8 (``InvariantMetric``
on ``SpecialOrthogonal(3)``, its default exp/log solvers) and through geoanim,
in one run: both times, the ratio, and both residuals (angle between
exp(p, log(p, q)) and q, each library's own exp).  geomstats is only needed for
this option: ``pip install geomstats==2.8.0``.

``--before FILE``: another version of ``geodesic.py`` (e.g. ``git show
HEAD:src/geoanim/core/geodesic.py > /tmp/old.py``), timed against the current one in
the same run, interleaved (CPU time, best of two rounds): before/after ratios for
log, sample, prepared sample and the 20-pair log.
"""

from __future__ import annotations

import argparse
import os
import platform
import sys
import time

import numpy as np

from geoanim.core import geodesic as G
from geoanim.core import quaternion as Q


def draw(n, seed):
    rng = np.random.default_rng(seed)
    p = Q.normalize(rng.normal(size=(n, 4)))
    axis = Q.normalize(rng.normal(size=(n, 3)))
    ang = np.abs(rng.normal(0.0, 0.3, n))
    q = Q.mul(p, Q.from_rotvec(axis * ang[:, None]))
    b = np.exp(rng.uniform(np.log(0.1), np.log(10.0), n))
    g = np.exp(rng.uniform(np.log(0.1), np.log(10.0), n))
    s = rng.integers(0, 2, n)
    return p, q, b, g, s, rng


def timed(fn, repeat):
    best_w = best_c = np.inf
    out = None
    for _ in range(repeat):
        w0, c0 = time.perf_counter(), time.process_time()
        out = fn()
        best_w = min(best_w, time.perf_counter() - w0)
        best_c = min(best_c, time.process_time() - c0)
    return out, best_w, best_c


def rate(n, w, c, unit):
    return f"{n / w:,.0f} {unit}/s wall ({w:.3f} s), {n / c:,.0f} {unit}/s CPU ({c:.3f} s)"


def vs_geomstats(p, q, b, g, s, repeat):
    if not hasattr(np, "trapz"):        # geomstats 2.8 imports numpy.trapz (removed in numpy 2.4)
        np.trapz = np.trapezoid
    try:
        import geomstats
        from geomstats.geometry.invariant_metric import InvariantMetric
        from geomstats.geometry.special_orthogonal import SpecialOrthogonal
    except ImportError as e:
        print(f"--vs-geomstats: geomstats not importable ({e}); pip install geomstats==2.8.0")
        return
    n = p.shape[0]
    P = Q.to_matrix(p)
    Qm = Q.to_matrix(q)
    spaces = {}

    def space(i):
        key = (b[i], g[i], int(s[i]))
        if key not in spaces:
            so3 = SpecialOrthogonal(n=3, equip=False)
            so3.equip_with_metric(InvariantMetric, metric_mat_at_identity=np.diag([1.0, b[i], g[i]]),
                                  left=not s[i])
            spaces[key] = so3
        return spaces[key]

    for i in range(n):          # build the metric objects outside the timing
        space(i)

    def run_gs():
        return [space(i).metric.log(Qm[i], P[i]) for i in range(n)]

    t0 = time.perf_counter()
    Vg = run_gs()
    t_gs = time.perf_counter() - t0
    res_gs = np.empty(n)
    vg = np.empty((n, 3))
    for i in range(n):
        Qi = space(i).metric.exp(Vg[i], P[i])
        res_gs[i] = Q.angle(Q.from_matrix(Qi), q[i])
        A = P[i].T @ Vg[i] if not s[i] else Vg[i] @ P[i].T    # body / spatial velocity
        vg[i] = [A[2, 1], A[0, 2], A[1, 0]]
    (v, ok), t_ga, _ = timed(lambda: G.log(p, q, b, g, s), max(repeat, 5))
    res_ga = Q.angle(G.exp(p, v, b, g, s), q)
    print(f"vs geomstats {geomstats.__version__} ({n} pairs, geomstats default solvers, one pair per call;"
          f" geoanim one batched call, best of {max(repeat, 5)}):")
    print(f"  geomstats: {t_gs:.3f} s   max residual {res_gs.max():.2e} rad   median {np.median(res_gs):.2e}")
    print(f"  geoanim:   {t_ga * 1e3:.3f} ms  max residual {res_ga.max():.2e} rad   all ok: {bool(ok.all())}")
    print(f"  ratio geomstats / geoanim time: {t_gs / t_ga:,.0f}")
    print(f"  max |v_geomstats - v_geoanim|: {np.abs(vg - v).max():.2e} rad/s")


def compare_before(path, p, q, b, g, s, T=10):
    import importlib.util
    spec = importlib.util.spec_from_file_location("geoanim._geodesic_before", path)
    old = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(old)
    n = p.shape[0]
    rng = np.random.default_rng(1)
    idx = np.repeat(np.arange(n), T)
    t = rng.uniform(0.0, 1.0, idx.size)
    best = {}
    for _ in range(2):
        for name, M in (("before", old), ("after", G)):
            (v, ok), _, c = timed(lambda: M.log(p, q, b, g, s), 1)
            best[name, "log"] = min(best.get((name, "log"), np.inf), c)
            _, _, c = timed(lambda: M.log(p[:20], q[:20], b[:20], g[:20], s[:20]), 5)
            best[name, "log20"] = min(best.get((name, "log20"), np.inf), c)
            pi, vi, bi, gi, si = p[idx], v[idx], b[idx], g[idx], s[idx]
            _, _, c = timed(lambda: M.sample(pi, vi, bi, gi, si, t), 1)
            best[name, "sample"] = min(best.get((name, "sample"), np.inf), c)
            geo = M.Geodesics(p, v, b, g, s)
            _, _, c = timed(lambda: geo.sample(t, index=idx), 1)
            best[name, "prepared"] = min(best.get((name, "prepared"), np.inf), c)
    print(f"before ({path}) vs after, same run, CPU time:")
    for key, m, unit in (("log", n, "solves"), ("sample", idx.size, "samples"),
                         ("prepared", idx.size, "samples"), ("log20", 20, "solves")):
        cb, ca = best["before", key], best["after", key]
        print(f"  {key:9s} before {m / cb:>12,.0f} {unit}/s   after {m / ca:>12,.0f} {unit}/s   ratio {cb / ca:.2f}")


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=100_000)
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--vs-geomstats", action="store_true")
    ap.add_argument("--before", metavar="FILE", help="another geodesic.py to compare with in the same run")
    ap.add_argument("--numpy", action="store_true", help="force the NumPy path (as GEOANIM_NO_CKERNEL=1)")
    a = ap.parse_args(argv)
    if a.numpy:
        G._CK = None
    print("command:", " ".join([os.path.basename(sys.executable)] + sys.argv))
    load = os.getloadavg() if hasattr(os, "getloadavg") else ("?",)
    print(f"machine: {os.cpu_count()} cores, load average {load[0]:.2f}, {platform.processor() or platform.machine()},"
          f" python {platform.python_version()}, numpy {np.__version__}")
    if G._CK is not None:
        print(f"path: C kernel ({os.path.basename(G._CK.__file__)})")
    else:
        why = ("--numpy" if a.numpy else "GEOANIM_NO_CKERNEL=1" if os.environ.get("GEOANIM_NO_CKERNEL") == "1"
               else "geoanim.core._ckernel not built")
        print(f"path: NumPy ({why})")
    p, q, b, g, s, rng = draw(a.n, a.seed)
    print(f"batch: {a.n:,} pairs, relative angle half-normal sigma 0.3 rad (mean {np.degrees(Q.angle(p, q)).mean():.1f} deg),"
          f" beta, gamma log-uniform [0.1, 10], sides mixed")
    G.log(p[:1000], q[:1000], b[:1000], g[:1000], s[:1000])     # warm-up
    (v, ok), w, c = timed(lambda: G.log(p, q, b, g, s), a.repeat)
    res = Q.angle(G.exp(p, v, b, g, s), q)
    print(f"log:      {rate(a.n, w, c, 'solves')}   target >= 100,000/s")
    print(f"          ok {ok.mean() * 100:.3f} %, max residual {res[ok].max():.1e} rad")
    T = 10
    idx = np.repeat(np.arange(a.n), T)
    t = rng.uniform(0.0, 1.0, idx.size)
    pi, vi, bi, gi, si = p[idx], v[idx], b[idx], g[idx], s[idx]
    pts, w, c = timed(lambda: G.sample(pi, vi, bi, gi, si, t), a.repeat)
    print(f"sample:   {rate(idx.size, w, c, 'samples')}   target >= 2,000,000/s")
    geo = G.Geodesics(p, v, b, g, s)
    pts2, w, c = timed(lambda: geo.sample(t, index=idx), a.repeat)
    print(f"prepared: {rate(idx.size, w, c, 'samples')}   (Geodesics(...).sample(t, index), same samples;"
          f" max diff {Q.angle(pts, pts2).max():.0e} rad)")
    _, w, c = timed(lambda: G.Geodesics(p, v, b, g, s), a.repeat)
    print(f"          preparing the {a.n:,} geodesics: {w:.3f} s wall, {c:.3f} s CPU")
    tt = np.linspace(0.0, 1.0, T)
    _, w, c = timed(lambda: G.geodesic(p, q, b, g, s, tt), 1)
    print(f"geodesic: {rate(a.n, w, c, 'pairs')} (log + {T} samples each)")
    if a.vs_geomstats:
        vs_geomstats(p[:20], q[:20], b[:20], g[:20], s[:20], a.repeat)
    if a.before:
        compare_before(a.before, p, q, b, g, s)


if __name__ == "__main__":
    main()
