"""glTF 2.0 / GLB reader and writer.

:func:`read_gltf` turns one animation of a glTF model (``.gltf`` JSON or
``.glb``) into a :class:`~geoanim.clip.Clip`: the joints of a skin (or, for a
model without skins, the animated nodes and their ancestors) with their rest
pose from the node TRS, and the animation's channels resampled onto a uniform
frame grid.  :func:`write_gltf` writes a clip either as a skeleton-only glTF or
into a copy of a base model.  See ``docs/gltf.md`` for the rules.

Conventions: glTF quaternions are ``(x, y, z, w)``; geoanim's are
``(w, x, y, z)``.  Times are seconds.  The JSON is parsed with the standard
library and every field is checked here before use (pygltflib's dataclass
decoder is slow on large files and raises assorted exceptions on malformed
ones); pygltflib's data classes build the objects written by
:func:`write_gltf`.
"""

from __future__ import annotations

import base64
import binascii
import json
import math
import os
import struct
import urllib.parse

import numpy as np

from ..core import quaternion as qm
from ..clip import Clip, Skeleton
from ..errors import FormatError, GeoanimError, warn

__all__ = ["read_gltf", "write_gltf", "DEFAULT_FPS"]

from .gltf_times import (DEFAULT_FPS, MAX_FRAMES, MAX_GRID_DIVISOR, MAX_KEY_RATE, MAX_SAMPLES,  # noqa: F401
                         RESAMPLE_MAX_REL, RESAMPLE_MAX_ROT_DEG, RESAMPLE_RATES, choose_grid, evaluate_sampler)

MAX_ZERO_ACCESSOR = 10_000_000    # elements of an accessor without bufferView
UNIT_TOL = 1e-3                   # |‖q‖ - 1| above this: warn "not unit"
ZERO_TOL = 1e-6                   # ‖q‖ below this: refuse

REFUSED_EXTENSIONS = ("KHR_meshopt_compression", "KHR_draco_mesh_compression")
MESHOPT = "EXT_meshopt_compression"      # read: attribute streams (animation data) are decoded
# Extensions known not to hold accessor or bufferView indices: with only these
# in a base model, the writer may drop and renumber accessors / bufferViews.
SAFE_EXTENSION_PREFIXES = ("KHR_materials_", "KHR_texture_transform", "KHR_lights_punctual",
                            "KHR_mesh_quantization", "KHR_texture_basisu", "EXT_texture_webp",
                            "EXT_texture_avif", "KHR_xmp", "EXT_lights_image_based",
                            "KHR_animation_pointer", "EXT_mesh_gpu_instancing")

_COMPONENTS = {5120: np.dtype("<i1"), 5121: np.dtype("<u1"), 5122: np.dtype("<i2"),
               5123: np.dtype("<u2"), 5125: np.dtype("<u4"), 5126: np.dtype("<f4")}
_NORM_DIV = {5120: 127.0, 5121: 255.0, 5122: 32767.0, 5123: 65535.0, 5125: 4294967295.0}
_NCOMP = {"SCALAR": 1, "VEC2": 2, "VEC3": 3, "VEC4": 4, "MAT2": 4, "MAT3": 9, "MAT4": 16}
_PATH_TYPE = {"translation": "VEC3", "rotation": "VEC4", "scale": "VEC3"}
_INTERPOLATIONS = ("LINEAR", "STEP", "CUBICSPLINE")


# ---------------------------------------------------------------------------
# small checked accessors on the JSON document
# ---------------------------------------------------------------------------

def is_int(v) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


def as_int(v, what: str, lo: int = 0, hi: int | None = None) -> int:
    if not is_int(v):
        raise FormatError(f"{what} is {_show(v)}, not an integer")
    if v < lo or (hi is not None and v >= hi):
        if hi is not None:
            raise FormatError(f"{what} is {v}, out of range (0..{hi - 1})"
                              if hi > 0 else f"{what} is {v} but there are none")
        raise FormatError(f"{what} is {v}, must be >= {lo}")
    return v


def as_list(d: dict, key: str, what: str) -> list:
    v = d.get(key, [])
    if not isinstance(v, list):
        raise FormatError(f"{what}.{key} is not an array")
    return v


def as_dict(v, what: str) -> dict:
    if not isinstance(v, dict):
        raise FormatError(f"{what} is not a JSON object")
    return v


def as_numbers(v, n: int, what: str) -> np.ndarray:
    if (not isinstance(v, list) or len(v) != n
            or not all(isinstance(x, (int, float)) and not isinstance(x, bool) for x in v)):
        raise FormatError(f"{what} must be an array of {n} numbers")
    a = np.array(v, dtype=np.float64)
    if not np.all(np.isfinite(a)):
        raise FormatError(f"{what} contains NaN or infinite values")
    return a


def _show(v) -> str:
    s = json.dumps(v) if not isinstance(v, (bytes, bytearray)) else repr(v)
    return s if len(s) <= 40 else s[:37] + "..."


def few(items, n: int = 5) -> str:
    items = [str(i) for i in items]
    s = ", ".join(items[:n])
    return s + (f" (and {len(items) - n} more)" if len(items) > n else "")


# ---------------------------------------------------------------------------
# container: GLB chunks, JSON
# ---------------------------------------------------------------------------

def parse_container(data: bytes, warnings: list):
    """(json dict, GLB BIN chunk bytes or None)."""
    data = bytes(data)
    bin_chunk = None
    if data[:4] == b"glTF":
        if len(data) < 12:
            raise FormatError(f"GLB header truncated ({len(data)} bytes, need 12)")
        _, version, length = struct.unpack_from("<4sII", data, 0)
        if version != 2:
            raise FormatError(f"GLB container version {version} is not supported (only 2)")
        if length > len(data):
            raise FormatError(f"truncated GLB: the header says {length} bytes, the file has {len(data)}")
        if length < 12:
            raise FormatError(f"GLB header length {length} is smaller than the header")
        if length < len(data):
            warnings.append(f"{len(data) - length} bytes after the end of the GLB ignored")
        pos, index, json_bytes = 12, 0, None
        while pos < length:
            if pos + 8 > length:
                raise FormatError(f"GLB chunk header at byte {pos} is truncated")
            clen, ctype = struct.unpack_from("<I4s", data, pos)
            if pos + 8 + clen > length:
                raise FormatError(f"GLB chunk {index} at byte {pos} declares {clen} bytes, "
                                  f"past the end of the file ({length} bytes)")
            body = data[pos + 8:pos + 8 + clen]
            if index == 0:
                if ctype != b"JSON":
                    raise FormatError("GLB first chunk is not JSON")
                json_bytes = body
            elif ctype == b"BIN\x00" and bin_chunk is None and index == 1:
                bin_chunk = body
            elif ctype == b"JSON":
                raise FormatError("GLB has more than one JSON chunk")
            pos += 8 + clen
            index += 1
        if json_bytes is None:
            raise FormatError("GLB has no JSON chunk")
        text = json_bytes
    else:
        text = data
    if text.startswith(b"\xef\xbb\xbf"):
        text = text[3:]
    try:
        s = text.decode("utf-8")
    except UnicodeDecodeError as e:
        raise FormatError(f"glTF JSON is not UTF-8 text (byte {e.start})") from None

    def _no_constants(name):
        raise ValueError(f"{name} is not valid JSON")

    try:
        doc = json.loads(s, parse_constant=_no_constants)
    except json.JSONDecodeError as e:
        raise FormatError(f"not valid JSON: {e.msg} at line {e.lineno} column {e.colno}") from None
    except ValueError as e:
        raise FormatError(f"not valid JSON: {e}") from None
    except RecursionError:
        raise FormatError("not valid glTF: JSON nested too deeply") from None
    if not isinstance(doc, dict):
        raise FormatError("not a glTF file: the JSON top level is not an object")
    asset = doc.get("asset")
    if not isinstance(asset, dict) or not isinstance(asset.get("version"), str):
        raise FormatError("not a glTF 2.0 file: asset.version is missing")
    if not asset["version"].startswith("2"):
        raise FormatError(f"glTF version {asset['version']} is not supported (only 2.x)")
    req = doc.get("extensionsRequired", [])
    if not isinstance(req, list):
        raise FormatError("extensionsRequired is not an array")
    for ext in req:
        if ext in REFUSED_EXTENSIONS:
            raise FormatError(f"the file requires extension {ext}: compressed data cannot be read "
                              "(decompress it first, e.g. gltfpack -noq without -c / gltf-transform)")
    return doc, bin_chunk


class GltfDoc:
    """Checked access to a parsed glTF document's binary data."""

    def __init__(self, doc: dict, bin_chunk, base_dir, warnings: list):
        self.j = doc
        self.bin = bin_chunk
        self.base_dir = base_dir
        self.warnings = warnings
        self._buffers = {}
        self.buffers = as_list(doc, "buffers", "glTF")
        self.views = as_list(doc, "bufferViews", "glTF")
        self.accessors = as_list(doc, "accessors", "glTF")

    # -- buffers -----------------------------------------------------------
    def buffer(self, i: int) -> bytes:
        if i in self._buffers:
            return self._buffers[i]
        b = as_dict(self.buffers[i], f"buffer {i}")
        blen = as_int(b.get("byteLength"), f"buffer {i} byteLength", lo=1 if b.get("uri") else 0)
        uri = b.get("uri")
        if uri is None:
            if i != 0 or self.bin is None:
                raise FormatError(f"buffer {i} has no uri and there is no GLB binary chunk")
            raw = self.bin
        elif not isinstance(uri, str):
            raise FormatError(f"buffer {i} uri is not a string")
        else:
            raw = load_uri(uri, self.base_dir, f"buffer {i}")
        if len(raw) < blen:
            raise FormatError(f"buffer {i} has {len(raw)} bytes, fewer than its byteLength {blen}")
        if uri is None and len(raw) > blen + 3:
            self.warnings.append(f"GLB binary chunk has {len(raw)} bytes, buffer 0 byteLength is {blen}")
        raw = raw[:blen]
        self._buffers[i] = raw
        return raw

    def view_bytes(self, v: int) -> tuple[bytes, int | None]:
        """(the bytes of bufferView ``v``, its byteStride or None)."""
        v = as_int(v, "bufferView index", hi=len(self.views))
        bv = as_dict(self.views[v], f"bufferView {v}")
        b = as_int(bv.get("buffer"), f"bufferView {v} buffer", hi=len(self.buffers))
        off = as_int(bv.get("byteOffset", 0), f"bufferView {v} byteOffset")
        ln = as_int(bv.get("byteLength"), f"bufferView {v} byteLength", lo=1)
        stride = bv.get("byteStride")
        if stride is not None:
            stride = as_int(stride, f"bufferView {v} byteStride", lo=4)
            if stride > 252:
                raise FormatError(f"bufferView {v} byteStride {stride} is over 252")
        ext = bv.get("extensions")
        ext = ext.get(MESHOPT) if isinstance(ext, dict) else None
        if isinstance(ext, dict):
            return self._meshopt_view(v, ext, ln), stride
        raw = self.buffer(b)
        if off + ln > len(raw):
            raise FormatError(f"bufferView {v} (bytes {off}..{off + ln}) is past the end of "
                              f"buffer {b} ({len(raw)} bytes)")
        return raw[off:off + ln], stride

    def _meshopt_view(self, v: int, ext: dict, ln: int) -> bytes:
        """The decompressed bytes of bufferView ``v`` (EXT_meshopt_compression ``ext``)."""
        from .gltf_meshopt import decode_view
        key = ("meshopt", v)
        if key not in self._buffers:
            b = as_int(ext.get("buffer"), f"bufferView {v} {MESHOPT} buffer", hi=len(self.buffers))
            off = as_int(ext.get("byteOffset", 0), f"bufferView {v} {MESHOPT} byteOffset")
            cl = as_int(ext.get("byteLength"), f"bufferView {v} {MESHOPT} byteLength", lo=1)
            raw = self.buffer(b)
            if off + cl > len(raw):
                raise FormatError(f"bufferView {v}: compressed bytes {off}..{off + cl} are past the end "
                                  f"of buffer {b} ({len(raw)} bytes)")
            count = as_int(ext.get("count"), f"bufferView {v} {MESHOPT} count", lo=1, hi=MAX_ZERO_ACCESSOR)
            stride = as_int(ext.get("byteStride"), f"bufferView {v} {MESHOPT} byteStride", lo=4)
            if count * stride != ln:
                raise FormatError(f"bufferView {v}: {MESHOPT} count x byteStride ({count} x {stride}) "
                                  f"is not its byteLength {ln}")
            self._buffers[key] = decode_view(ext, raw[off:off + cl], f"bufferView {v}")
        return self._buffers[key]

    # -- accessors ---------------------------------------------------------
    def accessor_info(self, a: int, what: str):
        a = as_int(a, f"{what} accessor", hi=len(self.accessors))
        acc = as_dict(self.accessors[a], f"accessor {a}")
        ctype = acc.get("componentType")
        if not is_int(ctype) or ctype not in _COMPONENTS:
            raise FormatError(f"accessor {a} componentType {_show(ctype)} is not valid")
        atype = acc.get("type")
        if not isinstance(atype, str) or atype not in _NCOMP:
            raise FormatError(f"accessor {a} type {_show(atype)} is not valid")
        count = as_int(acc.get("count"), f"accessor {a} count", lo=1)
        norm = acc.get("normalized", False)
        if not isinstance(norm, bool):
            raise FormatError(f"accessor {a} normalized is not a boolean")
        return a, acc, ctype, atype, count, norm

    def read_accessor(self, a: int, what: str) -> np.ndarray:
        """Accessor ``a`` as float64 ``(count, components)``, normalized integers decoded."""
        a, acc, ctype, atype, count, norm = self.accessor_info(a, what)
        if atype.startswith("MAT"):
            raise FormatError(f"accessor {a}: matrix accessors are not used by animations")
        n = _NCOMP[atype]
        dt = _COMPONENTS[ctype]
        esize = dt.itemsize * n
        if "bufferView" in acc:
            raw, stride = self.view_bytes(acc["bufferView"])
            off = as_int(acc.get("byteOffset", 0), f"accessor {a} byteOffset")
            stride = stride or esize
            if stride < esize:
                raise FormatError(f"accessor {a}: byteStride {stride} is smaller than an element ({esize})")
            need = off + stride * (count - 1) + esize
            if need > len(raw):
                raise FormatError(f"accessor {a} needs {need} bytes but its bufferView has {len(raw)}")
            arr = np.ndarray((count, n), dtype=dt, buffer=raw, offset=off,
                             strides=(stride, dt.itemsize)).copy()
        else:
            if count > MAX_ZERO_ACCESSOR:
                raise FormatError(f"accessor {a} has count {count} without data")
            arr = np.zeros((count, n), dtype=dt)
        if "sparse" in acc:
            self._apply_sparse(a, acc, arr, dt, n)
        out = arr.astype(np.float64)
        if ctype != 5126 and norm:
            out = out / _NORM_DIV[ctype]
            if ctype in (5120, 5122):
                out = np.maximum(out, -1.0)
        return out

    def _apply_sparse(self, a, acc, arr, dt, n):
        sp = as_dict(acc["sparse"], f"accessor {a} sparse")
        k = as_int(sp.get("count"), f"accessor {a} sparse count", lo=1)
        if k > len(arr):
            raise FormatError(f"accessor {a}: sparse count {k} exceeds count {len(arr)}")
        ind = as_dict(sp.get("indices"), f"accessor {a} sparse indices")
        val = as_dict(sp.get("values"), f"accessor {a} sparse values")
        ict = ind.get("componentType")
        if ict not in (5121, 5123, 5125):
            raise FormatError(f"accessor {a}: sparse indices componentType {_show(ict)} is not valid")
        idt = _COMPONENTS[ict]
        raw, _ = self.view_bytes(ind.get("bufferView"))
        off = as_int(ind.get("byteOffset", 0), f"accessor {a} sparse indices byteOffset")
        if off + k * idt.itemsize > len(raw):
            raise FormatError(f"accessor {a}: sparse indices are past the end of their bufferView")
        idx = np.frombuffer(raw, dtype=idt, count=k, offset=off).astype(np.int64)
        if np.any(idx >= len(arr)) or np.any(np.diff(idx) <= 0):
            raise FormatError(f"accessor {a}: sparse indices out of range or not increasing")
        raw, _ = self.view_bytes(val.get("bufferView"))
        off = as_int(val.get("byteOffset", 0), f"accessor {a} sparse values byteOffset")
        if off + k * n * dt.itemsize > len(raw):
            raise FormatError(f"accessor {a}: sparse values are past the end of their bufferView")
        arr[idx] = np.frombuffer(raw, dtype=dt, count=k * n, offset=off).reshape(k, n)


def load_uri(uri: str, base_dir, what: str) -> bytes:
    if uri.startswith("data:"):
        head, sep, payload = uri.partition(",")
        if not sep:
            raise FormatError(f"{what}: malformed data URI")
        if head.endswith(";base64"):
            try:
                return base64.b64decode(payload, validate=True)
            except (binascii.Error, ValueError):
                raise FormatError(f"{what}: data URI is not valid base64") from None
        return urllib.parse.unquote_to_bytes(payload)
    parsed = urllib.parse.urlsplit(uri)
    if parsed.scheme and len(parsed.scheme) > 1:
        raise FormatError(f"{what}: URI scheme {parsed.scheme!r} is not supported ({uri[:60]})")
    rel = urllib.parse.unquote(uri)
    if base_dir is None:
        raise FormatError(f"{what}: external file {rel!r} cannot be found (no folder known, "
                          "e.g. when reading standard input)")
    full = os.path.join(base_dir, rel)
    try:
        with open(full, "rb") as f:
            return f.read()
    except FileNotFoundError:
        raise FormatError(f"{what}: external file {rel!r} not found") from None
    except (IsADirectoryError, PermissionError, OSError) as e:
        raise FormatError(f"{what}: cannot read external file {rel!r} ({e.strerror or e})") from None


# ---------------------------------------------------------------------------
# node graph
# ---------------------------------------------------------------------------

def _node_parents(nodes: list) -> np.ndarray:
    """Parent node of every node (-1 for roots); refuses shared children and cycles."""
    N = len(nodes)
    parent = np.full(N, -1, dtype=np.int64)
    for n, node in enumerate(nodes):
        node = as_dict(node, f"node {n}")
        ch = node.get("children", [])
        if not isinstance(ch, list):
            raise FormatError(f"node {n} children is not an array")
        for c in ch:
            c = as_int(c, f"node {n} child", hi=N)
            if c == n:
                raise FormatError(f"node {n} is its own child (cycle in the node graph)")
            if parent[c] >= 0:
                raise FormatError(f"node {c} is a child of both node {parent[c]} and node {n}")
            parent[c] = n
    # cycle check: walking up from any node must reach a root within N steps
    state = np.zeros(N, dtype=np.int8)  # 0 unseen, 1 on current path, 2 done
    for start in range(N):
        path = []
        n = start
        while n >= 0 and state[n] == 0:
            state[n] = 1
            path.append(n)
            n = int(parent[n])
        if n >= 0 and state[n] == 1:
            raise FormatError(f"cycle in the node graph through node {n}")
        for p in path:
            state[p] = 2
    return parent


def _ancestors(n: int, parent) -> list:
    out = []
    n = int(parent[n])
    while n >= 0:
        out.append(n)
        n = int(parent[n])
    return out


def decompose_matrix(m16, what: str, warnings: list):
    """TRS of a column-major 4x4 node matrix: (t (3,), q (4,) wxyz, s (3,))."""
    M = np.asarray(m16, dtype=np.float64).reshape(4, 4).T
    if np.max(np.abs(M[3] - [0, 0, 0, 1])) > 1e-6:
        warnings.append(f"{what}: matrix is not affine (last row ignored)")
    t = M[:3, 3].copy()
    L = M[:3, :3]
    s = np.linalg.norm(L, axis=0)
    if np.linalg.det(L) < 0:
        s[0] = -s[0]
    if np.any(np.abs(s) < 1e-12):
        warnings.append(f"{what}: matrix has a zero scale; rotation taken as identity")
        return t, qm.identity(), s
    R = L / s
    u, _, vt = np.linalg.svd(R)
    Rn = u @ vt
    if np.max(np.abs(Rn - R)) > 1e-4:
        warnings.append(f"{what}: matrix has shear, approximated by translation/rotation/scale")
    return t, qm.from_matrix(Rn), s


def _node_trs(node: dict, n: int, warnings: list):
    what = f"node {n}"
    if "matrix" in node:
        m = as_numbers(node["matrix"], 16, f"{what} matrix")
        if any(k in node for k in ("translation", "rotation", "scale")):
            warnings.append(f"{what} has both matrix and TRS; the matrix is used")
        return decompose_matrix(m, what, warnings)
    t = as_numbers(node["translation"], 3, f"{what} translation") if "translation" in node else np.zeros(3)
    s = as_numbers(node["scale"], 3, f"{what} scale") if "scale" in node else np.ones(3)
    if "rotation" in node:
        r = as_numbers(node["rotation"], 4, f"{what} rotation")[[3, 0, 1, 2]]
        nr = np.linalg.norm(r)
        if nr < ZERO_TOL:
            raise FormatError(f"{what} rotation is a zero quaternion")
        if abs(nr - 1) > UNIT_TOL:
            warnings.append(f"{what} rotation is not a unit quaternion (norm {nr:.6g}); normalised")
        r = r / nr
    else:
        r = qm.identity()
    return t, r, s


def trs_matrix(t, q, s) -> np.ndarray:
    """The 4x4 matrix of ``x -> t + R(q) (s * x)`` (glTF's ``T * R * S``)."""
    m = np.eye(4)
    m[:3, :3] = qm.to_matrix(np.asarray(q, dtype=np.float64)) * np.asarray(s, dtype=np.float64)
    m[:3, 3] = t
    return m


def _local_matrix(node: dict, n: int, warnings: list) -> np.ndarray:
    """A node's local 4x4 matrix: its ``matrix`` (column-major; a projective last
    row is ignored with a warning) or ``T * R * S`` of its TRS."""
    if "matrix" not in node:
        return trs_matrix(*_node_trs(node, n, warnings))
    m = as_numbers(node["matrix"], 16, f"node {n} matrix").reshape(4, 4).T
    if np.max(np.abs(m[3] - [0, 0, 0, 1])) > 1e-6:
        warnings.append(f"node {n}: matrix is not affine (last row ignored)")
    m[3] = [0, 0, 0, 1]
    return m


def _usable_affine(m: np.ndarray) -> bool:
    """Is the 4x4 ``m`` finite, within 1e12, affine (last row 0 0 0 1 within 1e-6)
    and invertible (``|det| > 1e-300``)?"""
    with np.errstate(all="ignore"):
        return bool(np.all(np.isfinite(m)) and np.max(np.abs(m)) <= 1e12
                    and np.max(np.abs(m[3] - [0, 0, 0, 1])) <= 1e-6
                    and abs(np.linalg.det(m[:3, :3])) > 1e-300)


def _root_parent(nodes: list, parent, root: int, warnings: list):
    """``clip.extra["gltf_root_parent"]`` for skeleton root node ``root``: the
    static world matrix of its parent node (the product of the ancestors' local
    matrices from the scene root down) as 16 floats, column-major, and the
    parent's name; ``None`` for a scene root or an identity (within 1e-12).
    Malformed or degenerate ancestors are not joints, so they do not make the
    file unreadable: the transform is then dropped with a warning."""
    up = _ancestors(root, parent)
    m = np.eye(4)
    try:
        for n in reversed(up):
            m = m @ _local_matrix(nodes[n], n, warnings)
    except FormatError as e:
        warnings.append(f"the transform above the skeleton root is not kept: {e.message}")
        return None
    if np.max(np.abs(m - np.eye(4))) <= 1e-12:
        return None
    if not _usable_affine(m):
        warnings.append("the transform above the skeleton root is not kept: it is singular, "
                        "infinite or beyond 1e12")
        return None
    name = nodes[up[0]].get("name")
    return {"matrix": [float(x) for x in m.T.reshape(16)], "name": name if isinstance(name, str) else ""}


def nearest_similarity(lin: np.ndarray) -> tuple:
    """``(R, s, dev)`` of a 3x3 linear map: ``R`` the proper rotation nearest it (SVD),
    ``s = |det|^(1/3)`` its mean scale and ``dev = max|lin - s R| / s`` (0 for a
    similarity ``s R``); used for the transform above the root."""
    u, _, vt = np.linalg.svd(lin)
    R = u @ np.diag([1.0, 1.0, np.sign(np.linalg.det(lin))]) @ vt
    s = abs(float(np.linalg.det(lin))) ** (1.0 / 3.0)
    return R, s, float(np.max(np.abs(lin - s * R))) / s


def root_parent(clip: Clip):
    """``(M (4, 4), name)`` of ``clip.extra["gltf_root_parent"]``: the static
    transform above the skeleton's roots (``x -> M[:3, :3] x + M[:3, 3]``), or
    ``(None, "")`` when absent.  A malformed entry (e.g. from a hand-edited
    container) is ignored with a warning."""
    v = clip.extra.get("gltf_root_parent") if isinstance(clip.extra, dict) else None
    if v is None:
        return None, ""
    m = v.get("matrix") if isinstance(v, dict) else None
    ok = (isinstance(m, list) and len(m) == 16
          and all(isinstance(x, (int, float)) and not isinstance(x, bool) for x in m))
    if ok:
        M = np.array(m, dtype=np.float64).reshape(4, 4).T
        ok = _usable_affine(M)
    if not ok:
        warn("clip.extra['gltf_root_parent'] is not a valid invertible 4x4 affine matrix; ignored")
        return None, ""
    M[3] = [0, 0, 0, 1]
    name = v.get("name")
    return M, name if isinstance(name, str) else ""


def _skin_tree(joints: list, parent, skin_index) -> tuple[set, int]:
    """(nodes from the joints up to their lowest common ancestor, that ancestor).

    O(nodes visited): every node is walked over once.  Joints in different trees
    raise "no common root".
    """
    first = joints[0]
    path0 = [first] + _ancestors(first, parent)
    pos = {n: k for k, n in enumerate(path0)}  # position on the first joint's root path
    join = dict(pos)                           # visited node -> where it meets path0
    best = 0                                   # highest meeting position so far
    for jn in joints[1:]:
        walk = []
        n = jn
        while n >= 0 and n not in join:
            walk.append(n)
            n = int(parent[n])
        if n < 0:
            raise FormatError(f"skin {skin_index}: its joints have no common root "
                              f"(joints {first} and {jn} lie in separate node trees)")
        k = join[n]
        best = max(best, k)
        for w in walk:
            join[w] = k
    lca = path0[best]
    members = {n for n, k in join.items() if k <= best and not (n in pos and pos[n] > best)}
    return members, lca


def node_name(node: dict, n: int) -> str:
    nm = node.get("name")
    return nm if isinstance(nm, str) and nm.strip() else f"node{n}"


def _unique_names(nodes: list, order: list) -> list:
    names, seen = [], set()
    for n in order:
        nm = node_name(nodes[n], n)
        if nm in seen:
            base, k = f"{nm}.{n}", 1
            nm = base
            while nm in seen:
                nm = f"{base}.{k}"
                k += 1
        seen.add(nm)
        names.append(nm)
    return names


# ---------------------------------------------------------------------------
# animation channels and sampling
# ---------------------------------------------------------------------------

def _pick_animation(anims: list, animation):
    def listing():
        return few([f"{i} {_show(a.get('name', '')) if isinstance(a, dict) else '?'}"
                     for i, a in enumerate(anims)], 12)
    if not anims:
        raise GeoanimError("the file has no animations")
    if animation is None:
        return 0
    if isinstance(animation, (int, np.integer)) and not isinstance(animation, bool):
        idx = int(animation)
        if not 0 <= idx < len(anims):
            raise GeoanimError(f"no animation {idx}: the file has {len(anims)} (available: {listing()})")
        return idx
    name = str(animation)
    for i, a in enumerate(anims):
        if isinstance(a, dict) and a.get("name") == name:
            return i
    digits = name.strip()
    if digits.isascii() and digits.isdecimal() and len(digits) <= 18:
        idx = int(digits)
        if idx < len(anims):
            return idx
        raise GeoanimError(f"no animation {idx}: the file has {len(anims)} (available: {listing()})")
    raise GeoanimError(f"no animation named {name!r} (available: {listing()})")


def _parse_channels(anim: dict, ai: int, nnodes: int, warnings: list):
    """[(node, path, sampler dict, sampler index)] for TRS channels with a target node."""
    what = f"animation {ai}"
    samplers = as_list(anim, "samplers", what)
    channels = as_list(anim, "channels", what)
    if not channels:
        raise GeoanimError(f"{what} has no channels")
    out, seen, skipped = [], {}, []
    for c, ch in enumerate(channels):
        ch = as_dict(ch, f"{what} channel {c}")
        s = as_int(ch.get("sampler"), f"{what} channel {c} sampler", hi=len(samplers))
        tgt = as_dict(ch.get("target"), f"{what} channel {c} target")
        path = tgt.get("path")
        if "node" not in tgt:
            skipped.append(f"channel {c} has no target node")
            continue
        node = as_int(tgt.get("node"), f"{what} channel {c} target node", hi=nnodes)
        if path == "weights":
            skipped.append(f"channel {c} animates morph weights")
            continue
        if not isinstance(path, str) or path not in _PATH_TYPE:
            skipped.append(f"channel {c} has unknown path {_show(path)}")
            continue
        key = (node, path)
        if key in seen:
            raise FormatError(f"{what}: channels {seen[key]} and {c} both animate node {node} {path}")
        seen[key] = c
        out.append((node, path, as_dict(samplers[s], f"{what} sampler {s}"), s))
    if skipped:
        warnings.append(f"{what}: ignored {len(skipped)} channel(s): {few(skipped, 3)}")
    return out


def _read_sampler(doc: GltfDoc, smp: dict, si: int, path: str, warnings: list, ai: int = 0):
    """(times (K,), values (K, n), in-tangents, out-tangents (None unless CUBICSPLINE),
    interpolation) of sampler ``si`` of animation ``ai``; rotations as (w, x, y, z)."""
    what = f"animation {ai} sampler {si}"
    interp = smp.get("interpolation", "LINEAR")
    if interp not in _INTERPOLATIONS:
        raise FormatError(f"{what}: unknown interpolation {_show(interp)}")
    ia, iacc, ictype, iatype, _, _ = doc.accessor_info(smp.get("input"), f"{what} input")
    if ictype != 5126 or iatype != "SCALAR":
        raise FormatError(f"{what}: input accessor {ia} must be SCALAR FLOAT times")
    oa, oacc, octype, oatype, _, onorm = doc.accessor_info(smp.get("output"), f"{what} output")
    if oatype != _PATH_TYPE[path]:
        raise FormatError(f"{what}: output accessor {oa} is {oatype}, {path} needs {_PATH_TYPE[path]}")
    if octype != 5126 and not (onorm and octype in (5120, 5121, 5122, 5123)):
        raise FormatError(f"{what}: output accessor {oa} must be FLOAT or a normalized byte/short")
    if "min" not in iacc or "max" not in iacc:
        warnings.append(f"{what}: input accessor {ia} has no min/max (computed from the data)")
    t = doc.read_accessor(ia, f"{what} input")[:, 0]
    v = doc.read_accessor(oa, f"{what} output")
    if not np.all(np.isfinite(t)):
        raise FormatError(f"{what}: keyframe times contain NaN or infinite values")
    if not np.all(np.isfinite(v)):
        raise FormatError(f"{what}: output values contain NaN or infinite values")
    d = np.diff(t)
    if np.any(d < 0):
        k = int(np.nonzero(d < 0)[0][0]) + 1
        raise FormatError(f"{what}: keyframe times decrease at key {k} ({t[k]:.6g} after {t[k - 1]:.6g})")
    if np.any(d == 0) and "bufferView" in iacc:
        warnings.append(f"{what}: keyframe times are not strictly increasing (repeated times)")
    K = len(t)
    if interp == "CUBICSPLINE":
        if K < 2:
            raise FormatError(f"{what}: CUBICSPLINE needs at least 2 keyframes, found {K}")
        if len(v) != 3 * K:
            raise FormatError(f"{what}: CUBICSPLINE output has {len(v)} values for {K} keys "
                              f"(needs {3 * K})")
        v = v.reshape(K, 3, -1)
        a, vals, b = v[:, 0], v[:, 1], v[:, 2]
    else:
        if len(v) != K:
            raise FormatError(f"{what}: output has {len(v)} values for {K} keyframes")
        a = b = None
        vals = v
    if path == "rotation":
        perm = [3, 0, 1, 2]
        vals = vals[:, perm]
        if a is not None:
            a, b = a[:, perm], b[:, perm]
        nr = np.linalg.norm(vals, axis=1)
        if np.any(nr < ZERO_TOL):
            k = int(np.nonzero(nr < ZERO_TOL)[0][0])
            raise FormatError(f"{what}: rotation key {k} is a zero quaternion")
        bad = np.abs(nr - 1) > UNIT_TOL
        if np.any(bad) and octype == 5126:
            warnings.append(f"{what}: {int(bad.sum())} rotation key(s) are not unit quaternions; normalised")
        if interp != "CUBICSPLINE":
            vals = vals / nr[:, None]
    return t, vals, a, b, interp


# ---------------------------------------------------------------------------
# read
# ---------------------------------------------------------------------------

def read_gltf(data: bytes, path: str, animation=None, fps=None, base_dir=None) -> Clip:
    """Read one animation of a glTF 2.0 / GLB model into a :class:`~geoanim.clip.Clip`.

    Parameters
    ----------
    data : bytes
        The ``.gltf`` JSON or ``.glb`` file.
    path : str
        The file's name, for messages.
    animation : int or str, optional
        Animation index or name (default: the first).  An unknown name raises
        :class:`~geoanim.errors.GeoanimError` listing the available ones.
    fps : float, optional
        Frame rate of the resampled clip.  Default: the key rate when all key
        times lie on one grid (a multiple of it >= :data:`DEFAULT_FPS` with a
        CUBICSPLINE sampler), else the coarsest of :data:`RESAMPLE_RATES` within the
        resampling bound (see :func:`~geoanim.io.gltf_times.choose_grid`; ``clip.extra["gltf_time_grid"]``
        says which).
    base_dir : str, optional
        Folder that external buffer URIs are relative to.

    Returns
    -------
    Clip
        ``F`` frames at ``fps`` covering ``[min key time, max key time]`` shifted
        to start at 0 (the start is ``clip.extra["gltf_time_offset"]``);
        rotations ``(F, J, 4)`` as ``(w, x, y, z)``; ``skeleton.gltf_nodes`` the
        node index of each joint.
    """
    warnings: list = []
    try:
        clip = _read(data, animation, fps, base_dir, warnings)
    except GeoanimError:
        flush_warnings(warnings, path)
        raise
    except (RecursionError, MemoryError) as e:
        flush_warnings(warnings, path)
        raise FormatError(f"glTF too large or deeply nested ({type(e).__name__})") from None
    flush_warnings(warnings, path)
    return clip


def flush_warnings(warnings, path):
    seen = set()
    for w in warnings:
        if w not in seen:
            seen.add(w)
            warn(w, path)


def _read(data, animation, fps, base_dir, warnings) -> Clip:
    j, bin_chunk = parse_container(data, warnings)
    doc = GltfDoc(j, bin_chunk, base_dir, warnings)
    nodes = as_list(j, "nodes", "glTF")
    anims = as_list(j, "animations", "glTF")
    ai = _pick_animation(anims, animation)
    anim = as_dict(anims[ai], f"animation {ai}")
    parent = _node_parents(nodes)
    channels = _parse_channels(anim, ai, len(nodes), warnings)
    anim_name = anim.get("name") if isinstance(anim.get("name"), str) else ""
    label = f"animation {ai}" + (f" {anim_name!r}" if anim_name else "")
    if not channels:
        raise GeoanimError(f"{label} has no translation, rotation or scale channels")
    animated = {n for n, *_ in channels}

    # --- which nodes form the skeleton -------------------------------------
    skins = as_list(j, "skins", "glTF")
    skin_index = None
    if skins:
        counts = []
        for s, sk in enumerate(skins):
            sk = as_dict(sk, f"skin {s}")
            jl = as_list(sk, "joints", f"skin {s}")
            js = {as_int(x, f"skin {s} joint", hi=len(nodes)) for x in jl}
            counts.append((sum(1 for n, *_ in channels if n in js), len(js), s, js))
        usable = [c for c in counts if c[1] > 0]
        if not usable:
            warnings.append("every skin has an empty joints list; reading the animated nodes instead")
            skins = []
    if skins:
        best = max(usable, key=lambda c: (c[0], -c[2]))
        skin_index, joints0 = best[2], best[3]
        # the joints plus the nodes between them and their lowest common ancestor
        members, lca = _skin_tree(sorted(joints0), parent, skin_index)
        # an animated ancestor of the root moves the whole character: include it
        up = _ancestors(lca, parent)
        top_animated = [k for k, n in enumerate(up) if n in animated]
        if top_animated:
            members.update(up[:top_animated[-1] + 1])
    else:
        members = set()
        for n in animated:
            members.add(n)
            members.update(_ancestors(n, parent))

    # parents-before-children order: depth-first from the roots, file order of children
    roots = sorted(n for n in members if parent[n] < 0 or parent[n] not in members)
    order, stack = [], list(reversed(roots))
    while stack:
        n = stack.pop()
        order.append(n)
        kids = [c for c in nodes[n].get("children", []) if c in members]
        stack.extend(reversed(kids))
    index = {n: i for i, n in enumerate(order)}
    J = len(order)

    outside = sorted({n for n, *_ in channels if n not in index})
    if outside:
        warnings.append(f"{label}: ignored channels on {len(outside)} node(s) outside the skeleton "
                        f"(nodes {few(outside)})")
    used = [c for c in channels if c[0] in index]
    if not used:
        raise GeoanimError(f"{label} has no channels for the skeleton (skin {skin_index})")

    # --- rest pose -----------------------------------------------------------
    offsets = np.zeros((J, 3))
    rest_q = np.zeros((J, 4))
    rest_s = np.ones((J, 3))
    for i, n in enumerate(order):
        offsets[i], rest_q[i], rest_s[i] = _node_trs(nodes[n], n, warnings)
    parents = np.array([index[int(parent[n])] if parent[n] in index else -1 for n in order])
    names = _unique_names(nodes, order)
    skeleton = Skeleton(names=names, parents=parents, offsets=offsets, rest_rotations=rest_q,
                        rest_scales=rest_s, gltf_nodes=[int(n) for n in order])

    # --- samplers ------------------------------------------------------------
    sampled = []
    cache = {}
    for node, p, smp, si in used:
        if "matrix" in nodes[node]:
            raise FormatError(f"{label}: a channel animates {p} of node {node}, which has a matrix "
                              "(glTF forbids animating such a node)")
        key = (si, p)
        if key not in cache:
            cache[key] = _read_sampler(doc, smp, si, p, warnings, ai)
        sampled.append((index[node], p, cache[key]))
    t0, rate, F, uniform, grid_info = choose_grid(sampled, fps, skeleton.height())
    if (grid_info["mode"] == "resampled" and grid_info["max_rot_deg"] is not None
            and (grid_info["max_rot_deg"] > RESAMPLE_MAX_ROT_DEG or grid_info["max_rel"] > RESAMPLE_MAX_REL)):
        warnings.append(f"{label}: keys are not on one grid; resampled at {rate:g} fps (the highest rate "
                        f"tried) with resampling error {grid_info['max_rot_deg']:.3g} deg / "
                        f"{grid_info['max_rel']:.3g} of the skeleton height, over the bound "
                        f"({RESAMPLE_MAX_ROT_DEG:g} deg / {RESAMPLE_MAX_REL:g}); --fps sets the rate")
    if t0 < 0:
        warnings.append(f"{label}: keyframe times start at {t0:.6g} s (negative); shifted to start "
                        "at 0 (glTF output starts at 0 s: negative times are not valid glTF)")
    if F > MAX_FRAMES or F * J > MAX_SAMPLES:
        raise GeoanimError(f"{label} would have {F} frames x {J} joints at {rate:g} fps, over the limit "
                           "(use a lower --fps)")
    times = t0 + np.arange(F) / rate

    rot = np.repeat(rest_q[None], F, axis=0)
    tra = np.repeat(offsets[None], F, axis=0)
    sca = np.repeat(rest_s[None], F, axis=0)
    mask = {p: np.zeros(J, dtype=bool) for p in _PATH_TYPE}
    key_info = []
    for jn, p, (t, vals, a, b, interp) in sampled:
        val = evaluate_sampler(times, t, vals, a, b, interp, p == "rotation", snap=1e-3 / rate + 1e-7)
        {"rotation": rot, "translation": tra, "scale": sca}[p][:, jn] = val
        mask[p][jn] = True
        key_info.append({"joint": int(jn), "path": p, "interpolation": interp,
                         "times": [float(x) for x in t]})
    scales = sca if np.any(np.abs(sca - 1.0) > 1e-6) else None
    extra = {
        "gltf_animation_index": int(ai),
        "gltf_time_offset": float(t0),
        "gltf_skin": skin_index,
        "gltf_uniform_keys": bool(uniform),
        "gltf_time_grid": grid_info,
        "gltf_channels": key_info,
    }
    above = _root_parent(nodes, parent, roots[0], warnings) if len(roots) == 1 else None
    if above is not None:
        extra["gltf_root_parent"] = above
    return Clip(skeleton=skeleton, fps=float(rate), rotations=rot, translations=tra, scales=scales,
                animated_rotation=mask["rotation"], animated_translation=mask["translation"],
                animated_scale=mask["scale"], name=anim_name, source_format="gltf", extra=extra)


def animation_data_bytes(data: bytes, clip: Clip) -> int | None:
    """Bytes of the source's animation data behind ``clip``: the union of the byte
    ranges that the input and output accessors (element data, and sparse indices and
    values) of the animation's samplers reference, for the translation / rotation /
    scale channels on the clip's joints.  Accessors shared by several samplers, or
    overlapping ranges, count once.  The same for ``.glb`` and ``.gltf`` (data URIs
    count decoded).  None when the file does not tell (e.g. not the file the clip
    came from)."""
    try:
        j, _ = parse_container(data, [])
        ex = clip.extra if isinstance(clip.extra, dict) else {}
        anim = j["animations"][int(ex.get("gltf_animation_index", 0))]
        joints = set(clip.skeleton.gltf_nodes or [])
        accs, views = j.get("accessors", []), j.get("bufferViews", [])
        used = set()
        for ch in anim.get("channels", []):
            tgt = ch.get("target", {})
            if tgt.get("node") in joints and tgt.get("path") in _PATH_TYPE:
                smp = anim["samplers"][ch["sampler"]]
                used.update((smp["input"], smp["output"]))
        ranges = {}

        def add(view, offset, length):
            bv = views[view]
            start = int(bv.get("byteOffset", 0)) + int(offset)
            ranges.setdefault(int(bv.get("buffer", 0)), []).append((start, start + int(length)))

        for a in sorted(used):
            acc = accs[a]
            esize = _COMPONENTS[acc["componentType"]].itemsize * _NCOMP[acc["type"]]
            count = int(acc["count"])
            if "bufferView" in acc:
                stride = views[acc["bufferView"]].get("byteStride") or esize
                add(acc["bufferView"], acc.get("byteOffset", 0), stride * (count - 1) + esize)
            sp = acc.get("sparse")
            if isinstance(sp, dict):
                n = int(sp["count"])
                ind, val = sp["indices"], sp["values"]
                add(ind["bufferView"], ind.get("byteOffset", 0), n * _COMPONENTS[ind["componentType"]].itemsize)
                add(val["bufferView"], val.get("byteOffset", 0), n * esize)
        total = 0
        for rs in ranges.values():
            end = -1
            for a, b in sorted(rs):
                if b > end:
                    total += b - max(a, end)
                    end = b
        return total if used else None
    except (GeoanimError, KeyError, IndexError, TypeError, ValueError, AttributeError):
        return None


# ---------------------------------------------------------------------------
# write
# ---------------------------------------------------------------------------


