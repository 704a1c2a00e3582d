#!/usr/bin/env python3
"""Rate-distortion of geoanim against gltfpack and glTF-Transform (issue 8).

For every skinned glTF model of the corpus and for a few BVH clips converted to
GLB by geoanim, this script

* runs **gltfpack** (``-cc -kn -af RATE -ar BITS`` for RATE 30, 15, 10 and BITS
  12, 8), **glTF-Transform** (``resample --tolerance T`` then ``meshopt``, for
  T 1e-4, 1e-3, 1e-2) and **geoanim** (``encoder.encode.encode_clip`` at key steps
  1, 2, 4, 8, 16 and rotation bits 12, 10, plus step 1 at 16 bits);
* counts the bytes each output spends on animation data (:func:`animation_bytes`
  for glTF, the whole container for geoanim);
* reads every result back at the original clip's frame times (meshopt output is
  decompressed with ``gltf-transform copy`` first; quantized outputs use
  normalized-integer accessors, which :func:`geoanim.io.gltf.read_gltf` decodes)
  and measures ``q_rot_deg``, ``q_loc_rel`` and ``vv_max`` against the original
  with :func:`geoanim.metrics.compare_clips`;
* writes ``docs/rate-distortion.md`` (tables, a computed summary) and
  ``docs/rate-distortion.png`` (bytes against ``vv_max``, one curve per tool).

It installs nothing.  The peers come from npm, into a folder outside the
checkout::

    npm install --prefix /opt/geoanim-peers gltfpack @gltf-transform/cli

``--tools DIR`` (default ``$GEOANIM_PEERS``, else ``/opt/geoanim-peers``) is that
folder; ``node`` must be on ``PATH``.

Usage::

    python benchmarks/compare_peers.py [--tools DIR] [--corpus DIR] [--bvh A.bvh,B.bvh]
                                       [--max-frames 600] [--out-md PATH] [--out-png PATH]
                                       [--readme PATH] [--quick] [--keep DIR]

A full run also regenerates the block between the ``rate-distortion`` markers of
``README.md`` (``--readme ''`` leaves it alone).  ``--quick`` (CesiumMan and 120
frames of walk60) writes ``./rate-distortion-quick.{md,png}`` instead.  About
6-8 minutes on the 2-core machine for the default set; every peer command is
printed as it runs.
"""

from __future__ import annotations

import argparse
import io
import json
import lzma
import math
import os
import pathlib
import shlex
import shutil
import struct
import subprocess
import sys
import tempfile
import time
import traceback
import zlib

import numpy as np

ROOT = pathlib.Path(__file__).resolve().parent.parent
if str(ROOT / "src") not in sys.path:
    sys.path.insert(0, str(ROOT / "src"))

from geoanim.encoder import encode as codec  # noqa: E402
from geoanim.format import container as ct  # noqa: E402
from geoanim.format import v3  # noqa: E402
from geoanim.core import quaternion as qm  # noqa: E402
from geoanim.clip import Clip  # noqa: E402
from geoanim.errors import GeoanimError  # noqa: E402
from geoanim.metrics import compare_clips  # noqa: E402
from geoanim.io.formats import read_clip, write_clip  # noqa: E402
from geoanim.io.gltf import read_gltf  # noqa: E402
from geoanim.decode import decode_bytes  # noqa: E402

DEFAULT_TOOLS = "/opt/geoanim-peers"
INSTALL = "npm install --prefix {dir} gltfpack @gltf-transform/cli"

GLTFPACK_SETTINGS = tuple((af, ar) for af in (30, 15, 10) for ar in (12, 8))
TRANSFORM_TOLERANCES = (0.0001, 0.001, 0.01)
GEOANIM_SETTINGS = ((1, 16),) + tuple((step, bits) for bits in (12, 10) for step in (1, 2, 4, 8, 16))
"""(step, bits) pairs: every key kept at 16 bits, then steps 1..16 at 12 and 10 bits (bits 16
with step > 1 is dominated by 12 bits: a few % fewer bytes for the same error, measured)."""
GEOANIM_BOUNDS = ("0.03%", "0.1%", "0.3%", "1%")
"""``--max-error`` settings (version-3 containers, the default encoder at 0.1 %)."""
DEFAULT_BVH = ("bvh/games-105/walk60.bvh", "bvh/animated-drawings/fair1_zombie.bvh",
               "bvh/cmu-cgspeed/01_01.bvh")
QUICK_MODELS = ("CesiumMan",)
QUICK_BVH = ("bvh/games-105/walk60.bvh",)
QUICK_WINDOW = 120
TOOLS = ("geoanim", "gltfpack", "gltf-transform")
METRIC_KEYS = ("q_rot_deg", "max_rot_deg", "q_loc_rel", "vv_max", "vv_max_rel")


# ---------------------------------------------------------------------------
# peers
# ---------------------------------------------------------------------------

def find_tools(folder) -> dict:
    """``{"gltfpack": path, "gltf-transform": path, "node": path}`` of the npm
    install in ``folder``; raises GeoanimError with the install line when missing."""
    folder = pathlib.Path(folder)
    bins = folder / "node_modules" / ".bin"
    out = {"node": shutil.which("node")}
    for name in ("gltfpack", "gltf-transform"):
        p = bins / name
        out[name] = str(p) if p.exists() else None
    missing = [k for k, v in out.items() if not v]
    if missing:
        hint = ("install Node.js (e.g. apt-get install nodejs npm), then " if out["node"] is None else "")
        raise GeoanimError(f"missing {', '.join(missing)} (looked in {bins}); {hint}run:\n    "
                           + INSTALL.format(dir=shlex.quote(str(folder)))
                           + "\nor pass --tools DIR / set GEOANIM_PEERS to the folder of that install")
    return out


def tool_versions(tools: dict) -> dict:
    """Version strings of node, gltfpack and gltf-transform (``?`` when unknown)."""
    out = {}
    try:
        out["node"] = subprocess.run([tools["node"], "--version"], capture_output=True, text=True,
                                     timeout=60).stdout.strip() or "?"
    except (OSError, subprocess.SubprocessError):
        out["node"] = "?"
    for name, pkg in (("gltfpack", "gltfpack"), ("gltf-transform", "@gltf-transform/cli")):
        pj = pathlib.Path(tools[name]).resolve().parent
        version = "?"
        for d in [pj, *pj.parents][:4]:
            f = d / "package.json"
            if f.is_file():
                try:
                    meta = json.loads(f.read_text())
                except (OSError, ValueError):
                    continue
                if meta.get("name") == pkg:
                    version = str(meta.get("version", "?"))
                    break
        out[name] = version
    return out


class Runner:
    """Runs peer commands, printing each one (paths relative to the work folder)."""

    def __init__(self, work: pathlib.Path, verbose: bool = True):
        self.work = work
        self.verbose = verbose
        self.count = 0

    def show(self, cmd) -> str:
        def short(a):
            a = str(a)
            try:
                return str(pathlib.Path(a).relative_to(self.work))
            except ValueError:
                return a
        parts = [short(a) for a in cmd]
        parts[0] = os.path.basename(parts[0])
        return shlex.join(parts)

    def __call__(self, cmd, timeout=300):
        cmd = [str(c) for c in cmd]
        self.count += 1
        if self.verbose:
            print("  $ " + self.show(cmd), flush=True)
        try:
            p = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout, cwd=self.work)
        except subprocess.TimeoutExpired:
            raise GeoanimError(f"{os.path.basename(cmd[0])} timed out after {timeout} s") from None
        if p.returncode != 0:
            msg = (p.stderr.strip() or p.stdout.strip()).splitlines()
            raise GeoanimError(f"{os.path.basename(cmd[0])} exited {p.returncode}: "
                               + (msg[-1] if msg else "(no output)"))
        return p


# ---------------------------------------------------------------------------
# glTF bytes
# ---------------------------------------------------------------------------

def gltf_json(data: bytes) -> dict:
    """The JSON document of a ``.glb`` or ``.gltf`` file's bytes."""
    if data[:4] == b"glTF":
        n, kind = struct.unpack_from("<I4s", data, 12)
        if kind != b"JSON":
            raise GeoanimError("GLB first chunk is not JSON")
        return json.loads(data[20:20 + n].decode("utf-8"))
    return json.loads(data.decode("utf-8-sig"))


_COMPONENT_SIZE = {5120: 1, 5121: 1, 5122: 2, 5123: 2, 5125: 4, 5126: 4}
_NCOMP = {"SCALAR": 1, "VEC2": 2, "VEC3": 3, "VEC4": 4, "MAT2": 4, "MAT3": 9, "MAT4": 16}
_MESHOPT = ("EXT_meshopt_compression", "KHR_meshopt_compression")


def _accessor_views(acc: dict) -> list:
    """[(bufferView, byte span)] of an accessor: its data and its sparse parts."""
    out = []
    esize = _COMPONENT_SIZE.get(acc.get("componentType"), 4) * _NCOMP.get(acc.get("type"), 1)
    if "bufferView" in acc:
        out.append((acc["bufferView"], esize * int(acc.get("count", 0))))
    sp = acc.get("sparse")
    if isinstance(sp, dict):
        k = int(sp.get("count", 0))
        ind, val = sp.get("indices", {}), sp.get("values", {})
        if "bufferView" in ind:
            out.append((ind["bufferView"], _COMPONENT_SIZE.get(ind.get("componentType"), 4) * k))
        if "bufferView" in val:
            out.append((val["bufferView"], esize * k))
    return out


def _stored_length(view: dict) -> int:
    """Bytes a bufferView occupies in the file: the compressed length for meshopt."""
    ext = view.get("extensions") or {}
    for name in _MESHOPT:
        if isinstance(ext.get(name), dict) and "byteLength" in ext[name]:
            return int(ext[name]["byteLength"])
    return int(view.get("byteLength", 0))


def animation_bytes(doc: dict) -> dict:
    """Bytes of a glTF document's binary data spent on animations.

    The sum, over bufferViews that hold animation-sampler accessors (inputs and
    outputs of every animation, sparse parts included), of the bytes the view
    occupies in the file: its ``byteLength``, or for a meshopt-compressed view
    (``EXT_meshopt_compression`` / ``KHR_meshopt_compression``) the compressed
    ``byteLength`` of the extension.  A view that also holds other data
    (accessors not used by animations, images) counts only the animation
    accessors' share: their uncompressed byte span, scaled by the view's
    compression ratio.  Meshes, skins (inverse bind matrices) and textures are
    not counted, nor is the JSON.

    Returns ``{"bytes", "views", "shared_views", "compressed_views", "json_bytes"}``;
    ``json_bytes`` is the compact JSON of the animations and of their accessors
    and bufferViews (informational).
    """
    accessors = doc.get("accessors") or []
    views = doc.get("bufferViews") or []
    anim = set()
    for a in doc.get("animations") or []:
        for s in a.get("samplers") or []:
            for k in ("input", "output"):
                if isinstance(s.get(k), int):
                    anim.add(s[k])
    span = {}      # view -> animation bytes (uncompressed)
    other = set()  # views holding anything else
    for i, acc in enumerate(accessors):
        for v, n in _accessor_views(acc):
            if i in anim:
                span[v] = span.get(v, 0) + n
            else:
                other.add(v)
    for img in doc.get("images") or []:
        if "bufferView" in img:
            other.add(img["bufferView"])
    total, shared, compressed = 0.0, 0, 0
    for v in sorted(span):
        view = views[v]
        stored = _stored_length(view)
        if stored != int(view.get("byteLength", 0)):
            compressed += 1
        if v in other:
            shared += 1
            full = max(int(view.get("byteLength", 0)), 1)
            total += stored * min(span[v], full) / full
        else:
            total += stored
    anim_json = {"animations": doc.get("animations") or [],
                 "accessors": [accessors[i] for i in sorted(anim) if i < len(accessors)],
                 "bufferViews": [views[v] for v in sorted(span)]}
    js = json.dumps(anim_json, separators=(",", ":"), sort_keys=True)
    return {"bytes": int(round(total)), "views": len(span), "shared_views": shared,
            "compressed_views": compressed, "json_bytes": len(js.encode("utf-8"))}


def animated_nodes(doc: dict) -> set:
    """Node indices targeted by translation / rotation / scale channels."""
    out = set()
    for a in doc.get("animations") or []:
        for ch in a.get("channels") or []:
            t = ch.get("target") or {}
            if t.get("path") in ("translation", "rotation", "scale") and isinstance(t.get("node"), int):
                out.add(t["node"])
    return out


# ---------------------------------------------------------------------------
# geoanim bytes
# ---------------------------------------------------------------------------

def container_sections(data: bytes) -> dict:
    """``{tag: uncompressed body length}`` of a ``.geoanim`` container's sections."""
    _, _, payload = ct.peek(data)
    out, pos = {}, 0
    while pos + 16 <= len(payload):
        tag = payload[pos:pos + 4].decode("ascii", "replace")
        _, n = struct.unpack_from("<IQ", payload, pos + 4)
        out[tag] = n
        pos += 16 + n
    return out


def container_core_bytes(data: bytes, drop=("SKEL", "XTRA")) -> int:
    """Size of the container without the sections ``drop`` (skeleton, writer hints):
    header + the smallest of the remaining payload stored / zlib / xz (as
    :func:`geoanim.format.container.pack` chooses) + checksum.  An estimate of the
    bytes that hold only the animation, for comparison with glTF, whose
    skeleton (nodes) is not counted either."""
    is3 = v3.is_v3(data)
    payload = v3.payload(data) if is3 else ct.peek(data)[2]
    keep, pos = [], 0
    while pos + 16 <= len(payload):
        tag = payload[pos:pos + 4]
        _, n = struct.unpack_from("<IQ", payload, pos + 4)
        if tag.decode("ascii", "replace") not in drop:
            keep.append(payload[pos:pos + 16 + n])
        pos += 16 + n
    body = b"".join(keep)
    sizes = [len(body), len(zlib.compress(body, 9))]
    if not is3:                      # version 3 stores none or zlib
        sizes.append(len(lzma.compress(body, format=lzma.FORMAT_XZ, check=lzma.CHECK_NONE,
                                       preset=9 | lzma.PRESET_EXTREME)))
    return ct.HEADER_SIZE + min(sizes) + ct.TRAILER_SIZE


# ---------------------------------------------------------------------------
# reading results back
# ---------------------------------------------------------------------------

def _base_name(name: str) -> str:
    """A joint name without the ``.<node>`` suffix geoanim adds to repeated names."""
    head, dot, tail = name.rpartition(".")
    return head if dot and tail.isdigit() else name


def joint_map(ref_names, cand_names, fixed=None) -> tuple[list, list]:
    """(candidate index or None per reference joint, names of unmatched joints).

    ``fixed`` (reference joint -> candidate joint) is used first (e.g. unnamed
    nodes matched by skin position).  The others are matched by name; a name
    geoanim made unique with a ``.<node>`` suffix (node indices differ between
    tools) is matched by its base name when that is unique on both sides."""
    fixed = fixed or {}
    exact = {n: i for i, n in enumerate(cand_names)}
    base_c = {}
    for i, n in enumerate(cand_names):
        base_c.setdefault(_base_name(n), []).append(i)
    base_r = {}
    for n in ref_names:
        base_r[_base_name(n)] = base_r.get(_base_name(n), 0) + 1
    out, missing = [], []
    for j, n in enumerate(ref_names):
        i = fixed[j] if j in fixed else exact.get(n)
        if i is None and j not in fixed:
            b = _base_name(n)
            if base_r.get(b) == 1 and len(base_c.get(b, ())) == 1:
                i = base_c[b][0]
        if i is None:
            missing.append(n)
        out.append(i)
    return out, missing


def frame_positions(ref_frames: int, ref_offset: float, cand_frames: int, cand_offset: float,
                    fps: float) -> np.ndarray:
    """Candidate frame position (float, clamped to the candidate) of each
    reference frame, both clips on grids ``offset + k / fps``: a player holds
    the first / last value outside a clip's key range."""
    x = np.arange(ref_frames) + (ref_offset - cand_offset) * fps
    return np.clip(x, 0, max(cand_frames - 1, 0))


def _take(arr: np.ndarray, x: np.ndarray, rotation: bool) -> np.ndarray:
    """``arr`` (F, ...) at fractional frame positions ``x`` (lerp / slerp)."""
    i0 = np.floor(x + 1e-6).astype(np.int64)
    u = x - i0
    i0 = np.clip(i0, 0, len(arr) - 1)
    if np.all(np.abs(u) <= 1e-6):
        return arr[i0]
    i1 = np.clip(i0 + 1, 0, len(arr) - 1)
    u = np.clip(u, 0.0, 1.0)
    if rotation:
        return qm.slerp(arr[i0], arr[i1], u[:, None])
    return arr[i0] + u.reshape((-1,) + (1,) * (arr.ndim - 1)) * (arr[i1] - arr[i0])


def align_candidate(ref: Clip, cand: Clip, fixed=None) -> tuple[Clip, list]:
    """``cand`` on ``ref``'s joints and frames: (clip, notes).

    Joints are matched by name (:func:`joint_map`); a reference joint that the
    candidate lacks keeps the reference's rest pose (and is reported).  Frames:
    the candidate is read at the reference's rate, so frame ``f`` of the
    reference is frame ``f + (t0_ref - t0_cand) * fps`` of the candidate (held
    at the ends; interpolated if the start times differ by a fraction of a frame)."""
    notes = []
    idx, missing = joint_map(ref.skeleton.names, cand.skeleton.names, fixed)
    if missing:
        notes.append(f"{len(missing)} joint(s) not found by name, rest pose used: "
                     + ", ".join(missing[:5]) + (" ..." if len(missing) > 5 else ""))
    ex_r = ref.extra if isinstance(ref.extra, dict) else {}
    ex_c = cand.extra if isinstance(cand.extra, dict) else {}
    x = frame_positions(ref.frames, float(ex_r.get("gltf_time_offset", 0.0) or 0.0), cand.frames,
                        float(ex_c.get("gltf_time_offset", 0.0) or 0.0), ref.fps)
    if np.any(np.abs(x - np.round(x)) > 1e-6):
        notes.append("start time differs by a fraction of a frame: candidate interpolated")
    F, J = ref.frames, ref.joints
    rot = np.repeat(ref.skeleton.rest_rotations[None], F, axis=0)
    tra = np.repeat(ref.skeleton.offsets[None], F, axis=0)
    sca = np.repeat(ref.skeleton.rest_scales[None], F, axis=0)
    have = [j for j in range(J) if idx[j] is not None]
    ci = [idx[j] for j in have]
    if have:
        rot[:, have] = _take(cand.rotations[:, ci], x, True)
        tra[:, have] = _take(cand.translations[:, ci], x, False)
        sca[:, have] = _take(cand.scales_or_ones()[:, ci], x, False)
    scales = sca if (ref.scales is not None or np.any(np.abs(sca - 1) > 1e-6)) else None
    out = Clip(skeleton=ref.skeleton, fps=ref.fps, rotations=rot, translations=tra, scales=scales,
               animated_rotation=ref.animated_rotation, animated_translation=ref.animated_translation,
               animated_scale=ref.animated_scale, name=ref.name, source_format="gltf")
    return out, notes


def skin_matches(ref: Clip, ref_skin: list, unnamed, cand: Clip, cand_doc: dict) -> dict:
    """{reference joint: candidate joint} for the reference joints whose node has
    no name (geoanim calls them ``node<index>``, and indices change between
    tools), matched by their position in the skin's ``joints`` list.

    ``ref_skin``: the reference skin's joint nodes; ``unnamed``: reference node
    indices without a name."""
    skins = cand_doc.get("skins") or []
    si = cand.extra.get("gltf_skin") if isinstance(cand.extra, dict) else None
    if not ref_skin or not isinstance(si, int) or not 0 <= si < len(skins):
        return {}
    cj = skins[si].get("joints") or []
    if len(cj) != len(ref_skin):
        return {}
    cnode = {n: i for i, n in enumerate(cand.skeleton.gltf_nodes or ())}
    out = {}
    for j, node in enumerate(ref.skeleton.gltf_nodes or ()):
        if node in unnamed and node in ref_skin:
            c = cnode.get(cj[ref_skin.index(node)])
            if c is not None:
                out[j] = c
    return out


def read_back(path: pathlib.Path, ref: Clip, ref_skin=None, unnamed=()) -> tuple[Clip, list]:
    """Read a (decompressed) glTF result at ``ref``'s rate and align it to
    ``ref`` (joints by name, unnamed skin joints by skin position)."""
    data = path.read_bytes()
    cand = read_gltf(data, str(path), fps=ref.fps, base_dir=str(path.parent))
    fixed = skin_matches(ref, list(ref_skin or ()), set(unnamed), cand, gltf_json(data)) if unnamed else {}
    return align_candidate(ref, cand, fixed)


def metrics(ref: Clip, cand: Clip) -> dict:
    """``q_rot_deg``, ``max_rot_deg``, ``q_loc_rel``, ``vv_max``, ``vv_max_rel`` over every frame."""
    m = compare_clips(ref, cand)
    return {k: m.get(k) for k in METRIC_KEYS}


# ---------------------------------------------------------------------------
# models
# ---------------------------------------------------------------------------

def corpus_root(arg=None) -> pathlib.Path:
    if arg:
        return pathlib.Path(arg).resolve()
    return pathlib.Path(os.environ.get("GEOANIM_CORPUS", ROOT.parent / "shared" / "corpus")).resolve()


def skinned_models(corpus: pathlib.Path) -> list:
    """Sorted (model name, path) of every skinned, animated glTF model: one file
    per model folder (its GLB, else its first ``.gltf``)."""
    models = {}
    for p in sorted((corpus / "gltf").rglob("*")):
        if p.suffix.lower() not in (".gltf", ".glb"):
            continue
        rel = p.relative_to(corpus / "gltf")
        model = rel.parts[1] if len(rel.parts) > 2 else rel.parts[0]
        rank = (0 if p.suffix.lower() == ".glb" else 1, rel.as_posix())
        if model not in models or rank < models[model][0]:
            models[model] = (rank, p)
    out = []
    for m in sorted(models):
        p = models[m][1]
        try:
            doc = gltf_json(p.read_bytes())
        except (OSError, ValueError, GeoanimError):
            continue
        if doc.get("skins") and doc.get("animations"):
            out.append((m, p))
    return out


def near_constant_tracks(clip: Clip) -> int:
    """Translation and scale tracks that change over time, but by less than
    1e-5 x the skeleton height (translations) or 1e-5 (scales)."""
    h = clip.skeleton.height()
    n = 0
    for arr, tol in ((clip.translations, 1e-5 * h), (clip.scales, 1e-5)):
        if arr is None or clip.frames < 2:
            continue
        ptp = np.ptp(arr, axis=0).max(axis=-1)
        n += int(np.count_nonzero((ptp > 0) & (ptp < tol)))
    return n


def window(clip: Clip, n: int, start: int = 0) -> Clip:
    """``n`` frames from ``start`` (``n <= 0``: all), without writer hints."""
    if n <= 0 or clip.frames - start <= n:
        n = clip.frames - start
    return clip.window(start, start + n).copy_with(extra={})


def pose_jump(clip: Clip, limit_deg: float = 30.0, factor: float = 3.0):
    """(first-step angle, largest later step angle) in degrees when frame 0 is
    a different pose (e.g. a T-pose before the motion): some joint turns more
    than ``limit_deg`` from frame 0 to 1 and more than ``factor`` times the
    largest turn of any joint between later frames; else None."""
    if clip.frames < 3:
        return None
    step = np.degrees(qm.angle(clip.rotations[1:], clip.rotations[:-1])).max(axis=1)
    first, later = float(step[0]), float(step[1:].max())
    return (first, later) if first > limit_deg and first > factor * later else None


def prepare(kind: str, name: str, src: pathlib.Path, work: pathlib.Path, max_frames: int) -> dict:
    """The peers' input file and the reference clip of one model.

    glTF whose animation only moves the skeleton geoanim reads: the file itself.
    Otherwise (BVH; a glTF that animates nodes outside the chosen skin) geoanim
    writes the clip as a skeleton-only GLB and that file is everyone's input.
    The reference is that input read by geoanim at its key rate."""
    notes = []
    mdir = work / name
    mdir.mkdir(parents=True, exist_ok=True)
    if kind == "gltf":
        clip = read_clip(str(src))
        doc = gltf_json(src.read_bytes())
        outside = animated_nodes(doc) - set(clip.skeleton.gltf_nodes or ())
        if not outside and max_frames > 0 and clip.frames > max_frames:
            outside = {"window"}
        if not outside:
            return {"name": name, "kind": kind, "source": src, "input": src, "ref": clip,
                    "notes": notes, "frames_total": clip.frames}
        notes.append(f"the animation moves {len(outside)} node(s) outside the skin geoanim reads "
                     f"(skin {clip.extra.get('gltf_skin')}, {clip.joints} joints): every tool is run "
                     "on that skeleton, written by geoanim as a skeleton-only GLB")
    else:
        clip = read_clip(str(src))
    total = clip.frames
    start = 0
    jump = pose_jump(window(clip, max_frames)) if kind == "bvh" else None
    if jump:
        start = 1
        notes.append(f"frame 0 is another pose (a joint turns {jump[0]:.0f}° from frame 0 to 1, "
                     f"at most {jump[1]:.0f}° between later frames): the window starts at frame 1")
    w = window(clip, max_frames, start)
    if w.frames < total:
        notes.append(f"frames {start}..{start + w.frames - 1} of {total}")
    inp = mdir / "input.glb"
    inp.write_bytes(write_clip(w, "glb"))
    ref = read_gltf(inp.read_bytes(), str(inp), base_dir=str(mdir))
    return {"name": name, "kind": kind, "source": src, "input": inp, "ref": ref, "notes": notes,
            "frames_total": total}


# ---------------------------------------------------------------------------
# runs
# ---------------------------------------------------------------------------

def _row(tool, setting, order, **kw) -> dict:
    r = {"tool": tool, "setting": setting, "order": order, "bytes": None, "core_bytes": None,
         "json_bytes": None, "bin_json": None, "error": None, "notes": []}
    r.update({k: None for k in METRIC_KEYS})
    r.update(kw)
    return r


def _measure_gltf(row, out: pathlib.Path, dec: pathlib.Path, model: dict, run: Runner, tools: dict):
    ref = model["ref"]
    doc = gltf_json(out.read_bytes())
    ab = animation_bytes(doc)
    row["bytes"] = ab["bytes"]
    row["json_bytes"] = ab["json_bytes"]
    row["bin_json"] = ab["bytes"] + ab["json_bytes"]
    if ab["shared_views"]:
        row["notes"].append(f"{ab['shared_views']} bufferView(s) shared with other data (pro rata)")
    used = set(doc.get("extensionsRequired") or []) | set(doc.get("extensionsUsed") or [])
    if used & set(_MESHOPT):
        run([tools["gltf-transform"], "copy", out, dec])
        path = dec
    else:
        path = out
    cand, notes = read_back(path, ref, model.get("skin_joints"), model.get("unnamed", ()))
    row["notes"].extend(notes)
    row.update(metrics(ref, cand))


def run_gltfpack(model, run: Runner, tools: dict) -> list:
    rows = []
    mdir = model["ref_dir"]
    for k, (af, ar) in enumerate(GLTFPACK_SETTINGS):
        setting = f"-af {af} -ar {ar}"
        row = _row("gltfpack", setting, k)
        out = mdir / f"gltfpack-af{af}-ar{ar}.glb"
        dec = mdir / f"gltfpack-af{af}-ar{ar}.dec.glb"
        try:
            run([tools["gltfpack"], "-i", model["input"], "-o", out, "-cc", "-kn",
                 "-af", af, "-ar", ar])
            _measure_gltf(row, out, dec, model, run, tools)
        except GeoanimError as e:
            row["error"] = e.message if hasattr(e, "message") else str(e)
        except Exception as e:          # an internal error: recorded, the run goes on
            traceback.print_exc()
            row["error"] = f"internal error {type(e).__name__}: {e}"
        rows.append(row)
    return rows


def run_transform(model, run: Runner, tools: dict) -> list:
    rows = []
    mdir = model["ref_dir"]
    gt = tools["gltf-transform"]
    for k, tol in enumerate(TRANSFORM_TOLERANCES):
        setting = f"resample --tolerance {tol:g} + meshopt"
        row = _row("gltf-transform", setting, k)
        tag = f"{tol:g}"
        res = mdir / f"gt-{tag}.resampled.glb"
        out = mdir / f"gt-{tag}.glb"
        dec = mdir / f"gt-{tag}.dec.glb"
        try:
            run([gt, "resample", model["input"], res, "--tolerance", f"{tol:g}"])
            run([gt, "meshopt", res, out])
            _measure_gltf(row, out, dec, model, run, tools)
        except GeoanimError as e:
            row["error"] = e.message if hasattr(e, "message") else str(e)
        except Exception as e:          # an internal error: recorded, the run goes on
            traceback.print_exc()
            row["error"] = f"internal error {type(e).__name__}: {e}"
        rows.append(row)
    return rows


def run_geoanim(model, settings=GEOANIM_SETTINGS, bounds=GEOANIM_BOUNDS) -> list:
    rows = []
    ref = model["ref"]
    runs = [(f"--step {step} --bits {bits}", {"step": step, "bits": bits}) for step, bits in settings]
    runs += [(f"--max-error {b}", {"max_error": b}) for b in bounds]
    for k, (setting, opts) in enumerate(runs):
        row = _row("geoanim", setting, k)
        try:
            data, _ = codec.encode_clip(ref, **opts)
            row["bytes"] = len(data)
            row["core_bytes"] = container_core_bytes(data)
            dec = decode_bytes(data, "<container>", fps=ref.fps)
            if dec.frames != ref.frames:
                raise GeoanimError(f"decoded {dec.frames} frames, the source has {ref.frames}")
            row.update(metrics(ref, dec))
        except GeoanimError as e:
            row["error"] = e.message if hasattr(e, "message") else str(e)
        except Exception as e:          # an internal error: recorded, the run goes on
            traceback.print_exc()
            row["error"] = f"internal error {type(e).__name__}: {e}"
        rows.append(row)
    return rows


# ---------------------------------------------------------------------------
# summary
# ---------------------------------------------------------------------------

VARIANTS = (("container", "bytes", "bytes"), ("core", "core_bytes", "bytes"),
            ("bin+JSON", "bytes", "bin_json"))
"""Byte comparisons (name, geoanim key, peer key): the whole container against the
peers' animation binary data; the container without its skeleton section
against the same; the whole container against the peers' binary data plus
their animation JSON."""


def cheapest_within(rows, vv: float, key="bytes"):
    """The row of ``rows`` with the fewest ``key`` bytes among those with
    ``vv_max <= vv`` (ties: the lower vv_max, then the order), or None."""
    ok = [r for r in rows if r.get(key) is not None and r.get("vv_max") is not None
          and r["vv_max"] <= vv * (1 + 1e-9) + 1e-15]
    if not ok:
        return None
    return min(ok, key=lambda r: (r[key], r["vv_max"], r["order"]))


def compare_tools(rows, peer: str, key="bytes", peer_key="bytes") -> list:
    """For each valid ``peer`` row: ``{peer row, geoanim row (or None), ratio}``
    where the geoanim row is the cheapest (by ``key``) with ``vv_max`` at most
    the peer's and ``ratio`` = geoanim ``key`` bytes / peer ``peer_key`` bytes."""
    ga = [r for r in rows if r["tool"] == "geoanim" and r["error"] is None]
    out = []
    for p in rows:
        if (p["tool"] != peer or p["error"] is not None or not p.get(peer_key)
                or p["vv_max"] is None):
            continue
        g = cheapest_within(ga, p["vv_max"], key)
        out.append({"peer": p, "geoanim": g,
                    "ratio": (g[key] / p[peer_key]) if g is not None else None})
    return out


def summarize(models: list) -> dict:
    """Per model, peer and :data:`VARIANTS` entry: peer points, points where
    geoanim is cheaper (``ahead``), median / best / worst byte ratio and the
    peer points geoanim cannot reach; plus totals over all models."""
    per, total = {}, {}
    for m in models:
        for peer in ("gltfpack", "gltf-transform"):
            for var, key, pkey in VARIANTS:
                cmp = compare_tools(m["rows"], peer, key, pkey)
                ratios = [c["ratio"] for c in cmp if c["ratio"] is not None]
                s = {"points": len(cmp), "matched": len(ratios),
                     "ahead": sum(1 for r in ratios if r < 1),
                     "median": float(np.median(ratios)) if ratios else None,
                     "best": min(ratios) if ratios else None, "worst": max(ratios) if ratios else None,
                     "unreached": len(cmp) - len(ratios), "pairs": cmp}
                per[(m["name"], peer, var)] = s
                t = total.setdefault((peer, var), {"points": 0, "ahead": 0, "behind": 0,
                                                   "unreached": 0, "ratios": []})
                t["points"] += len(cmp)
                t["ahead"] += s["ahead"]
                t["behind"] += len(ratios) - s["ahead"]
                t["unreached"] += s["unreached"]
                t["ratios"] += ratios
    for t in total.values():
        t["median"] = float(np.median(t["ratios"])) if t["ratios"] else None
    return {"per": per, "total": total}


# ---------------------------------------------------------------------------
# output
# ---------------------------------------------------------------------------

def _f(v, kind):
    if v is None:
        return "–"
    if kind == "deg":
        return f"{v:.3f}"
    if kind == "rel":
        return f"{v:.2e}"
    if kind == "int":
        return f"{int(v):,}".replace(",", " ")
    return f"{v:.4g}"


def _pct(r):
    return "–" if r is None else f"{100 * r:.0f} %"


def model_table(m) -> str:
    head = ("| tool | setting | anim bytes | geoanim w/o skeleton | anim JSON | q_rot_deg | "
            "max_rot_deg | q_loc_rel | vv_max | vv_max / height |")
    lines = [head, "|---|---|---:|---:|---:|---:|---:|---:|---:|---:|"]
    for r in sorted(m["rows"], key=lambda r: (TOOLS.index(r["tool"]), r["order"])):
        if r["error"]:
            lines.append(f"| {r['tool']} | `{r['setting']}` | failed: {r['error'][:80]} "
                         "| | | | | | | |")
            continue
        lines.append("| " + " | ".join([
            r["tool"], f"`{r['setting']}`", _f(r["bytes"], "int"), _f(r["core_bytes"], "int"),
            _f(r["json_bytes"], "int"), _f(r["q_rot_deg"], "deg"), _f(r["max_rot_deg"], "deg"),
            _f(r["q_loc_rel"], "rel"), _f(r["vv_max"], "g"), _f(r["vv_max_rel"], "rel")]) + " |")
    return "\n".join(lines)


def _verdicts(models, summ, var="container"):
    """(ahead, behind) lists of "model vs peer (median N %)" from the per-model medians."""
    ahead, behind = [], []
    for m in models:
        for peer in ("gltfpack", "gltf-transform"):
            a = summ["per"][(m["name"], peer, var)]
            if not a["points"]:
                continue
            if a["median"] is None:
                behind.append(f"{m['name']} vs {peer} (no geoanim setting reaches its vv_max)")
                continue
            item = (f"{m['name']} vs {peer} (median {_pct(a['median'])}"
                    + (f", {a['unreached']} of {a['points']} unreached" if a["unreached"] else "") + ")")
            (ahead if a["median"] < 1 else behind).append(item)
    return ahead, behind


def _total_line(peer, summ, models):
    t = summ["total"][(peer, "container")]
    tc = summ["total"][(peer, "core")]
    ts = summ["total"][(peer, "bin+JSON")]
    return (f"**vs {peer}** ({t['points']} results on {len(models)} models): geoanim needs fewer "
            f"bytes at equal or lower `vv_max` for {t['ahead']}, more for {t['behind']}, and cannot "
            f"reach the error of {t['unreached']}; median ratio {_pct(t['median'])} (without the "
            f"skeleton section: {tc['ahead']} ahead, {tc['behind']} behind, median "
            f"{_pct(tc['median'])}; against the peer's binary data + animation JSON: {ts['ahead']} "
            f"ahead, {ts['behind']} behind, median {_pct(ts['median'])})")


def summary_text(models, summ) -> list:
    L = ["For every peer result, the cheapest geoanim result whose `vv_max` is at most the peer's "
         "is found, and the ratio geoanim bytes / peer bytes is taken (below 100 %: geoanim needs "
         "fewer bytes for at most the same error).  *unreached*: no geoanim setting has a `vv_max` "
         "that low.  Ratios: the whole container against the peer's animation binary data "
         "(*container*), the container without its skeleton section against the same (*w/o "
         "skeleton*), and the whole container against the peer's binary data plus its animation "
         "JSON (*bin+JSON*).", ""]
    L.append("| model | peer | peer results | geoanim ahead | unreached | median ratio (container) "
             "| best | worst | median (w/o skeleton) | median (bin+JSON) |")
    L.append("|---|---|---:|---:|---:|---:|---:|---:|---:|---:|")
    for m in models:
        for peer in ("gltfpack", "gltf-transform"):
            a = summ["per"][(m["name"], peer, "container")]
            c = summ["per"][(m["name"], peer, "core")]
            sc = summ["per"][(m["name"], peer, "bin+JSON")]
            L.append(f"| {m['name']} | {peer} | {a['points']} | {a['ahead']} | {a['unreached']} | "
                     f"{_pct(a['median'])} | {_pct(a['best'])} | {_pct(a['worst'])} | "
                     f"{_pct(c['median'])} | {_pct(sc['median'])} |")
    L.append("")
    for peer in ("gltfpack", "gltf-transform"):
        L.append("- " + _total_line(peer, summ, models) + ".")
    ahead, behind = _verdicts(models, summ)
    L.append("- **Ahead** (per-model median ratio below 100 %, whole container): "
             + ("; ".join(ahead) if ahead else "nowhere") + ".")
    L.append("- **Behind**: " + ("; ".join(behind) if behind else "nowhere") + ".")
    lo = []
    for m in models:
        best = {}
        for t in TOOLS:
            rs = [r for r in m["rows"] if r["tool"] == t and r["error"] is None and r["vv_max"] is not None]
            if rs:
                r = min(rs, key=lambda r: (r["vv_max"], r["bytes"]))
                best[t] = f"{t} {r['vv_max']:.3g} ({_f(r['bytes'], 'int')} B)"
        lo.append(f"{m['name']}: " + ", ".join(best[t] for t in TOOLS if t in best))
    L.append("- Lowest `vv_max` each tool reaches (bytes): " + "; ".join(lo) + ".")
    over = []
    for m in models:
        d = [r["bytes"] - r["core_bytes"] for r in m["rows"]
             if r["tool"] == "geoanim" and r["error"] is None and r["core_bytes"] is not None]
        if d:
            over.append(f"{m['name']} {int(np.median(d))} B ({m['ref'].joints} joints)")
    failed = sorted({f"{m['name']} {r['tool']} `{r['setting']}`" for m in models for r in m["rows"]
                     if r["error"]})
    if failed:
        L.append(f"- **{len(failed)} result(s) failed** and are left out: " + "; ".join(failed) + ".")
    if over:
        L.append("- Skeleton section of the container (whole − w/o skeleton, median over settings): "
                 + "; ".join(over) + ".")
    return L


def readme_block(models, summ) -> str:
    """The README's rate-distortion paragraph (between the markers)."""
    ahead, behind = _verdicts(models, summ)
    L = ["Rate–distortion against the glTF tools users have today (gltfpack, glTF-Transform), on "
         f"the same {len(models)} files: [docs/rate-distortion.md](docs/rate-distortion.md) "
         "(tables, what is counted, how it is run), plot "
         "[docs/rate-distortion.png](docs/rate-distortion.png); generated by "
         "`python benchmarks/compare_peers.py`.  Ratio = geoanim's bytes (whole container) / the "
         "peer's animation bytes at equal or lower `vv_max`:", ""]
    for peer in ("gltfpack", "gltf-transform"):
        L.append("- " + _total_line(peer, summ, models) + ".")
    L.append("- Ahead: " + ("; ".join(ahead) if ahead else "nowhere") + ".")
    L.append("- Behind: " + ("; ".join(behind) if behind else "nowhere") + ".")
    return "\n".join(L)


README_BEGIN = "<!-- rate-distortion:begin (generated by benchmarks/compare_peers.py) -->"
README_END = "<!-- rate-distortion:end -->"


def update_readme(path, block: str) -> bool:
    """Replace the text between the README markers with ``block``; False when
    the markers are absent (the README is then left alone)."""
    p = pathlib.Path(path)
    if not p.is_file():
        return False
    text = p.read_text(encoding="utf-8")
    i, j = text.find(README_BEGIN), text.find(README_END)
    if i < 0 or j < i:
        return False
    new = text[:i + len(README_BEGIN)] + "\n" + block + "\n" + text[j:]
    if new != text:
        p.write_text(new, encoding="utf-8")
    return True


def write_markdown(path, models, summ, info) -> None:
    L = ["# Rate–distortion: geoanim, gltfpack and glTF-Transform", ""]
    L.append("Generated by `benchmarks/compare_peers.py` (do not edit by hand).  Command:")
    L.append("")
    L.append("```")
    L.append(info["command"])
    L.append("```")
    L.append("")
    L.append(f"Peers installed outside the checkout with `{INSTALL.format(dir=DEFAULT_TOOLS)}`: "
             f"gltfpack {info['versions'].get('gltfpack')} (npm WASM build), "
             f"@gltf-transform/cli {info['versions'].get('gltf-transform')}, node "
             f"{info['versions'].get('node')}.  Machine: {info['cores']} cores.  "
             f"geoanim {info['geoanim']}.")
    L.append("")
    L.append("![bytes against vv_max](rate-distortion.png)")
    L.append("")
    L.append("## What is run")
    L.append("")
    L.append("Each tool gets the same input file (`IN.glb`):")
    L.append("")
    L.append("| tool | settings | commands |")
    L.append("|---|---|---|")
    L.append("| gltfpack | RATE 30, 15, 10 × BITS 12, 8 | `gltfpack -i IN.glb -o OUT.glb -cc -kn -af RATE "
             "-ar BITS`, read back after `gltf-transform copy OUT.glb DEC.glb` |")
    L.append("| glTF-Transform | T 0.0001 (its default), 0.001, 0.01 | `gltf-transform resample IN.glb "
             "R.glb --tolerance T`, `gltf-transform meshopt R.glb OUT.glb`, read back after "
             "`gltf-transform copy OUT.glb DEC.glb` |")
    L.append("| geoanim | STEP 1, 2, 4, 8, 16 × BITS 12, 10, and STEP 1 at BITS 16 | `encoder.encode.encode_clip(clip, step=STEP, "
             "bits=BITS)` (= `geoanim encode IN.glb -o OUT.geoanim --step STEP --bits BITS`), "
             "read back with `decode.decode_bytes(data, fps=clip.fps)` |")
    L.append("| geoanim (bounded, version 3) | E " + ", ".join(GEOANIM_BOUNDS) + " of the height | "
             "`encoder.encode.encode_clip(clip, max_error=E)` (= `geoanim encode IN.glb -o OUT.geoanim "
             "--max-error E`; 0.1 % is the default), read back the same way |")
    L.append("")
    L.append("Every peer command the script ran is printed on its standard output.  "
             "`-kn` keeps named nodes so that joints are matched to the original by node name; "
             "`-cc` is gltfpack's higher meshopt compression (EXT_meshopt_compression) and "
             "glTF-Transform's `meshopt` quantizes rotations to normalized 16-bit integers before "
             "compressing.  `gltf-transform copy` decodes EXT_meshopt_compression and writes the "
             "file without it (quantized accessors stay normalized integers, which "
             "`geoanim.io.gltf.read_gltf` decodes as the glTF spec says).")
    L.append("")
    L.append("## What is counted and measured")
    L.append("")
    L.append("- **anim bytes, glTF**: the bytes of the bufferViews holding animation-sampler accessors "
             "(inputs = key times, outputs = values), as stored in the file: for a meshopt-compressed "
             "view the compressed length from the extension.  Meshes, skins, textures and the JSON are "
             "not counted (*anim JSON* shows the size of the animation's JSON — animations, their "
             "accessors and bufferViews — for information; it is not in *anim bytes*).  A view that "
             "also holds other data counts pro rata (a note says so when it happens).")
    L.append("- **anim bytes, geoanim**: the whole `.geoanim` container.  It holds only the animation "
             "and its skeleton (joint names, hierarchy, rest pose) — no mesh.  *geoanim w/o skeleton* "
             "is the same container without its `SKEL` (skeleton) and `XTRA` (writer hints) sections, "
             "re-compressed as the container would be: the closer match to the glTF count, which "
             "excludes the nodes too.")
    L.append("- **Errors**: every result is read back at the original clip's frame times (the "
             "original's key grid, read by geoanim at its key rate), joints matched by node name, and "
             "compared with `geoanim.metrics.compare_clips` over **every frame** (keys included): "
             "`q_rot_deg` mean local rotation angle over animated joints, `q_loc_rel` mean world joint "
             "position error / skeleton height, `vv_max` largest virtual-vertex displacement (shell 2 % "
             "of the height, file units).  See `docs/evaluate.md` for the definitions.  `vv_max` is a "
             "worst case over all frames and joints: one joint that turns fast between two frames "
             "decides it (`max_rot_deg` shows when that happens).")
    L.append("- BVH clips are converted by geoanim (`geoanim.io.formats.write_clip(clip, \"glb\")`, a "
             "skeleton-only GLB with float32 tracks at the BVH rate), windows of at most "
             f"{info['max_frames']} frames to keep the run short (from frame 1 when frame 0 is a "
             "different pose, e.g. a T-pose: a note says so); the reference is that GLB as geoanim "
             "reads it.")
    L.append("")
    L.append("## Summary")
    L.append("")
    L.extend(summary_text(models, summ))
    L.append("")
    L.append("## Per model")
    for m in models:
        ref = m["ref"]
        L.append("")
        L.append(f"### {m['name']}")
        L.append("")
        L.append(f"`{m['label']}`: {ref.frames} frames at {ref.fps:g} fps, {ref.joints} joints "
                 f"({int(np.count_nonzero(ref.animated_rotation))} with rotation tracks), "
                 f"height {ref.skeleton.height():.4g}.  Original animation data: "
                 f"{_f(m['orig_bytes'], 'int')} bytes.")
        if m["notes"]:
            L.append("")
        for n in m["notes"]:
            L.append(f"- Note: {n}.")
        L.append("")
        L.append(model_table(m))
        extra = sorted({f"{r['tool']} `{r['setting']}`: {n}" for r in m["rows"] for n in r["notes"]})
        if extra:
            L.append("")
            for n in extra:
                L.append(f"- {n}")
    L.append("")
    text = "\n".join(L)
    pathlib.Path(path).write_text(text, encoding="utf-8")


COLORS = {"geoanim": "#1f77b4", "gltfpack": "#d62728", "gltf-transform": "#2ca02c"}


def _frontier(points):
    """Pareto frontier (sorted by vv_max) of (vv_max, bytes) points."""
    pts = sorted(points)
    out, best = [], math.inf
    for vv, b in pts:
        if b < best:
            out.append((vv, b))
            best = b
    return out


def write_plot(path, models) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    n = len(models)
    cols = 3 if n > 4 else max(n, 1)
    rows_ = int(math.ceil(n / cols))
    fig, axes = plt.subplots(rows_, cols, figsize=(4.6 * cols, 3.6 * rows_), squeeze=False)
    for ax in axes.flat[n:]:
        ax.axis("off")
    for m, ax in zip(models, axes.flat):
        series = [("gltfpack", "bytes", "-", "o"), ("gltf-transform", "bytes", "-", "s"),
                  ("geoanim", "bytes", "-", "^"), ("geoanim", "core_bytes", "--", "v")]
        for tool, key, ls, mk in series:
            pts = [(r["vv_max"], r[key]) for r in m["rows"]
                   if r["tool"] == tool and r["error"] is None and r.get(key) and r["vv_max"] is not None]
            if not pts:
                continue
            pts = [(max(v, 1e-12), b) for v, b in pts]
            label = tool if key == "bytes" else "geoanim w/o skeleton"
            ax.scatter([p[0] for p in pts], [p[1] for p in pts], s=14, marker=mk,
                       color=COLORS[tool], alpha=0.55 if key == "bytes" else 0.35)
            fr = _frontier(pts)
            ax.plot([p[0] for p in fr], [p[1] for p in fr], ls=ls, color=COLORS[tool], lw=1.3,
                    label=label)
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_title(m["name"], fontsize=9)
        ax.set_xlabel("vv_max (file units, log)", fontsize=8)
        ax.set_ylabel("animation bytes (log)", fontsize=8)
        ax.tick_params(labelsize=7)
        ax.grid(True, which="both", lw=0.3, alpha=0.5)
    axes.flat[0].legend(fontsize=7)
    fig.suptitle("animation bytes against vv_max (lines: each tool's Pareto frontier)", fontsize=10)
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=80, metadata={"Software": None})
    plt.close(fig)
    pathlib.Path(path).write_bytes(buf.getvalue())


# ---------------------------------------------------------------------------
# main
# ---------------------------------------------------------------------------

def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--tools", default=os.environ.get("GEOANIM_PEERS", DEFAULT_TOOLS),
                    help="folder of `npm install --prefix DIR gltfpack @gltf-transform/cli` "
                         "(default $GEOANIM_PEERS or %(default)s)")
    ap.add_argument("--corpus", default=None, help="corpus folder (default $GEOANIM_CORPUS or "
                                                   "../shared/corpus beside the checkout)")
    ap.add_argument("--bvh", default=",".join(DEFAULT_BVH),
                    help="comma-separated BVH clips, relative to the corpus")
    ap.add_argument("--max-frames", type=int, default=600, help="window of frames per clip")
    ap.add_argument("--out-md", default=None,
                    help="default docs/rate-distortion.md (--quick: ./rate-distortion-quick.md)")
    ap.add_argument("--out-png", default=None,
                    help="default docs/rate-distortion.png (--quick: ./rate-distortion-quick.png)")
    ap.add_argument("--readme", default=str(ROOT / "README.md"),
                    help="README whose rate-distortion block (between markers) is regenerated; "
                         "'' to leave it alone")
    ap.add_argument("--keep", default=None, help="keep the intermediate files in this folder")
    ap.add_argument("--quick", action="store_true",
                    help=f"CesiumMan and walk60 ({QUICK_WINDOW} frames) only, for a smoke test")
    a = ap.parse_args(argv)
    t_start = time.perf_counter()
    if a.out_md is None:
        a.out_md = "rate-distortion-quick.md" if a.quick else str(ROOT / "docs" / "rate-distortion.md")
    if a.out_png is None:
        a.out_png = "rate-distortion-quick.png" if a.quick else str(ROOT / "docs" / "rate-distortion.png")
    try:
        tools = find_tools(a.tools)
    except GeoanimError as e:
        print(f"compare_peers: {e.message if hasattr(e, 'message') else e}", file=sys.stderr)
        return 2
    versions = tool_versions(tools)
    corpus = corpus_root(a.corpus)
    if not corpus.is_dir():
        print(f"compare_peers: corpus not found at {corpus} (set GEOANIM_CORPUS or --corpus)",
              file=sys.stderr)
        return 2
    max_frames = QUICK_WINDOW if a.quick else a.max_frames
    bvh = QUICK_BVH if a.quick else tuple(x.strip() for x in a.bvh.split(",") if x.strip())
    gl = skinned_models(corpus)
    if a.quick:
        gl = [g for g in gl if g[0] in QUICK_MODELS]
    work = pathlib.Path(a.keep).resolve() if a.keep else pathlib.Path(tempfile.mkdtemp(prefix="geoanim-rd-"))
    work.mkdir(parents=True, exist_ok=True)
    run = Runner(work)
    specs = [("gltf", name, p, p.relative_to(corpus).as_posix()) for name, p in gl]
    for rel in bvh:
        p = corpus / rel
        if not p.is_file():
            print(f"compare_peers: {rel}: not in the corpus, skipped", file=sys.stderr)
            continue
        specs.append(("bvh", pathlib.Path(rel).stem, p, rel))
    models = []
    try:
        for kind, name, src, label in specs:
            t0 = time.perf_counter()
            print(f"{label}", flush=True)
            try:
                m = prepare(kind, name, src, work, max_frames if kind == "bvh" or a.quick else 0)
            except GeoanimError as e:
                print(f"  skipped: {e}", file=sys.stderr)
                continue
            m["label"] = label
            m["ref_dir"] = work / name
            idoc = gltf_json(pathlib.Path(m["input"]).read_bytes())
            m["orig_bytes"] = animation_bytes(idoc)["bytes"]
            skins = idoc.get("skins") or []
            si = m["ref"].extra.get("gltf_skin")
            m["skin_joints"] = list(skins[si].get("joints") or []) if isinstance(si, int) else []
            m["unnamed"] = {i for i, n in enumerate(idoc.get("nodes") or [])
                            if not (isinstance(n.get("name"), str) and n["name"].strip())}
            nc = near_constant_tracks(m["ref"])
            if nc:
                m["notes"].append(f"{nc} translation/scale track(s) vary by less than 1e-5 of the "
                                  "skeleton height (scale: 1e-5) but are not exactly constant "
                                  "(float noise); geoanim stores them keyed, gltfpack drops or "
                                  "collapses them")
            if m["unnamed"] & set(m["ref"].skeleton.gltf_nodes or ()):
                m["notes"].append("some joints have no node name: they are matched to the results' "
                                  "joints by their position in the skin's joint list")
            rows = run_gltfpack(m, run, tools) + run_transform(m, run, tools)
            rows += run_geoanim(m)
            m["rows"] = rows
            for r in rows:
                if r["error"]:
                    print(f"  {r['tool']} {r['setting']}: {r['error']}", file=sys.stderr)
            models.append(m)
            print(f"  {len(rows)} results in {time.perf_counter() - t0:.1f} s", flush=True)
    finally:
        if not a.keep:
            shutil.rmtree(work, ignore_errors=True)
    if not models:
        print("compare_peers: no model could be run", file=sys.stderr)
        return 2
    summ = summarize(models)
    given, shown_args, skip = list(argv if argv is not None else sys.argv[1:]), [], False
    for x in given:                     # --keep DIR is a local detail: not shown
        if skip:
            skip = False
        elif x == "--keep":
            skip = True
        elif not x.startswith("--keep="):
            shown_args.append(x)
    shown = ["python", "benchmarks/compare_peers.py"] + shown_args
    from geoanim import __version__
    info = {"command": shlex.join(shown), "versions": versions, "cores": os.cpu_count(),
            "max_frames": max_frames, "geoanim": __version__}
    write_markdown(a.out_md, models, summ, info)
    write_plot(a.out_png, models)
    if a.readme and not a.quick:
        if update_readme(a.readme, readme_block(models, summ)):
            print(f"updated the rate-distortion block of {a.readme}")
            import readme_summary           # the README's summary lines read the new tables
            readme_summary.main(["--readme", a.readme])
        else:
            print(f"{a.readme}: no rate-distortion markers, left alone")
    print(f"wrote {a.out_md} and {a.out_png} ({run.count} peer commands, "
          f"{time.perf_counter() - t_start:.0f} s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
