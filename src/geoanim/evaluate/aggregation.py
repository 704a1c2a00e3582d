"""Means over clips of :func:`geoanim.evaluate.methods.evaluate_clip` results, and which
method is best per clip, key setting and metric."""

from __future__ import annotations

import math

import numpy as np

from ..metrics import METRICS, json_float
from .method_names import REFERENCE_METHODS

__all__ = ["aggregate", "best_methods", "better_key"]


def better_key(metric):
    """Sort key: lower is better (jerk_rel: closer to 1, i.e. |log jerk_rel|)."""
    if metric == "jerk_rel":
        return lambda v: abs(math.log(v)) if v and v > 0 else math.inf
    return lambda v: v


def best_methods(rows, metric, rel_tol=1e-9):
    """Methods (names) with the best value of ``metric`` among ``rows`` (ties all win;
    :data:`REFERENCE_METHODS` rows never)."""
    key = better_key(metric)
    vals = [(key(r[metric]), r["method"]) for r in rows
            if r.get(metric) is not None and r["method"] not in REFERENCE_METHODS]
    if not vals:
        return []
    b = min(v for v, _ in vals)
    return [m for v, m in vals if v <= b + rel_tol * abs(b) + 1e-15]


def aggregate(per_clip_results: list) -> dict:
    """Means over clips per (method, keyset) and win counts.

    Returns ``{"clips": n, "rows": [{method, keyset, step, clips, <metric>: mean, ...}],
    "wins": {metric: {keyset: {method: n}}}, "wins_total": {metric: {method: n}}}``.
    A metric's mean is over the clips where it is defined (the row's ``clips``
    counts the clips that have the row).  A method *wins* a clip and keyset for
    a metric when its value is the best of that clip and keyset (ties: each
    tied method wins); the ``container`` keyset and :data:`REFERENCE_METHODS` are
    not counted.
    """
    order, groups = [], {}
    for res in per_clip_results:
        for r in res["results"]:
            k = (r["method"], r["keyset"])
            if k not in groups:
                groups[k] = []
                order.append(k)
            groups[k].append(r)
    keysets = []
    for _, ks in order:
        if ks not in keysets:
            keysets.append(ks)
    rows = []
    for ks in keysets:
        for (m, k) in order:
            if k != ks:
                continue
            rs = groups[(m, k)]
            row = {"method": m, "keyset": k, "step": rs[0].get("step"), "clips": len(rs)}
            for met in METRICS:
                v = [r[met] for r in rs if r.get(met) is not None]
                row[met] = json_float(np.mean(v)) if v else None
            rows.append(row)
    wins = {met: {} for met in METRICS}
    wins_total = {met: {} for met in METRICS}
    methods = []
    for m, _ in order:
        if m not in methods and m != "container" and m not in REFERENCE_METHODS:
            methods.append(m)
    for met in METRICS:
        for ks in keysets:
            if ks == "container":
                continue
            wins[met][ks] = {m: 0 for m in methods}
        wins_total[met] = {m: 0 for m in methods}
    for res in per_clip_results:
        by_ks = {}
        for r in res["results"]:
            if r["keyset"] != "container":
                by_ks.setdefault(r["keyset"], []).append(r)
        for ks, rs in by_ks.items():
            for met in METRICS:
                for m in best_methods(rs, met):
                    wins[met][ks][m] = wins[met][ks].get(m, 0) + 1
                    wins_total[met][m] = wins_total[met].get(m, 0) + 1
    return {"clips": len(per_clip_results), "rows": rows, "wins": wins, "wins_total": wins_total}
