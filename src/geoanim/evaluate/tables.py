"""Text tables and CSV rows of ``geoanim eval`` results (:func:`geoanim.evaluate.methods.evaluate_clip`,
:func:`geoanim.evaluate.aggregation.aggregate`)."""

from __future__ import annotations

from ..metrics import METRICS
from .aggregation import best_methods

__all__ = ["format_table", "format_aggregate", "csv_rows"]


_COLS = [("q_rot_deg", "q_rot°", "{:.4f}"), ("max_rot_deg", "max_rot°", "{:.3f}"),
         ("q_loc", "q_loc", "{:.4g}"), ("max_loc", "max_loc", "{:.4g}"),
         ("q_loc_rel", "q_loc_rel", "{:.3e}"), ("q_hyb", "q_hyb", "{:.3e}"),
         ("vv_max", "vv_max", "{:.4g}"), ("vv_max_rel", "vv_rel", "{:.3e}"),
         ("jerk_rel", "jerk_rel", "{:.3f}")]


def _fmt(v, f):
    return "-" if v is None else f.format(v)


def _table(rows, head_extra=()):
    """Plain-text table of rows grouped by keyset, best value of each column marked ``*``."""
    cols = [("keyset", "keys", None), ("method", "method", None)] + list(head_extra) + _COLS
    lines = []
    cells = []
    keysets = []
    for r in rows:
        if r["keyset"] not in keysets:
            keysets.append(r["keyset"])
    for ks in keysets:
        rs = [r for r in rows if r["keyset"] == ks]
        best = {c: set(best_methods(rs, c)) if len(rs) > 1 else set() for c, _, f in cols if f}
        for r in rs:
            line = []
            for c, _, f in cols:
                if f is None:
                    line.append(str(r.get(c, "")))
                else:
                    s = _fmt(r.get(c), f)
                    if r["method"] in best.get(c, ()) and r.get(c) is not None:
                        s += "*"
                    line.append(s)
            cells.append(line)
    widths = [max(len(h), *(len(c[i]) for c in cells)) if cells else len(h)
              for i, (_, h, _) in enumerate(cols)]
    lines.append("  ".join(h.ljust(w) if i < 2 else h.rjust(w)
                           for i, ((_, h, _), w) in enumerate(zip(cols, widths))))
    for c in cells:
        lines.append("  ".join(x.ljust(w) if i < 2 else x.rjust(w)
                               for i, (x, w) in enumerate(zip(c, widths))))
    return "\n".join(lines)


def format_table(result) -> str:
    """A text table per clip (``result`` is one :func:`evaluate_clip` result or a
    list of them); the best value of each column within a key setting is marked
    ``*`` (lowest; ``jerk_rel``: closest to 1)."""
    results = result if isinstance(result, list) else [result]
    out = []
    for r in results:
        head = (f"{r['clip'] or '(unnamed)'}: {r['frames']} frames at {r['fps']:g} fps, "
                f"{r['joints']} joints ({r['animated_joints']} rotating), height {r['height']:.4g}, "
                f"vv shell {r['shell']:.4g}, translations {r.get('translations', 'linear')}")
        out.append(head + "\n" + _table(r["results"]) + _values_note(r["results"],
                                                                     r.get("translations")))
    return "\n\n".join(out) + "\n"


def _values_note(rows, translations=None) -> str:
    """A footnote when some row stores more than the key rotation per key (fitted rates)."""
    more = sorted({(r["method"], r["values_per_key"]) for r in rows
                   if (r.get("values_per_key") or 3.0) > 3.0})
    if not more:
        return ""
    names = ", ".join(sorted({m for m, _ in more}))
    vmax = max(v for _, v in more)
    tra = "; moving translations: a slope too" if translations == "own" else ""
    return (f"\nnote: {names} store a fitted velocity with every key (rotations: up to {vmax:g}"
            f" numbers per key and bone, the other rows 3{tra}): compare file sizes with"
            f" `geoanim encode`")


def format_aggregate(agg) -> str:
    """Text table of :func:`aggregate`'s means and q_rot_deg wins."""
    rows = []
    for r in agg["rows"]:
        w = agg["wins"]["q_rot_deg"].get(r["keyset"], {}).get(r["method"])
        rows.append(dict(r, wins="-" if w is None else str(w)))
    head = f"mean over {agg['clips']} clip(s); wins = clips where the method has the lowest q_rot°"
    tab = _table(rows, head_extra=[("clips", "clips", None), ("wins", "wins", None)])
    return head + "\n" + tab + "\n"


_CSV_HEAD = ("clip", "frames", "fps", "joints", "height", "translations")
_CSV_ROW = ("method", "keyset", "step", "rate", "keys", "inbetween") + METRICS + (
    "log_fallbacks", "bytes", "values_per_key")


def csv_rows(results) -> list:
    """Flat dicts (one per clip and row) with fixed keys, for ``csv.DictWriter``.

    ``results``: one :func:`evaluate_clip` result or a list of them.  Missing
    values are ``""``.
    """
    results = results if isinstance(results, list) else [results]
    out = []
    for res in results:
        for r in res["results"]:
            d = {k: res.get(k) for k in _CSV_HEAD}
            d.update({k: r.get(k) for k in _CSV_ROW})
            out.append({k: ("" if v is None else v) for k, v in d.items()})
    return out
