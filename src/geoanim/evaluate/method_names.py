"""The method names of ``geoanim eval``: the offered rows, their parsing and the translation rules."""

from __future__ import annotations

import math

from ..curves import interpolation as ip
from ..errors import GeoanimError

__all__ = ["BASIC_METHODS", "REFERENCE_METHODS", "TRANSLATION_RULES", "default_methods", "parse_method",
           "split_methods"]

BASIC_METHODS = ("step", "linear", "slerp", "squad", "spline")

REFERENCE_METHODS = ("exact",)
"""Rows offered on request only, never marked best nor counted as wins: ``exact``
keeps the source rotation at every frame (no rotation error), so its position
errors are those of the keys' linear translations alone; under
``translations="linear"`` it is the floor of every row's ``q_loc`` up to a
cancellation of errors."""

TRANSLATION_RULES = ("own", "linear")
"""``translations=`` of :func:`evaluate_clip`: each row's own rule, or linear for every row."""

def default_methods() -> list:
    """``step linear slerp squad spline``, every geodesic-family mode (``geodesic``
    first, the others sorted) and, for every mode other than ``geodesic`` (whose
    ``beta = gamma = 1`` case is ``slerp``), its ``MODE:1,1,left`` row."""
    modes = sorted(m for m in ip.GEODESIC_MODES if m != "geodesic")
    return list(BASIC_METHODS) + ["geodesic"] + modes + [f"{m}:1,1,left" for m in modes]


def parse_method(name: str) -> dict:
    """``{"name", "kind", ...}`` of a method name.

    kind ``basic`` (``step``, ``linear``, ...), ``fitted`` (a geodesic-family
    mode fitted per bone) or ``fixed`` (``geodesic:BETA,GAMMA,SIDE``: one metric
    for every bone; the label is normalised to ``geodesic:%g,%g,left|right``).
    """
    s = str(name).strip()
    if s in BASIC_METHODS or s in REFERENCE_METHODS:
        return {"name": s, "kind": "basic"}
    if s in ip.GEODESIC_MODES:
        return {"name": s, "kind": "fitted", "mode": s}
    if ":" in s:
        mode, _, arg = s.partition(":")
        mode = mode.strip()
        if mode in ip.GEODESIC_MODES:
            parts = [p.strip() for p in arg.split(",")]
            if len(parts) != 3:
                raise GeoanimError(f"method {s!r}: expected {mode}:BETA,GAMMA,SIDE "
                                   "(e.g. geodesic:1.5,0.8,left)")
            try:
                b, g = float(parts[0]), float(parts[1])
            except ValueError:
                raise GeoanimError(f"method {s!r}: BETA and GAMMA must be numbers") from None
            if not (math.isfinite(b) and math.isfinite(g) and b > 0 and g > 0):
                raise GeoanimError(f"method {s!r}: BETA and GAMMA must be finite and > 0")
            side = parts[2].lower()
            if side not in ("left", "right"):
                raise GeoanimError(f"method {s!r}: SIDE must be left or right")
            return {"name": f"{mode}:{b:g},{g:g},{side}", "kind": "fixed", "mode": mode,
                    "beta": b, "gamma": g, "side": side}
    known = ", ".join(default_methods() + ["geodesic:BETA,GAMMA,SIDE"] + list(REFERENCE_METHODS))
    raise GeoanimError(f"unknown method {s!r} (known: {known})")


def split_methods(text: str) -> list:
    """Method names from a comma-separated string, keeping ``geodesic:B,G,S`` whole.

    ``"slerp,geodesic:1,1,left,squad"`` -> ``["slerp", "geodesic:1,1,left", "squad"]``.
    """
    out, parts = [], [p.strip() for p in str(text).split(",")]
    i = 0
    while i < len(parts):
        p = parts[i]
        if ":" in p:
            out.append(",".join(parts[i:i + 3]))
            i += 3
        else:
            if p:
                out.append(p)
            i += 1
    return out
