"""Inputs of the command line: folders given as inputs, and amounts like ``2%``.

A folder given as an input stands for the files under it (recursively) whose
extension the command reads; their paths relative to the folder are mirrored
under an output folder.  An amount (``--max-error``, ``--shell``) is a finite
number > 0 or ``P%``, P percent of a clip's skeleton height.
"""

from __future__ import annotations

import math
import os

from .errors import GeoanimError

__all__ = ["FOLDER_INPUTS", "expand_inputs", "parse_amount", "amount_units"]

# Input files taken from a folder given as input, by command (lower-case extensions).
FOLDER_INPUTS = {
    "encode": (".bvh", ".gltf", ".glb"),
    "eval": (".bvh", ".gltf", ".glb"),
    "decode": (".geoanim",),
    "info": (".bvh", ".gltf", ".glb", ".geoanim"),
}


def expand_inputs(inputs, exts, skip=None) -> tuple[list, list]:
    """Inputs with every folder replaced by the files under it whose extension is in
    ``exts`` (recursively: a folder's files sorted by name, then its sub-folders, sorted;
    hidden files and folders skipped).  Returns ``(paths, rels)``: ``rels[i]`` is the
    path of ``paths[i]`` relative to its folder input (mirrored under an output folder),
    or None for an input given as a file.  ``skip``: a folder not to walk into (the
    output folder).  A folder holding no such file is bad input."""
    paths, rels = [], []
    skip_real = os.path.realpath(skip) if skip and skip != "-" else None
    for i in inputs:
        if i == "-" or not os.path.isdir(i):
            paths.append(i)
            rels.append(None)
            continue
        found = []
        for root, dirs, files in os.walk(i):
            dirs[:] = sorted(d for d in dirs if not d.startswith(".")
                             and os.path.realpath(os.path.join(root, d)) != skip_real)
            for f in sorted(files):
                if not f.startswith(".") and f.lower().endswith(exts):
                    full = os.path.join(root, f)
                    found.append((full, os.path.relpath(full, i)))
        if not found:
            raise GeoanimError(f"is a folder holding no {', '.join(exts)} file"
                               " (searched recursively)", i)
        for full, rel in found:
            paths.append(full)
            rels.append(rel)
    return paths, rels


def parse_amount(value: str) -> str:
    """``value`` stripped when it is a finite number > 0 or ``P%`` with such a P;
    otherwise ValueError with what is wrong."""
    s = value.strip()
    num = s[:-1].strip() if s.endswith("%") else s
    try:
        x = float(num)
    except ValueError:
        raise ValueError(f"{value!r} is not a number or a percentage like 2%") from None
    if not (math.isfinite(x) and x > 0):
        raise ValueError(f"{value!r}: give a finite number > 0 (or a percentage like 2%)")
    return s


def amount_units(value: str, height: float) -> float:
    """An amount of :func:`parse_amount` in file units (``P%`` = P percent of ``height``)."""
    if value.endswith("%"):
        return float(value[:-1]) * float(height) / 100.0
    return float(value)
