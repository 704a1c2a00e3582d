"""Whole glTF models: every skeletal animation replaced by its compact form, the rest of the model
(meshes, skins, materials, textures, morph-weight and other channels) kept, and the binary data
rebuilt so that nothing unreferenced is left (``docs/gltf.md``, "Whole models").

- :func:`compact_views`: copy into a new buffer only the bytes that accessors and images
  reference (a bufferView shared by kept and dropped accessors keeps only the kept spans);
- :func:`prune_accessors`: drop accessors nothing references and renumber the references;
- :func:`encode_model`: ``geoanim encode MODEL.glb -o SMALL.glb``.
"""

from __future__ import annotations

import base64
import json
import os
import struct

import numpy as np

from .. import __version__
from ..errors import FormatError, GeoanimError, warn
from .gltf import (SAFE_EXTENSION_PREFIXES, GltfDoc, as_list, flush_warnings, is_int, load_uri,
                   parse_container, read_gltf)
from . import gltf_meshopt as mo
from .gltf_compact import FLOAT, fit_clip, time_exponent

__all__ = ["accessor_refs", "view_refs", "compact_views", "prune_accessors", "doc_extensions",
           "encode_model", "finish", "skeletal_animations"]

_CSIZE = {5120: 1, 5121: 1, 5122: 2, 5123: 2, 5125: 4, 5126: 4}
_NCOMP = {"SCALAR": 1, "VEC2": 2, "VEC3": 3, "VEC4": 4, "MAT2": 4, "MAT3": 9, "MAT4": 16}


def _dicts(v) -> list:
    return [x for x in v if isinstance(x, dict)] if isinstance(v, list) else []


def accessor_refs(doc: dict, skip_anim: int | None = None):
    """(container, key) pairs holding accessor indices: meshes (attributes, indices, morph
    targets), skins, animation samplers (but those of animation ``skip_anim``),
    EXT_mesh_gpu_instancing."""
    for mesh in _dicts(doc.get("meshes")):
        for prim in _dicts(mesh.get("primitives")):
            if isinstance(prim.get("attributes"), dict):
                for k in list(prim["attributes"]):
                    yield prim["attributes"], k
            if "indices" in prim:
                yield prim, "indices"
            for tg in _dicts(prim.get("targets")):
                for k in list(tg):
                    yield tg, k
    for skin in _dicts(doc.get("skins")):
        if "inverseBindMatrices" in skin:
            yield skin, "inverseBindMatrices"
    anims = doc.get("animations")
    for a, anim in enumerate(anims if isinstance(anims, list) else []):
        if a == skip_anim or not isinstance(anim, dict):
            continue
        for smp in _dicts(anim.get("samplers")):
            for k in ("input", "output"):
                if k in smp:
                    yield smp, k
    for node in _dicts(doc.get("nodes")):
        ext = node.get("extensions")
        inst = ext.get("EXT_mesh_gpu_instancing") if isinstance(ext, dict) else None
        if isinstance(inst, dict) and isinstance(inst.get("attributes"), dict):
            for k in list(inst["attributes"]):
                yield inst["attributes"], k


def view_refs(doc: dict):
    """(container, key) pairs holding bufferView indices (accessors, sparse parts, images)."""
    for acc in _dicts(doc.get("accessors")):
        if "bufferView" in acc:
            yield acc, "bufferView"
        sp = acc.get("sparse")
        if isinstance(sp, dict):
            for part in ("indices", "values"):
                if isinstance(sp.get(part), dict) and "bufferView" in sp[part]:
                    yield sp[part], "bufferView"
    for img in _dicts(doc.get("images")):
        if "bufferView" in img:
            yield img, "bufferView"


def doc_extensions(doc: dict) -> set:
    """Every extension name the document declares or uses (outside accessors and views)."""
    found = set(x for x in doc.get("extensionsUsed", []) if isinstance(x, str))

    def walk(v):
        if isinstance(v, dict):
            ext = v.get("extensions")
            if isinstance(ext, dict):
                found.update(k for k in ext if isinstance(k, str))
            for x in v.values():
                walk(x)
        elif isinstance(v, list):
            for x in v:
                walk(x)
    walk({k: v for k, v in doc.items() if k not in ("accessors", "bufferViews")})
    return found


def prune_accessors(doc: dict) -> None:
    """Drop the accessors that nothing references; renumber the references."""
    accessors = doc.get("accessors") or []
    refs = list(accessor_refs(doc))
    used = {c[k] for c, k in refs if is_int(c[k]) and 0 <= c[k] < len(accessors)}
    remap, kept = {}, []
    for i, acc in enumerate(accessors):
        if i in used:
            remap[i] = len(kept)
            kept.append(acc)
    for c, k in refs:
        if is_int(c[k]) and c[k] in remap:
            c[k] = remap[c[k]]
    if kept:
        doc["accessors"] = kept
    else:
        doc.pop("accessors", None)


class Blob:
    """The binary buffer under construction."""

    def __init__(self):
        self.parts, self.size, self.views = [], 0, []

    def add_view(self, raw: bytes, **fields) -> int:
        pad = -self.size % 4
        if pad:
            self.parts.append(b"\x00" * pad)
            self.size += pad
        bv = {"buffer": 0, "byteLength": len(raw)}
        if self.size:
            bv["byteOffset"] = self.size
        bv.update({k: v for k, v in fields.items() if v is not None})
        self.parts.append(bytes(raw))
        self.size += len(raw)
        self.views.append(bv)
        return len(self.views) - 1

    def add_raw(self, raw: bytes) -> int:
        """Append ``raw`` (4-byte aligned) without a bufferView; returns its offset."""
        pad = -self.size % 4
        if pad:
            self.parts.append(b"\x00" * pad)
            self.size += pad
        off = self.size
        self.parts.append(bytes(raw))
        self.size += len(raw)
        return off

    def data(self) -> bytes:
        raw = b"".join(self.parts)
        return raw + b"\x00" * (-len(raw) % 4)


def _span(acc: dict) -> int:
    return _CSIZE.get(acc.get("componentType"), 4) * _NCOMP.get(acc.get("type"), 1) * int(acc.get("count", 0))


def compact_views(doc: dict, src: GltfDoc, blob: Blob, new_data: dict | None = None,
                  keep_all: bool = False) -> None:
    """Copy the referenced bytes of ``src``'s bufferViews into ``blob``; rewrite the views.

    A view is copied whole when it has a ``byteStride``, holds sparse parts or an image, or
    ``keep_all`` (unknown extensions may point at it); otherwise only the byte spans of the
    accessors that use it (overlapping spans merged, each placed at its old offset modulo 4 so
    that component alignment holds).  A view nothing references is dropped.  ``new_data`` maps
    accessor index -> bytes of accessors that have no view yet (each gets its own view)."""
    new_data = new_data or {}
    views = doc.get("bufferViews") or []
    accessors = doc.get("accessors") or []
    users, whole = {}, set(range(len(views))) if keep_all else set()
    for i, acc in enumerate(accessors):
        if not isinstance(acc, dict) or i in new_data:
            continue
        v = acc.get("bufferView")
        if is_int(v) and 0 <= v < len(views):
            if isinstance(views[v], dict) and views[v].get("byteStride") is not None:
                whole.add(v)
            users.setdefault(v, []).append(acc)
        sp = acc.get("sparse")
        if isinstance(sp, dict):
            for part in ("indices", "values"):
                pv = sp.get(part, {}).get("bufferView") if isinstance(sp.get(part), dict) else None
                if is_int(pv):
                    whole.add(pv)
    for img in _dicts(doc.get("images")):
        if is_int(img.get("bufferView")):
            whole.add(img["bufferView"])
    used = sorted((set(users) | whole) & set(range(len(views))))
    vmap = {}
    for v in used:
        raw, _ = src.view_bytes(v)
        old = views[v]
        fields = {k: old[k] for k in old if k not in ("buffer", "byteOffset", "byteLength")}
        ext = fields.get("extensions")
        if isinstance(ext, dict) and mo.EXT in ext:       # copied decompressed
            ext = {k: x for k, x in ext.items() if k != mo.EXT}
            fields.pop("extensions")
            if ext:
                fields["extensions"] = ext
        if v in whole:
            vmap[v] = blob.add_view(raw, **fields)
            continue
        spans = sorted({(int(a.get("byteOffset", 0)), int(a.get("byteOffset", 0)) + _span(a))
                        for a in users[v]})
        merged = []
        for s, e in spans:
            if merged and s <= merged[-1][1]:
                merged[-1][1] = max(merged[-1][1], e)
            else:
                merged.append([s, e])
        out, where = bytearray(), []
        for s, e in merged:
            out += b"\x00" * ((s - len(out)) % 4)
            where.append((s, e, len(out)))
            out += raw[s:e]
        for a in users[v]:
            off = int(a.get("byteOffset", 0))
            for s, e, pos in where:
                if s <= off < e or (s == off == e):
                    n = pos + off - s
                    break
            else:
                n = 0
            if n:
                a["byteOffset"] = n
            else:
                a.pop("byteOffset", None)
        vmap[v] = blob.add_view(bytes(out), **fields)
    for c, k in list(view_refs(doc)):
        if is_int(c[k]) and c[k] in vmap:
            c[k] = vmap[c[k]]
    grouped = {}
    for i in sorted(new_data):
        raw, group = new_data[i]
        if group is None:
            accessors[i]["bufferView"] = blob.add_view(raw)
        else:
            grouped.setdefault((group["filter"], group["stride"]), []).append((i, raw, group["enc"]))
    for (filt, stride), items in sorted(grouped.items()):
        _meshopt_view(doc, blob, accessors, filt, stride, items)
    doc["bufferViews"] = blob.views
    if not blob.views:
        del doc["bufferViews"]


MESHOPT_FALLBACK = "__geoanim_meshopt_fallback"


def _meshopt_view(doc, blob: Blob, accessors, filt: str, stride: int, items) -> None:
    """One bufferView for accessors ``items`` (``(index, bytes a runtime reads, filter input)``),
    compressed with EXT_meshopt_compression (``ATTRIBUTES``, ``filt``) into buffer 0 when that is
    smaller, the view itself in the fallback buffer (no data: the extension is required)."""
    raw = b"".join(r for _, r, _ in items)
    enc = b"".join(e for _, _, e in items)
    packed = mo.encode_attributes(enc, stride)
    if len(packed) >= len(raw):                # not worth it: plain, one view for the group
        v = blob.add_view(raw)
        off = 0
        for i, r, _ in items:
            accessors[i]["bufferView"] = v
            if off:
                accessors[i]["byteOffset"] = off
            off += len(r)
        return
    fb = doc.setdefault(MESHOPT_FALLBACK, [0])
    start = fb[0] + (-fb[0] % 4)
    fb[0] = start + len(raw)
    ext = {"buffer": 0, "byteLength": len(packed), "byteStride": stride, "count": len(raw) // stride,
           "mode": "ATTRIBUTES"}
    if filt != "NONE":
        ext["filter"] = filt
    off = blob.add_raw(packed)
    if off:
        ext["byteOffset"] = off
    view = {"buffer": 1, "byteLength": len(raw), "extensions": {mo.EXT: ext}}
    if start:
        view["byteOffset"] = start
    blob.views.append(view)
    off = 0
    for i, r, _ in items:
        accessors[i]["bufferView"] = len(blob.views) - 1
        if off:
            accessors[i]["byteOffset"] = off
        off += len(r)


def image_mime(raw: bytes):
    """The MIME type of an image file by its first bytes (PNG, JPEG, WebP, KTX2), or None."""
    if raw.startswith(b"\x89PNG"):
        return "image/png"
    if raw.startswith(b"\xff\xd8"):
        return "image/jpeg"
    if raw[:4] == b"RIFF" and raw[8:12] == b"WEBP":
        return "image/webp"
    if raw.startswith(b"\xabKTX 20"):
        return "image/ktx2"
    return None


def embed_images(doc: dict, blob: Blob, base_dir, warnings: list) -> None:
    """External images go into the buffer so that the output is one file."""
    for i, img in enumerate(doc.get("images", []) or []):
        if not isinstance(img, dict) or not isinstance(img.get("uri"), str):
            continue
        uri = img["uri"]
        if uri.startswith("data:"):
            continue
        try:
            raw = load_uri(uri, base_dir, f"image {i}")
        except GeoanimError as e:
            warnings.append(f"image {i} kept as a reference to {uri!r}: {e.message}")
            continue
        mime = img.get("mimeType") or image_mime(raw)
        if mime is None:
            warnings.append(f"image {i} kept as a reference to {uri!r} (unknown image type)")
            continue
        img["bufferView"] = blob.add_view(raw)
        img["mimeType"] = mime
        del img["uri"]
    doc["bufferViews"] = blob.views
    if not blob.views:
        doc.pop("bufferViews", None)


def finish(doc: dict, blob: bytes, binary: bool) -> bytes:
    """Serialise ``doc`` with ``blob`` as its single buffer (GLB, or .gltf with a data: URI)."""
    fallback = doc.pop(MESHOPT_FALLBACK, None)
    if blob or fallback:
        buf = {"byteLength": len(blob)}
        if not binary:
            buf["uri"] = "data:application/octet-stream;base64," + base64.b64encode(blob).decode("ascii")
        doc["buffers"] = [buf]
        if fallback:                       # meshopt: the uncompressed views' placeholder, no data
            doc["buffers"].append({"byteLength": fallback[0], "extensions": {mo.EXT: {"fallback": True}}})
    else:
        doc.pop("buffers", None)
    for key in ("extensionsUsed", "extensionsRequired"):      # declared exactly when used
        names = [x for x in doc.get(key, []) if x != mo.EXT] + ([mo.EXT] if fallback else [])
        if names:
            doc[key] = names
        else:
            doc.pop(key, None)
    asset = dict(doc.get("asset", {}))
    asset["generator"] = f"geoanim {__version__}"
    doc["asset"] = asset
    try:
        if binary:
            text = json.dumps(doc, sort_keys=True, separators=(",", ":"), ensure_ascii=False,
                              allow_nan=False)
        else:
            text = json.dumps(doc, sort_keys=True, indent=1, ensure_ascii=False, allow_nan=False) + "\n"
    except ValueError:
        raise GeoanimError("cannot write glTF: the clip contains NaN or infinite values") from None
    js = text.encode("utf-8")
    if not binary:
        return js
    js += b" " * (-len(js) % 4)
    chunks = struct.pack("<I4s", len(js), b"JSON") + js
    if blob:
        chunks += struct.pack("<I4s", len(blob), b"BIN\x00") + blob
    return struct.pack("<4sII", b"glTF", 2, 12 + len(chunks)) + chunks


def skeletal_animations(data: bytes, path: str, animations=None, fps=None, base_dir=None):
    """``[(index, Clip)]`` of the animations that move a skeleton (every one, or those named /
    indexed in ``animations``); animations without skeletal channels are left out with a
    warning when every one was asked for."""
    warnings: list = []
    doc, _ = parse_container(data, warnings)
    anims = doc.get("animations") if isinstance(doc.get("animations"), list) else []
    if not anims:
        raise GeoanimError("the file has no animations")
    out = []
    if animations:
        seen = set()
        for sel in animations:
            clip = read_gltf(data, path, animation=sel, fps=fps, base_dir=base_dir)
            i = int(clip.extra.get("gltf_animation_index", 0))
            if i in seen:
                raise GeoanimError(f"animation {sel!r} is selected twice")
            seen.add(i)
            out.append((i, clip))
        return sorted(out, key=lambda x: x[0])
    for i in range(len(anims)):
        try:
            clip = read_gltf(data, path, animation=i, fps=fps, base_dir=base_dir)
        except GeoanimError as e:
            if "no channels" in e.message or "no skeleton" in e.message or "nothing" in e.message:
                warn(f"animation {i} kept as it is: {e.message}", path)
                continue
            raise
        out.append((i, clip))
    if not out:
        raise GeoanimError("no animation of the file moves a skeleton")
    return out


def animation_data_bytes(doc: dict, anim: dict) -> int:
    """Bytes of the accessors (inputs and outputs, each counted once) of ``anim``'s samplers."""
    accessors = doc.get("accessors") or []
    seen = set()
    for smp in _dicts(anim.get("samplers")):
        for k in ("input", "output"):
            if is_int(smp.get(k)) and 0 <= smp[k] < len(accessors):
                seen.add(smp[k])
    return sum(_span(accessors[a]) for a in seen if isinstance(accessors[a], dict))


def _quant_fields(ctype: int) -> dict:
    return {} if ctype == FLOAT else {"normalized": True}


def _add_accessor(doc, new_data, raw: bytes, ctype: int, count: int, atype: str, group=None,
                  **extra) -> int:
    acc = {"componentType": ctype, "count": int(count), "type": atype}
    acc.update(extra)
    doc.setdefault("accessors", []).append(acc)
    i = len(doc["accessors"]) - 1
    new_data[i] = (raw, group)
    return i


def _new_bytes(item) -> int:
    """Bytes an accessor of ``new_data`` adds: stored, or its estimated meshopt share."""
    raw, group = item
    return len(raw) if group is None else mo.group_bytes(group["enc"], group["stride"])


def _frame_times(clip, offset: float) -> np.ndarray:
    """float32 time of every frame: the source's own key times when the frames are the source's
    keys (so kept keys are bit-identical), else ``offset + f / fps``."""
    t = (np.arange(clip.frames, dtype=np.float64) / clip.fps + offset).astype("<f4")
    ex = clip.extra if isinstance(clip.extra, dict) else {}
    src = set()
    for ch in ex.get("gltf_channels") or []:
        if isinstance(ch, dict):
            src.update(float(x) for x in np.asarray(ch.get("times", ()), dtype=np.float64).ravel())
    src = np.array(sorted(src), dtype=np.float64)
    if len(src) == clip.frames and np.all(np.abs(src - t) <= 1e-3 / clip.fps):
        return src.astype("<f4")
    return t


def clip_times(clip) -> np.ndarray:
    """float32 time of every frame of ``clip`` as written (:func:`_frame_times` from the source's
    first key time)."""
    offset = clip.extra.get("gltf_time_offset", 0.0) if isinstance(clip.extra, dict) else 0.0
    try:
        offset = float(offset)
    except (TypeError, ValueError):
        offset = 0.0
    if not np.isfinite(offset):
        offset = 0.0
    return _frame_times(clip, offset)


def _compact_animation(doc, new_data, clip, chans, old: dict, inputs=None) -> dict:
    """The animation dict of ``chans`` (new accessors appended to ``doc``), with the channels of
    ``old`` that the clip does not cover kept as they are.  ``inputs``: time accessors already
    written (by their bytes), shared."""
    nodes = clip.skeleton.gltf_nodes
    table = clip_times(clip)
    inputs = {} if inputs is None else inputs
    samplers, channels, covered = [], [], set()
    meshopt = any(ch.filt for ch in chans)
    texp = time_exponent(table) if meshopt and clip.frames > 1 else None
    for ch in chans:
        if texp is not None:           # meshopt: times quantized (EXPONENTIAL), as fit_clip played them
            enc = mo.exp_encode(table[ch.keys].astype(np.float64), texp)
            t = mo.exp_decode(enc)
            grp = {"filter": "EXPONENTIAL", "stride": 4, "enc": enc.tobytes()}
        else:
            t = table[ch.keys] if ch.kt is None else np.asarray(ch.kt, dtype="<f4")
            grp = {"filter": "NONE", "stride": 4, "enc": t.tobytes()} if meshopt else None
        key = t.tobytes()
        if key not in inputs:
            inputs[key] = _add_accessor(doc, new_data, key, FLOAT, len(t), "SCALAR", group=grp,
                                        min=[float(t.min())], max=[float(t.max())])
        n = int(nodes[ch.joint])
        atype = "VEC4" if ch.path == "rotation" else "VEC3"
        grp = None if not ch.filt else {"filter": ch.filt, "stride": ch.enc.itemsize * ch.enc.shape[1],
                                        "enc": ch.enc.tobytes()}
        out = _add_accessor(doc, new_data, ch.values.tobytes(), ch.ctype, len(ch.values), atype,
                            group=grp, **_quant_fields(ch.ctype))
        samplers.append({"input": inputs[key], "output": out, "interpolation": ch.interp})
        channels.append({"sampler": len(samplers) - 1, "target": {"node": n, "path": ch.path}})
        covered.add((n, ch.path))
    # every channel the clip was read from is replaced (a track at rest is simply not written)
    for flags, path in ((clip.animated_rotation, "rotation"), (clip.animated_translation, "translation"),
                        (clip.animated_scale, "scale")):
        covered |= {(int(nodes[j]), path) for j in np.nonzero(flags)[0]}
    old_samplers = old.get("samplers") if isinstance(old.get("samplers"), list) else []
    moved = {}
    for och in _dicts(old.get("channels")):
        tg = och.get("target") if isinstance(och.get("target"), dict) else {}
        si = och.get("sampler")
        if (tg.get("node"), tg.get("path")) in covered and tg.get("path") in ("translation", "rotation", "scale"):
            continue
        if (tg.get("node"), tg.get("path")) in covered:
            continue
        if not (is_int(si) and 0 <= si < len(old_samplers) and isinstance(old_samplers[si], dict)):
            continue
        if si not in moved:
            samplers.append(old_samplers[si])
            moved[si] = len(samplers) - 1
        channels.append(dict(och, sampler=moved[si]))
    anim = {k: v for k, v in old.items() if k not in ("channels", "samplers")}
    anim["channels"], anim["samplers"] = channels, samplers
    return anim


def encode_model(data: bytes, path: str, *, binary: bool = True, animations=None, fps=None,
                 max_error=None, metric: str = "vv", shell=None, progress=None, meshopt: bool = False,
                 cubic: bool = False):
    """``(bytes, report)``: the model of ``data`` with every skeletal animation (or those in
    ``animations``) replaced by its compact samplers within ``max_error``; see
    :func:`_encode_model`.  ``meshopt``: the animation data compressed with
    EXT_meshopt_compression (then a required extension: runtimes without a meshopt decoder, such
    as Blender 3.4's importer, refuse the file), unless the plain output is the smaller file
    (tiny animations: each compressed stream has a 33-byte header and tail)."""
    kw = dict(binary=binary, animations=animations, fps=fps, max_error=max_error, metric=metric,
              shell=shell, progress=progress, cubic=cubic)
    out, report = _encode_model(data, path, meshopt=meshopt, **kw)
    if meshopt:
        plain, rep = _encode_model(data, path, meshopt=False, **dict(kw, progress=None))
        report["meshopt"] = len(plain) > len(out)
        if len(plain) <= len(out):
            return plain, dict(rep, meshopt=False)
    return out, report


def _encode_model(data: bytes, path: str, *, binary: bool = True, animations=None, fps=None,
                  max_error=None, metric: str = "vv", shell=None, progress=None, meshopt: bool = False,
                  cubic: bool = False):
    """``(bytes, report)``: the model of ``data`` with every skeletal animation (or those in
    ``animations``) replaced by its compact samplers within ``max_error``.

    ``max_error`` / ``shell``: file units or ``"P%"`` of the skeleton height (``rot``: degrees);
    default 0.1 % of the height (:data:`geoanim.io.gltf_compact.DEFAULT_BOUND_REL`).
    ``meshopt``: meshopt channels (:func:`geoanim.io.gltf_compact.fit_clip` ``codec``) in
    EXT_meshopt_compression views.  ``cubic``: CUBICSPLINE samplers where they take fewer bytes
    (``fit_clip(..., cubic=True)``; played with their tangents by three.js and the
    specification, but Blender 3.4's importer drops CUBICSPLINE tangents, so it is not the
    default).
    """
    from ..encoder.keyselect import parse_max_error, parse_shell
    base_dir = os.path.dirname(os.path.abspath(path)) if path != "-" else os.getcwd()
    clips = skeletal_animations(data, path, animations, fps, base_dir)
    warnings: list = []
    try:
        j, bin_chunk = parse_container(data, warnings)
        doc = json.loads(json.dumps(j))
        src = GltfDoc(doc, bin_chunk, base_dir, warnings)
        for key in ("accessors", "bufferViews", "animations", "nodes"):
            as_list(doc, key, "glTF")
        exts = doc_extensions(doc)
        safe = all(e.startswith(SAFE_EXTENSION_PREFIXES) for e in exts)
        new_data: dict = {}
        shared_inputs: dict = {}           # time accessors by their bytes, over every animation
        anims = doc["animations"]
        report = {"animations": []}
        for i, clip in clips:
            h = float(clip.skeleton.height()) or 1.0
            bound = None if max_error is None else parse_max_error(max_error, metric, h)
            sh = parse_shell(shell, h)
            # channels at rest may be left out unless another animation moves that node and path
            others = {(c.get("target", {}).get("node"), c.get("target", {}).get("path"))
                      for k, a in enumerate(anims) if k != i and isinstance(a, dict)
                      for c in _dicts(a.get("channels"))}
            nodes = clip.skeleton.gltf_nodes or ()
            keep = {(j, p) for j, n in enumerate(nodes) for p in ("translation", "rotation", "scale")
                    if (n, p) in others}
            chans, rep = fit_clip(clip, bound, metric, sh, keep=keep, codec="meshopt" if meshopt else None,
                                  times=clip_times(clip), cubic=cubic and not meshopt)
            old = anims[i] if isinstance(anims[i], dict) else {}
            n_acc = len(doc.get("accessors") or [])
            saved_inputs = dict(shared_inputs)
            new_anim = _compact_animation(doc, new_data, clip, chans, old, shared_inputs)
            added = sum(_new_bytes(new_data[k]) for k in range(n_acc, len(doc.get("accessors") or [])))
            before = animation_data_bytes(doc, old)
            if added >= before:                    # the source's samplers are smaller: kept exact
                for k in range(n_acc, len(doc["accessors"])):
                    new_data.pop(k, None)
                del doc["accessors"][n_acc:]
                shared_inputs.clear()
                shared_inputs.update(saved_inputs)
                rep.update(achieved=0.0, keys=None, kept=True)
            else:
                anims[i] = new_anim
                rep["kept"] = False
            rep.update(index=i, name=clip.name, frames=clip.frames, fps=float(clip.fps),
                       joints=clip.joints, source_animation_bytes=before,
                       animation_bytes=before if rep["kept"] else added)
            report["animations"].append(rep)
            if progress is not None:
                progress(len(report["animations"]), len(clips))
        # new accessors are at the end: prune renumbers them; keep their raw bytes keyed anew
        marker = "__geoanim_new"
        for i, (raw, _) in new_data.items():
            doc["accessors"][i][marker] = len(doc["accessors"]) + i
        tagged = {id(doc["accessors"][i]): new_data[i] for i in new_data}
        if safe:
            prune_accessors(doc)
        new2 = {}
        for k, acc in enumerate(doc.get("accessors") or []):
            if id(acc) in tagged:
                new2[k] = tagged[id(acc)]
                del acc[marker]
        blob = Blob()
        compact_views(doc, src, blob, new2, keep_all=not safe)
        embed_images(doc, blob, base_dir, warnings)
        out = finish(doc, blob.data(), binary)
    except GeoanimError as e:
        raise e.with_path(path)
    except (RecursionError, MemoryError) as e:
        raise FormatError(f"model too large or deeply nested ({type(e).__name__})", path) from None
    finally:
        flush_warnings(warnings, path)
    report["source_bytes"] = len(data)
    report["bytes"] = len(out)
    return out, report


def encode_model_job(job: dict, data: bytes, shown: str) -> dict:
    """The ``geoanim encode`` job of a ``.glb`` / ``.gltf`` output (``job["kind"]``)."""
    head = data[:4096].lstrip(b"\xef\xbb\xbf \t\r\n")
    if not (data.startswith(b"glTF") or head.startswith(b"{")):
        raise GeoanimError(f"a .{job['kind']} output is written from a glTF, GLB or BVH input "
                           "(decode a .geoanim file with geoanim decode)", shown)
    opts = job["options"]
    blob, report = encode_model(data, job["input"], binary=(job["kind"] == "glb"),
                                animations=job["animation"] or None, fps=job["fps"],
                                max_error=opts.get("max_error"), metric=opts.get("error_metric", "vv"),
                                shell=opts.get("shell"), meshopt=bool(job.get("meshopt")),
                                cubic=bool(job.get("cubic")))
    src_anim = sum(a["source_animation_bytes"] for a in report["animations"])
    return {"data": blob, "report": report, "source_bytes": len(data), "source_animation_bytes": src_anim}


def model_summary(src: str, out: str, res: dict) -> str:
    """The one-line summary of a whole-model encode, with ``%.1f`` for the seconds (``%`` of the
    names escaped)."""
    esc = lambda t: str(t).replace("%", "%%")        # noqa: E731
    parts = []
    for a in res["report"]["animations"]:
        label = esc(a["name"] or a["index"])
        if a.get("kept"):
            parts.append(f"{label}: kept ({a['source_animation_bytes']} B, the source's is smaller)")
        else:
            parts.append(f"{label}: {a['frames']} frames -> {a['keys']} keys, "
                         f"{a['source_animation_bytes']} -> {a['animation_bytes']} B, "
                         f"max {a['metric']} {a['achieved']:.3g} <= {a['bound']:.3g}")
    return (f"{esc(src)} -> {esc(out)}: {len(parts)} animation(s) ({'; '.join(parts)}), "
            f"{res['source_bytes']} -> {len(res['data'])} B, %.1f s")
