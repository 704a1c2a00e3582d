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
import pygltflib

from . import __version__
from . import quaternion as qm
from .clip import Clip, Skeleton
from .errors import FormatError, GeoanimError, warn

__all__ = ["read_gltf", "write_gltf", "DEFAULT_FPS"]

DEFAULT_FPS = 30.0
"""Frame rate of a clip whose keys are all at one time; the least rate of CUBICSPLINE
curves on a coarser key grid (sampled at a multiple of the key rate)."""

MAX_FRAMES = 1_000_000
MAX_SAMPLES = 10_000_000          # frames x joints (issue 7: ~165 B/sample while resampling,
                                  # so a few-kB file with far-apart keys stays under ~2 GB)
MAX_ZERO_ACCESSOR = 10_000_000
MAX_GRID_DIVISOR = 100            # key grid step may be the smallest key gap / 1..100
MAX_KEY_RATE = 1000.0             # a finer key grid is not taken as the frame rate    # elements of an accessor without bufferView
RESAMPLE_RATES = (24.0, 25.0, 30.0, 48.0, 50.0, 60.0, 120.0, 240.0)
"""Frame rates tried, coarsest first, for keys that are not on one grid (or whose only
grid is finer than one of these); the last is the cap."""
RESAMPLE_MAX_ROT_DEG = 0.01       # resampling error bound: rotation angle, degrees
RESAMPLE_MAX_REL = 1e-5           # ... translation / skeleton height, and scale (absolute)
UNIT_TOL = 1e-3                   # |‖q‖ - 1| above this: warn "not unit"
ZERO_TOL = 1e-6                   # ‖q‖ below this: refuse

REFUSED_EXTENSIONS = ("EXT_meshopt_compression", "KHR_meshopt_compression",
                      "KHR_draco_mesh_compression")
# Extensions known not to hold accessor or bufferView indices: with only these
# in a base model, the writer may drop and renumber accessors / bufferViews.
_SAFE_EXTENSION_PREFIXES = ("KHR_materials_", "KHR_texture_transform", "KHR_lights_punctual",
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

def _is_int(v) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


def _int(v, what: str, lo: int = 0, hi: int | None = None) -> int:
    if not _is_int(v):
        raise FormatError(f"{what} is {_show(v)}, not an integer")
    if v < lo or (hi is not None and v >= hi):
        if hi is not None:
            raise FormatError(f"{what} is {v}, out of range (0..{hi - 1})"
                              if hi > 0 else f"{what} is {v} but there are none")
        raise FormatError(f"{what} is {v}, must be >= {lo}")
    return v


def _list(d: dict, key: str, what: str) -> list:
    v = d.get(key, [])
    if not isinstance(v, list):
        raise FormatError(f"{what}.{key} is not an array")
    return v


def _dict(v, what: str) -> dict:
    if not isinstance(v, dict):
        raise FormatError(f"{what} is not a JSON object")
    return v


def _numbers(v, n: int, what: str) -> np.ndarray:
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


def _few(items, n: int = 5) -> str:
    items = [str(i) for i in items]
    s = ", ".join(items[:n])
    return s + (f" (and {len(items) - n} more)" if len(items) > n else "")


# ---------------------------------------------------------------------------
# container: GLB chunks, JSON
# ---------------------------------------------------------------------------

def _parse_container(data: bytes, warnings: list):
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
            raise FormatError(f"GLB header says {length} bytes but the file has {len(data)} (truncated)")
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


class _Doc:
    """Checked access to a parsed glTF document's binary data."""

    def __init__(self, doc: dict, bin_chunk, base_dir, warnings: list):
        self.j = doc
        self.bin = bin_chunk
        self.base_dir = base_dir
        self.warnings = warnings
        self._buffers = {}
        self.buffers = _list(doc, "buffers", "glTF")
        self.views = _list(doc, "bufferViews", "glTF")
        self.accessors = _list(doc, "accessors", "glTF")

    # -- buffers -----------------------------------------------------------
    def buffer(self, i: int) -> bytes:
        if i in self._buffers:
            return self._buffers[i]
        b = _dict(self.buffers[i], f"buffer {i}")
        blen = _int(b.get("byteLength"), f"buffer {i} byteLength", lo=1 if b.get("uri") else 0)
        uri = b.get("uri")
        if uri is None:
            if i != 0 or self.bin is None:
                raise FormatError(f"buffer {i} has no uri and there is no GLB binary chunk")
            raw = self.bin
        elif not isinstance(uri, str):
            raise FormatError(f"buffer {i} uri is not a string")
        else:
            raw = _load_uri(uri, self.base_dir, f"buffer {i}")
        if len(raw) < blen:
            raise FormatError(f"buffer {i} has {len(raw)} bytes, fewer than its byteLength {blen}")
        if uri is None and len(raw) > blen + 3:
            self.warnings.append(f"GLB binary chunk has {len(raw)} bytes, buffer 0 byteLength is {blen}")
        raw = raw[:blen]
        self._buffers[i] = raw
        return raw

    def view_bytes(self, v: int) -> tuple[bytes, int | None]:
        """(the bytes of bufferView ``v``, its byteStride or None)."""
        v = _int(v, "bufferView index", hi=len(self.views))
        bv = _dict(self.views[v], f"bufferView {v}")
        b = _int(bv.get("buffer"), f"bufferView {v} buffer", hi=len(self.buffers))
        off = _int(bv.get("byteOffset", 0), f"bufferView {v} byteOffset")
        ln = _int(bv.get("byteLength"), f"bufferView {v} byteLength", lo=1)
        stride = bv.get("byteStride")
        if stride is not None:
            stride = _int(stride, f"bufferView {v} byteStride", lo=4)
            if stride > 252:
                raise FormatError(f"bufferView {v} byteStride {stride} is over 252")
        raw = self.buffer(b)
        if off + ln > len(raw):
            raise FormatError(f"bufferView {v} (bytes {off}..{off + ln}) is past the end of "
                              f"buffer {b} ({len(raw)} bytes)")
        return raw[off:off + ln], stride

    # -- accessors ---------------------------------------------------------
    def accessor_info(self, a: int, what: str):
        a = _int(a, f"{what} accessor", hi=len(self.accessors))
        acc = _dict(self.accessors[a], f"accessor {a}")
        ctype = acc.get("componentType")
        if not _is_int(ctype) or ctype not in _COMPONENTS:
            raise FormatError(f"accessor {a} componentType {_show(ctype)} is not valid")
        atype = acc.get("type")
        if not isinstance(atype, str) or atype not in _NCOMP:
            raise FormatError(f"accessor {a} type {_show(atype)} is not valid")
        count = _int(acc.get("count"), f"accessor {a} count", lo=1)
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
            off = _int(acc.get("byteOffset", 0), f"accessor {a} byteOffset")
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
        sp = _dict(acc["sparse"], f"accessor {a} sparse")
        k = _int(sp.get("count"), f"accessor {a} sparse count", lo=1)
        if k > len(arr):
            raise FormatError(f"accessor {a}: sparse count {k} exceeds count {len(arr)}")
        ind = _dict(sp.get("indices"), f"accessor {a} sparse indices")
        val = _dict(sp.get("values"), f"accessor {a} sparse values")
        ict = ind.get("componentType")
        if ict not in (5121, 5123, 5125):
            raise FormatError(f"accessor {a}: sparse indices componentType {_show(ict)} is not valid")
        idt = _COMPONENTS[ict]
        raw, _ = self.view_bytes(ind.get("bufferView"))
        off = _int(ind.get("byteOffset", 0), f"accessor {a} sparse indices byteOffset")
        if off + k * idt.itemsize > len(raw):
            raise FormatError(f"accessor {a}: sparse indices are past the end of their bufferView")
        idx = np.frombuffer(raw, dtype=idt, count=k, offset=off).astype(np.int64)
        if np.any(idx >= len(arr)) or np.any(np.diff(idx) <= 0):
            raise FormatError(f"accessor {a}: sparse indices out of range or not increasing")
        raw, _ = self.view_bytes(val.get("bufferView"))
        off = _int(val.get("byteOffset", 0), f"accessor {a} sparse values byteOffset")
        if off + k * n * dt.itemsize > len(raw):
            raise FormatError(f"accessor {a}: sparse values are past the end of their bufferView")
        arr[idx] = np.frombuffer(raw, dtype=dt, count=k * n, offset=off).reshape(k, n)


def _load_uri(uri: str, base_dir, what: str) -> bytes:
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
        node = _dict(node, f"node {n}")
        ch = node.get("children", [])
        if not isinstance(ch, list):
            raise FormatError(f"node {n} children is not an array")
        for c in ch:
            c = _int(c, f"node {n} child", hi=N)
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


def _decompose(m16, what: str, warnings: list):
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
        m = _numbers(node["matrix"], 16, f"{what} matrix")
        if any(k in node for k in ("translation", "rotation", "scale")):
            warnings.append(f"{what} has both matrix and TRS; the matrix is used")
        return _decompose(m, what, warnings)
    t = _numbers(node["translation"], 3, f"{what} translation") if "translation" in node else np.zeros(3)
    s = _numbers(node["scale"], 3, f"{what} scale") if "scale" in node else np.ones(3)
    if "rotation" in node:
        r = _numbers(node["rotation"], 4, f"{what} rotation")[[3, 0, 1, 2]]
        nr = np.linalg.norm(r)
        if nr < ZERO_TOL:
            raise FormatError(f"{what} rotation is a zero quaternion")
        if abs(nr - 1) > UNIT_TOL:
            warnings.append(f"{what} rotation is not a unit quaternion (norm {nr:.6g}); normalised")
        r = r / nr
    else:
        r = qm.identity()
    return t, r, s


def _trs_matrix(t, q, s) -> np.ndarray:
    """The 4x4 matrix of ``x -> t + R(q) (s * x)`` (glTF's ``T * R * S``)."""
    m = np.eye(4)
    m[:3, :3] = qm.to_matrix(np.asarray(q, dtype=np.float64)) * np.asarray(s, dtype=np.float64)
    m[:3, 3] = t
    return m


def _local_matrix(node: dict, n: int, warnings: list) -> np.ndarray:
    """A node's local 4x4 matrix: its ``matrix`` (column-major; a projective last
    row is ignored with a warning) or ``T * R * S`` of its TRS."""
    if "matrix" not in node:
        return _trs_matrix(*_node_trs(node, n, warnings))
    m = _numbers(node["matrix"], 16, f"node {n} matrix").reshape(4, 4).T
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


def _node_name(node: dict, n: int) -> str:
    nm = node.get("name")
    return nm if isinstance(nm, str) and nm.strip() else f"node{n}"


def _unique_names(nodes: list, order: list) -> list:
    names, seen = [], set()
    for n in order:
        nm = _node_name(nodes[n], n)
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
        return _few([f"{i} {_show(a.get('name', '')) if isinstance(a, dict) else '?'}"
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
    samplers = _list(anim, "samplers", what)
    channels = _list(anim, "channels", what)
    if not channels:
        raise GeoanimError(f"{what} has no channels")
    out, seen, skipped = [], {}, []
    for c, ch in enumerate(channels):
        ch = _dict(ch, f"{what} channel {c}")
        s = _int(ch.get("sampler"), f"{what} channel {c} sampler", hi=len(samplers))
        tgt = _dict(ch.get("target"), f"{what} channel {c} target")
        path = tgt.get("path")
        if "node" not in tgt:
            skipped.append(f"channel {c} has no target node")
            continue
        node = _int(tgt.get("node"), f"{what} channel {c} target node", hi=nnodes)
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
        out.append((node, path, _dict(samplers[s], f"{what} sampler {s}"), s))
    if skipped:
        warnings.append(f"{what}: ignored {len(skipped)} channel(s): {_few(skipped, 3)}")
    return out


def _read_sampler(doc: _Doc, smp: dict, si: int, path: str, warnings: list, ai: int = 0):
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


def _evaluate(times, t, vals, a, b, interp, rotation: bool, snap: float = 0.0) -> np.ndarray:
    """Sampler value at ``times`` (clamped outside the keys).

    Query times within ``snap`` seconds of a key are moved onto the key, so that
    frames on the key grid reproduce the key values exactly (float32 key times
    are a few ulps off ``f / fps``).
    """
    K = len(t)
    T = len(times)
    if snap > 0 and K > 1:
        j = np.clip(np.searchsorted(t, times), 1, K - 1)
        j = np.where(np.abs(times - t[j - 1]) <= np.abs(times - t[j]), j - 1, j)
        times = np.where(np.abs(times - t[j]) <= snap, t[j], times)
    if K == 1:
        out = np.repeat(vals[:1], T, axis=0)
        return qm.normalize(out) if rotation else out
    if interp == "STEP":
        i = np.clip(np.searchsorted(t, times, side="right") - 1, 0, K - 1)
        return vals[i]
    i = np.clip(np.searchsorted(t, times, side="right") - 1, 0, K - 2)
    t0, t1 = t[i], t[i + 1]
    dt = t1 - t0
    u = np.where(dt > 0, (times - t0) / np.where(dt > 0, dt, 1.0), 1.0)
    u = np.clip(u, 0.0, 1.0)
    if interp == "LINEAR":
        if rotation:
            return qm.slerp(vals[i], vals[i + 1], u)
        return vals[i] + u[:, None] * (vals[i + 1] - vals[i])
    # CUBICSPLINE (glTF 2.0 spec, Appendix C): tangents scaled by the key interval
    u2, u3 = u * u, u * u * u
    h00 = 2 * u3 - 3 * u2 + 1
    h10 = u3 - 2 * u2 + u
    h01 = -2 * u3 + 3 * u2
    h11 = u3 - u2
    d = dt[:, None]
    out = (h00[:, None] * vals[i] + (h10[:, None] * d) * b[i]
           + h01[:, None] * vals[i + 1] + (h11[:, None] * d) * a[i + 1])
    if rotation:
        nr = np.linalg.norm(out, axis=1, keepdims=True)
        if np.any(nr < 1e-12):
            raise FormatError("CUBICSPLINE rotation passes through a zero quaternion")
        out = out / nr
    return out


def _check_fps(fps):
    try:
        fps = float(fps)
    except (TypeError, ValueError):
        raise GeoanimError(f"frame rate {fps!r} is not a number") from None
    if not (math.isfinite(fps) and fps > 0):
        raise GeoanimError(f"frame rate {fps!r} is not a positive number")
    return fps


def _key_grid(all_times: list):
    """(t0, t1, rate, n, m) for the union of the channels' key times: the coarsest grid
    ``t0 + k h`` holding every key (tolerance ``1e-3 h + 1e-6`` s), with
    ``h = (smallest key gap) / m``, ``m`` in 1..:data:`MAX_GRID_DIVISOR`, ``n = (t1 - t0) / h``
    steps; ``rate = 1 / h`` (snapped to an integer within 1e-4).  ``rate`` is None when
    there is no such grid at or below :data:`MAX_KEY_RATE` (or fewer than two key times)."""
    tt = np.concatenate(all_times)
    t0, t1 = float(tt.min()), float(tt.max())
    span = t1 - t0
    if span <= 1e-9:
        return t0, t1, None, 0, 0
    u = np.unique(tt)
    u = u[np.concatenate([[True], np.diff(u) > 1e-6])]
    if len(u) < 2:
        return t0, t1, None, 0, 0
    gap = float(np.min(np.diff(u)))
    for m in range(1, MAX_GRID_DIVISOR + 1):
        n = int(round(span * m / gap))
        if n <= 0 or n > MAX_FRAMES or n / span > MAX_KEY_RATE:
            break
        h = span / n
        tol = 1e-3 * h + 1e-6
        k = (u - t0) / h
        if np.max(np.abs(k - np.round(k))) * h <= tol:
            rate = n / span
            snapped = round(rate)
            if snapped > 0 and abs(rate - snapped) <= 1e-4 * rate:
                k = (u - t0) * snapped
                if np.max(np.abs(k - np.round(k))) / snapped <= tol:
                    rate = float(snapped)
            return t0, t1, rate, n, m
    return t0, t1, None, 0, 0


def _resampling_error(sampled, t0: float, rate: float, frames: int, height: float,
                      stop: bool = False):
    """(max rotation error in degrees, max translation error / ``height`` or scale
    error) of resampling the channels on the grid ``t0 + f / rate``, ``f < frames``:
    each sampler is evaluated at the grid times with its own interpolation, the grid
    values are interpolated back (slerp / lerp, as the written LINEAR samplers do) at
    the sampler's key times (and, for CUBICSPLINE, the midpoints between keys) and
    compared with the sampler there.  ``stop``: return as soon as a bound is exceeded."""
    times = t0 + np.arange(frames) / rate
    snap = 1e-3 / rate + 1e-7
    rot_err = rel_err = 0.0
    seen = set()
    for _, p, smp in sampled:
        if id(smp) in seen:
            continue
        seen.add(id(smp))
        t, vals, a, b, interp = smp
        rotation = p == "rotation"
        grid = _evaluate(times, t, vals, a, b, interp, rotation, snap=snap)
        probe = t
        if interp == "CUBICSPLINE" and len(t) > 1:
            probe = np.sort(np.concatenate([t, 0.5 * (t[1:] + t[:-1])]))
        ref = _evaluate(probe, t, vals, a, b, interp, rotation)
        u = (probe - t0) * rate
        u = np.where(np.abs(u - np.round(u)) <= 1e-6, np.round(u), u)
        if frames == 1:
            back = grid[np.zeros(len(probe), dtype=np.int64)]
        else:
            i = np.clip(np.floor(u).astype(np.int64), 0, frames - 2)
            w = np.clip(u - i, 0.0, 1.0)
            if rotation:
                back = qm.slerp(grid[i], grid[i + 1], w)
            else:
                back = grid[i] + w[:, None] * (grid[i + 1] - grid[i])
        if rotation:
            rot_err = max(rot_err, float(np.degrees(np.max(qm.angle(ref, back)))))
        elif p == "translation":
            rel_err = max(rel_err, float(np.max(np.linalg.norm(ref - back, axis=1))) / height)
        else:
            rel_err = max(rel_err, float(np.max(np.abs(ref - back))))
        if stop and (rot_err > RESAMPLE_MAX_ROT_DEG or rel_err > RESAMPLE_MAX_REL):
            break
    return rot_err, rel_err


def _resampled_frames(span: float, rate: float) -> int:
    """Frames of a grid from 0 covering ``span``: a last key within 1e-3 frame of a frame
    (float32 times) ends there, as :func:`_evaluate` snaps it."""
    return int(math.ceil(span * rate - 1e-3)) + 1 if span > 1e-9 else 1


def _choose_grid(sampled, fps, height: float):
    """(t0, rate, frames, keys on one grid, info) of the clip's frame grid.

    The clip starts at the earliest key ``t0`` (frame 0; negative times allowed).
    1. ``fps`` given: that rate.
    2. Every key on one grid whose step is the smallest key gap (``m = 1`` in
       :func:`_key_grid`): the key rate; with a CUBICSPLINE sampler (not linear between
       keys) the smallest integer multiple of it that is at least :data:`DEFAULT_FPS`.
       STEP samplers change only at keys, so they are exact on the key grid.
    3. Otherwise the coarsest of :data:`RESAMPLE_RATES` (below the keys' own finer
       grid, when they have one) whose resampling error (:func:`_resampling_error`)
       is within :data:`RESAMPLE_MAX_ROT_DEG` and :data:`RESAMPLE_MAX_REL`; if none is,
       the keys' own grid when they have one at or below the last rate (error 0),
       else the last rate (the cap), whatever its error.

    ``info`` (``clip.extra["gltf_time_grid"]``): ``mode`` ``"keys"`` / ``"resampled"`` /
    ``"fps"`` / ``"single"``, ``fps``, ``key_grid_fps`` (the keys' grid or None),
    ``max_rot_deg`` and ``max_rel`` (resampling error), ``bound_rot_deg``, ``bound_rel``.
    """
    t0, t1, key_rate, n, m = _key_grid([s[2][0] for s in sampled])
    span = t1 - t0
    dense = any(s[2][4] == "CUBICSPLINE" for s in sampled)
    h = height if height > 0 else 1.0
    info = {"key_grid_fps": key_rate, "bound_rot_deg": RESAMPLE_MAX_ROT_DEG,
            "bound_rel": RESAMPLE_MAX_REL}

    def on_key_grid():
        mult = max(1, int(math.ceil(DEFAULT_FPS / key_rate - 1e-9))) if dense else 1
        info.update(mode="keys", fps=key_rate * mult, max_rot_deg=0.0, max_rel=0.0)
        return t0, key_rate * mult, n * mult + 1, True, info

    if fps is not None:
        fps = _check_fps(fps)
        F = _resampled_frames(span, fps)
        if F <= MAX_FRAMES and F * len(sampled) <= MAX_SAMPLES:
            e_rot, e_rel = _resampling_error(sampled, t0, fps, F, h)
        else:
            e_rot = e_rel = None
        info.update(mode="fps", fps=fps, max_rot_deg=e_rot, max_rel=e_rel)
        return t0, fps, F, key_rate is not None, info
    if span <= 1e-9:
        info.update(mode="single", fps=DEFAULT_FPS, max_rot_deg=0.0, max_rel=0.0)
        return t0, DEFAULT_FPS, 1, False, info
    if key_rate is not None and m == 1:
        return on_key_grid()
    cands = [r for r in RESAMPLE_RATES if key_rate is None or r < key_rate * (1 - 1e-9)]
    last = None
    for r in cands:
        F = _resampled_frames(span, r)
        if F > MAX_FRAMES or F * len(sampled) > MAX_SAMPLES:   # too long: the caller refuses
            info.update(mode="resampled", fps=r, max_rot_deg=None, max_rel=None)
            return t0, r, F, key_rate is not None, info
        e_rot, e_rel = _resampling_error(sampled, t0, r, F, h, stop=True)
        last = (r, F)
        if e_rot <= RESAMPLE_MAX_ROT_DEG and e_rel <= RESAMPLE_MAX_REL:
            info.update(mode="resampled", fps=r, max_rot_deg=e_rot, max_rel=e_rel)
            return t0, r, F, key_rate is not None, info
    if key_rate is not None and key_rate <= RESAMPLE_RATES[-1] * (1 + 1e-9):
        return on_key_grid()
    r = RESAMPLE_RATES[-1]
    if last is None or last[0] != r:
        last = (r, _resampled_frames(span, r))
        if last[1] > MAX_FRAMES or last[1] * len(sampled) > MAX_SAMPLES:
            info.update(mode="resampled", fps=r, max_rot_deg=None, max_rel=None)
            return t0, r, last[1], key_rate is not None, info
    e_rot, e_rel = _resampling_error(sampled, t0, r, last[1], h)
    info.update(mode="resampled", fps=r, max_rot_deg=e_rot, max_rel=e_rel)
    return t0, r, last[1], key_rate is not None, info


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
        resampling bound (see :func:`_choose_grid`; ``clip.extra["gltf_time_grid"]``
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
        _flush(warnings, path)
        raise
    except (RecursionError, MemoryError) as e:
        _flush(warnings, path)
        raise FormatError(f"glTF too large or deeply nested ({type(e).__name__})") from None
    _flush(warnings, path)
    return clip


def _flush(warnings, path):
    seen = set()
    for w in warnings:
        if w not in seen:
            seen.add(w)
            warn(w, path)


def _read(data, animation, fps, base_dir, warnings) -> Clip:
    j, bin_chunk = _parse_container(data, warnings)
    doc = _Doc(j, bin_chunk, base_dir, warnings)
    nodes = _list(j, "nodes", "glTF")
    anims = _list(j, "animations", "glTF")
    ai = _pick_animation(anims, animation)
    anim = _dict(anims[ai], f"animation {ai}")
    parent = _node_parents(nodes)
    channels = _parse_channels(anim, ai, len(nodes), warnings)
    anim_name = anim.get("name") if isinstance(anim.get("name"), str) else ""
    label = f"animation {ai}" + (f" {anim_name!r}" if anim_name else "")
    if not channels:
        raise GeoanimError(f"{label} has no translation, rotation or scale channels")
    animated = {n for n, *_ in channels}

    # --- which nodes form the skeleton -------------------------------------
    skins = _list(j, "skins", "glTF")
    skin_index = None
    if skins:
        counts = []
        for s, sk in enumerate(skins):
            sk = _dict(sk, f"skin {s}")
            jl = _list(sk, "joints", f"skin {s}")
            js = {_int(x, f"skin {s} joint", hi=len(nodes)) for x in jl}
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
                        f"(nodes {_few(outside)})")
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
    t0, rate, F, uniform, grid_info = _choose_grid(sampled, fps, skeleton.height())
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
        val = _evaluate(times, t, vals, a, b, interp, p == "rotation", snap=1e-3 / rate + 1e-7)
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
        j, _ = _parse_container(data, [])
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

class _Blob:
    """Binary buffer under construction (4-byte aligned views)."""

    def __init__(self):
        self.parts = []
        self.size = 0
        self.views = []

    def add_view(self, raw: bytes, **fields) -> int:
        pad = -self.size % 4
        if pad:
            self.parts.append(b"\x00" * pad)
            self.size += pad
        bv = {"buffer": 0, "byteOffset": self.size, "byteLength": len(raw)}
        bv.update({k: v for k, v in fields.items() if v is not None})
        if bv["byteOffset"] == 0:
            del bv["byteOffset"]
        self.parts.append(bytes(raw))
        self.size += len(raw)
        self.views.append(bv)
        return len(self.views) - 1

    def data(self) -> bytes:
        raw = b"".join(self.parts)
        return raw + b"\x00" * (-len(raw) % 4)


def _obj_dict(obj) -> dict:
    """A pygltflib dataclass as a plain JSON dict without empty / None fields."""
    return pygltflib.delete_empty_keys(pygltflib.gltf_asdict(obj))


def _needs_track(clip: Clip):
    """Per joint: write rotation / translation / scale channels?"""
    sk = clip.skeleton
    rot = np.array(clip.animated_rotation, dtype=bool)
    d = qm.angle(clip.rotations, sk.rest_rotations[None])
    rot |= np.max(d, axis=0) > 1e-9 if clip.frames else False
    tra = np.array(clip.animated_translation, dtype=bool)
    tra |= np.max(np.abs(clip.translations - sk.offsets[None]), axis=(0, 2)) > 1e-9
    if clip.scales is not None:
        sca = np.array(clip.animated_scale, dtype=bool)
        sca |= np.max(np.abs(clip.scales - sk.rest_scales[None]), axis=(0, 2)) > 1e-9
    else:
        sca = np.zeros(sk.joints, dtype=bool)
        # scales None means all ones: a joint whose rest scale is not one needs a track
        sca |= np.max(np.abs(sk.rest_scales - 1.0), axis=1) > 1e-9
    if not (rot.any() or tra.any() or sca.any()):
        rot[0] = True  # an animation needs at least one channel
    return rot, tra, sca


def _animation_data(clip: Clip, targets, blob: _Blob, accessors: list, time_offset: float) -> dict:
    """Append the clip's samplers to ``blob`` / ``accessors``; returns the animation dict.

    ``targets``: node index per joint (None: joint not written).
    """
    F = clip.frames
    times = (np.arange(F, dtype=np.float64) / clip.fps + time_offset).astype(np.float32)
    if F > 1 and np.any(np.diff(times) <= 0):
        raise GeoanimError(f"frame times are not strictly increasing in float32 "
                           f"({F} frames at {clip.fps:g} fps, offset {time_offset:g} s)")

    def add_accessor(arr: np.ndarray, atype: str, minmax: bool) -> int:
        # --- issue 7 (helper "robustness"): values beyond float32 would be written as inf
        with np.errstate(over="ignore"):
            arr = np.ascontiguousarray(arr, dtype="<f4")
        if not np.all(np.isfinite(arr)):
            raise GeoanimError("cannot write glTF: a value exceeds the float32 range (|x| > 3.4e38)")
        # --- end issue 7
        v = blob.add_view(arr.tobytes())
        acc = pygltflib.Accessor(bufferView=v, byteOffset=None, componentType=pygltflib.FLOAT,
                                 normalized=None, count=int(arr.shape[0]), type=atype)
        if minmax:
            flat = arr.reshape(arr.shape[0], -1)
            acc.min = [float(x) for x in flat.min(axis=0)]
            acc.max = [float(x) for x in flat.max(axis=0)]
        accessors.append(_obj_dict(acc))
        return len(accessors) - 1

    t_acc = add_accessor(times[:, None], pygltflib.SCALAR, True)
    rot, tra, sca = _needs_track(clip)
    scales = clip.scales_or_ones()
    samplers, channels = [], []
    for j in range(clip.joints):
        node = targets[j]
        if node is None:
            continue
        for path, need in (("translation", tra[j]), ("rotation", rot[j]), ("scale", sca[j])):
            if not need:
                continue
            if path == "rotation":
                q = qm.make_continuous(qm.normalize(clip.rotations[:, j]), axis=0)
                vals = q[:, [1, 2, 3, 0]].astype(np.float32)
                vals = vals / np.linalg.norm(vals.astype(np.float64), axis=1, keepdims=True)
                out = add_accessor(vals, pygltflib.VEC4, False)
            elif path == "translation":
                out = add_accessor(clip.translations[:, j], pygltflib.VEC3, False)
            else:
                out = add_accessor(scales[:, j], pygltflib.VEC3, False)
            samplers.append(_obj_dict(pygltflib.AnimationSampler(input=t_acc, output=out,
                                                                 interpolation=pygltflib.ANIM_LINEAR)))
            channels.append(_obj_dict(pygltflib.AnimationChannel(
                sampler=len(samplers) - 1,
                target=pygltflib.AnimationChannelTarget(node=int(node), path=path))))
    if not channels:
        raise GeoanimError("nothing to write: no joint of the clip maps to a node")
    anim = {"channels": channels, "samplers": samplers}
    if clip.name:
        anim["name"] = clip.name
    return anim


def _trs_fields(t, q, s) -> dict:
    out = {}
    if np.any(t != 0):
        out["translation"] = [float(x) for x in t]
    q = qm.normalize(q)
    if q[0] < 0:
        q = -q
    if np.max(np.abs(q - [1, 0, 0, 0])) > 0:
        out["rotation"] = [float(x) for x in q[[1, 2, 3, 0]]]
    if np.any(s != 1):
        out["scale"] = [float(x) for x in s]
    return out


def _finish(doc: dict, blob: bytes, binary: bool) -> bytes:
    """Serialise ``doc`` with ``blob`` as its single buffer (GLB or embedded .gltf)."""
    if blob:
        buf = {"byteLength": len(blob)}
        if not binary:
            buf["uri"] = "data:application/octet-stream;base64," + base64.b64encode(blob).decode("ascii")
        doc["buffers"] = [buf]
    else:
        doc.pop("buffers", None)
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


def _asset() -> dict:
    return {"generator": f"geoanim {__version__}", "version": "2.0"}


def write_gltf(clip: Clip, binary: bool = True, base: str | None = None) -> bytes:
    """Serialise ``clip`` as GLB (``binary``) or glTF JSON with an embedded buffer.

    Parameters
    ----------
    clip : Clip
        The animation.  Rotations are written as float32 ``(x, y, z, w)``,
        normalised and hemisphere-continuous; times as float32 ``f / fps``
        (plus ``clip.extra["gltf_time_offset"]``, the source's first key time, when it is not negative).
    binary : bool
        ``True``: a ``.glb``; ``False``: a ``.gltf`` whose buffer is a base64
        ``data:`` URI, so the output is one self-contained file.
    base : str, optional
        Path of a glTF/GLB model.  The clip's animation is written into a copy
        of it (meshes, skins, materials, textures and the other animations are
        kept).  Without a base, a skeleton-only glTF is written: one node per
        joint with its rest TRS, a scene, and the animation; the roots are
        the children of a static parent node carrying
        ``clip.extra["gltf_root_parent"]`` when the clip has one.

    Returns
    -------
    bytes
        Deterministic output (sorted JSON keys, no timestamps).
    """
    if clip.frames < 1:
        raise GeoanimError("cannot write glTF: the clip has no frames")
    for what, arr in (("rotations", clip.rotations), ("translations", clip.translations),
                      ("scales", clip.scales), ("rest offsets", clip.skeleton.offsets),
                      ("rest rotations", clip.skeleton.rest_rotations),
                      ("rest scales", clip.skeleton.rest_scales)):
        if arr is not None and not np.all(np.isfinite(arr)):
            raise GeoanimError(f"cannot write glTF: the clip's {what} contain NaN or infinite values")
    if base is None:
        return _write_skeleton(clip, binary)
    return _write_into_base(clip, binary, base)


def _parent_chain(m: np.ndarray, name: str) -> list:
    """Nodes (outermost first) whose product is the 4x4 affine ``m``: one TRS node
    when ``m`` decomposes exactly (1e-12 relative), one ``matrix`` node when it
    decomposes within 1e-6 (float32 noise, accepted by the glTF validator), else
    (shear) two TRS nodes from the SVD ``m[:3, :3] = U diag(s) V^T``: translation,
    rotation U and scale s, then rotation V^T.  The innermost node has ``name``."""
    size = max(1.0, float(np.max(np.abs(m))))
    t, q, s = _decompose(m.T.reshape(16), "root parent", [])
    s = np.where(np.abs(s - 1) <= 1e-12, 1.0, s)      # e.g. norms 1 + 1e-15 of float32 cos(90°) columns
    err = np.max(np.abs(_trs_matrix(t, q, s) - m)) / size
    if err <= 1e-12:
        chain = [_trs_fields(t, q, s)]
    elif err <= 1e-6:
        chain = [{"matrix": [float(x) for x in m.T.reshape(16)]}]
    else:
        u, sv, vt = np.linalg.svd(m[:3, :3])
        if np.linalg.det(u) < 0:
            u[:, 2], sv[2] = -u[:, 2], -sv[2]
        if np.linalg.det(vt) < 0:
            vt[2], sv[2] = -vt[2], -sv[2]
        chain = [_trs_fields(m[:3, 3], qm.from_matrix(u), sv),
                 _trs_fields(np.zeros(3), qm.from_matrix(vt), np.ones(3))]
    if name:
        chain[-1]["name"] = name
    return chain


def _write_skeleton(clip: Clip, binary: bool) -> bytes:
    sk = clip.skeleton
    nodes = []
    for j in range(sk.joints):
        node = {"name": sk.names[j]}
        node.update(_trs_fields(sk.offsets[j], sk.rest_rotations[j], sk.rest_scales[j]))
        kids = sk.children(j)
        if kids:
            node["children"] = kids
        nodes.append(node)
    roots = [j for j in range(sk.joints) if sk.parents[j] < 0]
    scene_roots = roots
    m, name = root_parent(clip)
    if m is not None:
        # the static transform the source had above the skeleton, as parent node(s) after the joints
        chain = _parent_chain(m, name)
        for k, node in enumerate(chain):
            node["children"] = [len(nodes) + k + 1] if k + 1 < len(chain) else roots
        scene_roots = [len(nodes)]
        nodes.extend(chain)
    blob = _Blob()
    accessors: list = []
    anim = _animation_data(clip, list(range(sk.joints)), blob, accessors, _time_offset(clip))
    doc = {
        "asset": _asset(),
        "scene": 0,
        "scenes": [_obj_dict(pygltflib.Scene(nodes=scene_roots))],
        "nodes": nodes,
        "animations": [anim],
        "accessors": accessors,
        "bufferViews": blob.views,
    }
    if len(roots) == 1:
        # a skin lists every joint, so that reading the file back keeps the joints
        # without tracks (a skin's joints need one common root)
        doc["skins"] = [_obj_dict(pygltflib.Skin(joints=list(range(sk.joints)), skeleton=roots[0],
                                                 name="geoanim"))]
    return _finish(doc, blob.data(), binary)


def _doc_extensions(doc: dict) -> set:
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


def _seq(v) -> list:
    return v if isinstance(v, list) else []


def _dicts(v) -> list:
    return [x for x in _seq(v) if isinstance(x, dict)]


def _accessor_refs(doc: dict, skip_anim: int | None):
    """Yield (container, key) pairs holding accessor indices (core glTF + EXT_mesh_gpu_instancing)."""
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
    for a, anim in enumerate(_seq(doc.get("animations"))):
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


def _view_refs(doc: dict):
    """Yield (container, key) pairs holding bufferView indices (core glTF)."""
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


def _image_mime(raw: bytes, uri: str):
    if raw.startswith(b"\x89PNG"):
        return "image/png"
    if raw.startswith(b"\xff\xd8"):
        return "image/jpeg"
    if raw[:4] == b"RIFF" and raw[8:12] == b"WEBP":
        return "image/webp"
    if raw.startswith(b"\xabKTX 20"):
        return "image/ktx2"
    return None


def _map_joints(clip: Clip, doc: dict, nodes: list, need) -> list:
    """Node index per joint (None for joints without tracks that have no node)."""
    sk = clip.skeleton
    N = len(nodes)
    gl = sk.gltf_nodes
    if gl is not None and len(gl) == sk.joints and all(_is_int(n) and 0 <= n < N for n in gl):
        # same model?  node names must agree with the joint names (modulo the .index suffix)
        def agrees(j):
            nm = _node_name(nodes[gl[j]], gl[j])
            return sk.names[j] == nm or sk.names[j].startswith(nm + ".")
        if all(agrees(j) for j in range(sk.joints)):
            return [int(n) for n in gl]
    by_name = {}
    for n, node in enumerate(nodes):
        by_name.setdefault(_node_name(node, n), n)
    out, missing = [], []
    for j, nm in enumerate(sk.names):
        n = by_name.get(nm)
        if n is None and need[j]:
            missing.append(nm)
        out.append(n)
    if missing:
        raise GeoanimError(f"{len(missing)} joint(s) of the clip have no node of the same name in the "
                           f"base model: {_few([repr(m) for m in missing])}")
    return out


def _check_targets(clip: Clip, targets: list, need) -> None:
    seen = {}
    for j, n in enumerate(targets):
        if n is None or not need[j]:
            continue
        if n in seen:
            raise GeoanimError(f"joints {clip.skeleton.names[seen[n]]!r} and {clip.skeleton.names[j]!r} "
                               f"both map to node {n} of the base model")
        seen[n] = j


def _time_offset(clip: Clip) -> float:
    """The source's start time (``clip.extra["gltf_time_offset"]``), 0 when absent or invalid."""
    v = clip.extra.get("gltf_time_offset", 0.0) if isinstance(clip.extra, dict) else 0.0
    try:
        v = float(v)
    except (TypeError, ValueError):
        return 0.0
    if math.isfinite(v) and v < 0:
        warn(f"the source's keys started at {v:.6g} s; glTF key times must not be negative, "
             "so the animation is written from 0 s")
    return v if math.isfinite(v) and v >= 0 else 0.0


def _write_into_base(clip: Clip, binary: bool, base: str) -> bytes:
    from .fileio import read_bytes
    base_data = read_bytes(base)
    warnings: list = []
    try:
        j, bin_chunk = _parse_container(base_data, warnings)
        return _merge(clip, j, bin_chunk, os.path.dirname(os.path.abspath(base)), binary, warnings, base)
    except GeoanimError as e:
        raise e.with_path(base)
    except (RecursionError, MemoryError) as e:
        raise FormatError(f"base model too large or deeply nested ({type(e).__name__})", base) from None
    finally:
        _flush(warnings, base)


def _uncovered_channels(anim, joint_nodes: set, nnodes: int, naccessors: int):
    """``(channels, samplers)`` of ``anim`` that a clip writing TRS channels on
    ``joint_nodes`` does not replace: channels on other nodes and ``weights``
    channels, each with a valid sampler (input and output accessors in range) and
    target node (in range, or none); ``channel["sampler"]`` indexes the returned
    samplers (the sampler dicts are the document's own).  Malformed ones are left out."""
    if not isinstance(anim, dict):
        return [], []
    smps = _seq(anim.get("samplers"))
    chans, out = [], []
    index = {}
    for ch in _dicts(anim.get("channels")):
        tg = ch.get("target")
        si = ch.get("sampler")
        if not isinstance(tg, dict) or not _is_int(si) or not 0 <= si < len(smps) \
                or not isinstance(smps[si], dict):
            continue
        node = tg.get("node")
        if node is not None and not (_is_int(node) and 0 <= node < nnodes):
            continue
        if not all(_is_int(smps[si].get(k)) and 0 <= smps[si][k] < naccessors
                   for k in ("input", "output")):
            continue
        if tg.get("node") in joint_nodes and tg.get("path") in ("translation", "rotation", "scale"):
            continue
        if si not in index:
            index[si] = len(out)
            out.append(smps[si])
        chans.append(dict(ch, sampler=index[si]))
    return chans, out


def _merge(clip, j, bin_chunk, base_dir, binary, warnings, base) -> bytes:
    doc = json.loads(json.dumps(j))  # private deep copy
    src = _Doc(doc, bin_chunk, base_dir, warnings)
    nodes = _list(doc, "nodes", "glTF")
    for n, node in enumerate(nodes):
        _dict(node, f"node {n}")
    anims = _list(doc, "animations", "glTF")
    for key in ("accessors", "bufferViews", "images", "animations", "meshes", "skins"):
        for i, obj in enumerate(_list(doc, key, "glTF")):
            _dict(obj, f"{key}[{i}]")

    # which animation to replace: the one of the clip's name (the source's own index when
    # several share that name), else the source's index, else none (appended)
    target = None
    idx = clip.extra.get("gltf_animation_index") if isinstance(clip.extra, dict) else None
    if clip.name:
        same = [i for i, a in enumerate(anims) if isinstance(a, dict) and a.get("name") == clip.name]
        if same:
            target = idx if _is_int(idx) and idx in same else same[0]
    if target is None and _is_int(idx) and 0 <= idx < len(anims):
        target = idx

    rot, tra, sca = _needs_track(clip)
    need = rot | tra | sca
    targets = _map_joints(clip, doc, nodes, need)
    _check_targets(clip, targets, need)
    # channels of the replaced animation that the clip does not cover (morph weights, nodes
    # that are not joints of the clip) are kept with their samplers
    keep_ch, keep_smp = _uncovered_channels(anims[target] if target is not None else None,
                                           {n for n in targets if n is not None}, len(nodes),
                                           len(_list(doc, "accessors", "glTF")))

    # accessors used only by the replaced animation are dropped (when safe)
    exts = _doc_extensions(doc)
    safe = all(e.startswith(_SAFE_EXTENSION_PREFIXES) for e in exts)
    accessors = _list(doc, "accessors", "glTF")
    nviews = len(_list(doc, "bufferViews", "glTF"))
    for c, k in _accessor_refs(doc, target):
        _int(c[k], f"accessor reference {k!r}", hi=len(accessors))
    for c, k in _view_refs(doc):
        _int(c[k], "bufferView reference", hi=nviews)
    drop = set()
    if target is not None and safe:
        old = set()
        for smp in _dicts(anims[target].get("samplers")):
            for k in ("input", "output"):
                if _is_int(smp.get(k)) and 0 <= smp[k] < len(accessors):
                    old.add(smp[k])
        used = {c[k] for c, k in _accessor_refs(doc, target) if _is_int(c[k])}
        used |= {smp[k] for smp in keep_smp for k in ("input", "output") if _is_int(smp.get(k))}
        drop = old - used
    if drop:
        remap = {}
        kept = []
        for i, acc in enumerate(accessors):
            if i not in drop:
                remap[i] = len(kept)
                kept.append(acc)
        for c, k in list(_accessor_refs(doc, target)) + [(smp, k) for smp in keep_smp
                                                          for k in ("input", "output") if k in smp]:
            if _is_int(c[k]) and c[k] in remap:
                c[k] = remap[c[k]]
        accessors = kept
    doc["accessors"] = accessors

    # rebuild the binary buffer: every kept view, copied compactly into buffer 0
    views = _list(doc, "bufferViews", "glTF")
    used_views = {c[k] for c, k in _view_refs(doc) if _is_int(c[k])}
    keep_views = [v for v in range(len(views)) if (v in used_views or not safe)]
    blob = _Blob()
    vmap = {}
    for v in keep_views:
        raw, _ = src.view_bytes(v)
        old = views[v]
        fields = {k: old[k] for k in old if k not in ("buffer", "byteOffset", "byteLength")}
        vmap[v] = blob.add_view(raw, **fields)
    for c, k in list(_view_refs(doc)):
        if _is_int(c[k]) and c[k] in vmap:
            c[k] = vmap[c[k]]
    # external images go into the buffer so that the output is one file
    for i, img in enumerate(doc.get("images", []) or []):
        if not isinstance(img, dict) or not isinstance(img.get("uri"), str):
            continue
        uri = img["uri"]
        if uri.startswith("data:"):
            continue
        try:
            raw = _load_uri(uri, base_dir, f"image {i}")
        except GeoanimError as e:
            warnings.append(f"image {i} kept as a reference to {uri!r}: {e.message}")
            continue
        mime = img.get("mimeType") or _image_mime(raw, uri)
        if mime is None:
            warnings.append(f"image {i} kept as a reference to {uri!r} (unknown image type)")
            continue
        img["bufferView"] = blob.add_view(raw)
        img["mimeType"] = mime
        del img["uri"]

    # the new animation
    anim = _animation_data(clip, targets, blob, accessors, _time_offset(clip))
    new_channels = list(anim["channels"])
    first = len(anim["samplers"])
    anim["samplers"] += keep_smp
    anim["channels"] += [dict(ch, sampler=first + ch["sampler"]) for ch in keep_ch]
    for ch in new_channels:
        node = nodes[ch["target"]["node"]]
        if "matrix" in node:
            t, q, s = _decompose(_numbers(node["matrix"], 16, "node matrix"),
                                 f"node {ch['target']['node']}", warnings)
            del node["matrix"]
            node.update(_trs_fields(t, q, s))
    if target is not None:
        old = anims[target]
        if isinstance(old.get("name"), str) and old["name"] and not clip.name:
            anim["name"] = old["name"]
        for k in ("extras",):
            if k in old:
                anim[k] = old[k]
        anims[target] = anim
    else:
        anims.append(anim)
    doc["animations"] = anims
    doc["bufferViews"] = blob.views
    if not doc["bufferViews"]:
        del doc["bufferViews"]
    asset = dict(doc.get("asset", {}))
    asset["generator"] = f"geoanim {__version__}"
    doc["asset"] = asset
    return _finish(doc, blob.data(), binary)
