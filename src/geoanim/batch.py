"""Inputs and outputs of the command line: folders given as inputs, the output
path of each input, and amounts like ``2%``.

A folder given as an input stands for the files under it (recursively) whose
extension the command reads; their paths relative to the folder are mirrored
under an output folder (:func:`plan_outputs`; usage errors are click's).  An amount (``--max-error``, ``--shell``) is a finite
number > 0 or ``P%``, P percent of a clip's skeleton height.
"""

from __future__ import annotations

import math
import os

import click

from .errors import GeoanimError
from .fileio import same_file

__all__ = ["FOLDER_INPUTS", "REENCODE_REFUSED", "REENCODE_NOTE", "expand_inputs", "plan_outputs",
           "check_writable_folder", "parse_amount", "amount_option", "amount_units"]

# A .geoanim container as input of encode: refused without --force, noted with it.
REENCODE_REFUSED = ("is already a .geoanim container: encoding it again adds a second generation"
                    " of loss, and the error shown would be measured against its own decode, not"
                    " the original clip (encode the original, or give --force)")
REENCODE_NOTE = "; error vs the decoded .geoanim input, not its original"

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


def check_writable_folder(folder: str, shown: str) -> None:
    """An output folder (``shown`` in messages) that exists and can be written to."""
    folder = folder or "."
    if not os.path.isdir(folder):
        raise GeoanimError("output folder does not exist", shown)
    if not os.access(folder, os.W_OK | os.X_OK):
        raise GeoanimError("output folder is not writable", shown)


def _same_file(a: str, b: str) -> bool:
    return a != "-" and b != "-" and same_file(a, b)


def plan_outputs(inputs, output: str, ext: str, rels=None) -> list:
    """Output path of each input.

    One input and ``output`` not a folder: ``output`` itself (``-`` = stdout).
    Otherwise ``output`` is a folder (created if missing) holding
    ``<stem>.<ext>`` per input; an input found in a folder input (``rels[i]``, its
    path relative to that folder) keeps its sub-folders: ``OUT/<rel minus ext>.<ext>``.
    """
    rels = list(rels) if rels is not None else [None] * len(inputs)
    folder_mode = (len(inputs) > 1 or output.endswith(("/", os.sep))
                   or (output != "-" and os.path.isdir(output))
                   or any(r is not None for r in rels))
    if not folder_mode:
        if output != "-":
            check_writable_folder(os.path.dirname(os.path.abspath(output)), output)
            for i in inputs:
                if _same_file(i, output):
                    raise GeoanimError("refusing to write the output over its own input", output)
        return [output]
    if output == "-":
        raise click.UsageError("several inputs need -o FOLDER, not -o - (stdout)")
    if os.path.exists(output) and not os.path.isdir(output):
        raise click.UsageError(f"several inputs need -o FOLDER, and {output} is a file")
    if "-" in inputs:
        raise click.UsageError("stdin (-) as input needs -o FILE (one input, not a folder)")
    try:
        os.makedirs(output, exist_ok=True)
    except OSError as e:
        raise GeoanimError(f"cannot create the output folder: {e.strerror or e}", output) from None
    check_writable_folder(output, output)
    outs, seen = [], {}
    for i, rel in zip(inputs, rels):
        if rel is not None:
            o = os.path.join(output, f"{os.path.splitext(rel)[0]}.{ext}")
        else:
            stem = os.path.splitext(os.path.basename(os.path.normpath(i)))[0] or "out"
            o = os.path.join(output, f"{stem}.{ext}")
        if o in seen:
            raise click.UsageError(f"{seen[o]} and {i} would both be written to {o}")
        seen[o] = i
        if any(_same_file(x, o) for x in inputs):
            raise GeoanimError("refusing to write the output over its own input", o)
        outs.append(o)
    return outs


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


def amount_option(ctx, param, value):
    """click callback of ``--max-error`` / ``--shell``: :func:`parse_amount`, so that a bad
    value is a usage error (``Invalid value for '--max-error': ...``), not a fault of an input."""
    try:
        return None if value is None else parse_amount(value)
    except ValueError as e:
        raise click.BadParameter(str(e)) from None


def amount_units(value: str, height: float) -> float:
    """An amount of :func:`parse_amount` in file units (``P%`` = P percent of ``height``)."""
    if value.endswith("%"):
        return float(value[:-1]) * float(height) / 100.0
    return float(value)
