"""Format detection and dispatch: read any supported file into a Clip, write a Clip.

Formats are recognised by content, not by name (so standard input works):
``.geoanim`` by its magic, GLB by ``glTF`` magic, glTF JSON by a leading ``{``,
BVH by ``HIERARCHY``.  Output formats are chosen by the output's extension
(``.bvh``, ``.gltf``, ``.glb``), or explicitly.
"""

from __future__ import annotations

import os

from .errors import GeoanimError
from .fileio import read_bytes

__all__ = ["detect", "read_clip", "write_clip", "output_format"]

GEOANIM_MAGIC = b"GEOANIM\x00"


def detect(data: bytes) -> str:
    """``"geoanim"``, ``"glb"``, ``"gltf"`` or ``"bvh"``; raises GeoanimError otherwise."""
    if data.startswith(GEOANIM_MAGIC):
        return "geoanim"
    if data.startswith(b"glTF"):
        return "glb"
    head = data[:4096].lstrip(b"\xef\xbb\xbf \t\r\n")
    if head.startswith(b"{"):
        return "gltf"
    if head[:9].upper() == b"HIERARCHY":
        return "bvh"
    if not data.strip():
        raise GeoanimError("empty file")
    raise GeoanimError("not a BVH, glTF, GLB or .geoanim file")


def read_clip(path: str, *, animation=None, fps: float | None = None, data: bytes | None = None):
    """Read ``path`` (``-`` for stdin) into a :class:`~geoanim.clip.Clip`.

    ``animation`` (name or index) and ``fps`` apply to glTF; a ``.geoanim``
    container is decoded at its source rate (or ``fps``).
    """
    if data is None:
        data = read_bytes(path)
    try:
        kind = detect(data)
        if kind == "bvh":
            from .bvh import read_bvh
            return read_bvh(data, path)
        if kind in ("gltf", "glb"):
            from .gltf import read_gltf
            base_dir = os.path.dirname(os.path.abspath(path)) if path != "-" else os.getcwd()
            return read_gltf(data, path, animation=animation, fps=fps, base_dir=base_dir)
        from .codec import decode_bytes
        return decode_bytes(data, path, fps=fps)
    except GeoanimError as e:
        raise e.with_path(path)


def animation_bytes(data: bytes, clip) -> int | None:
    """Bytes of the source file's animation data, which compression ratios divide:
    glTF/GLB: the animation accessors' bytes (:func:`geoanim.gltf.animation_data_bytes`);
    BVH: the MOTION section (from the ``MOTION`` keyword to the end of the file);
    None for other inputs."""
    import re
    kind = detect(data)
    if kind in ("gltf", "glb"):
        from .gltf import animation_data_bytes
        return animation_data_bytes(data, clip)
    if kind == "bvh":
        m = re.search(rb"(?im)^[ \t]*MOTION\b", data)
        return len(data) - m.start() if m else None
    return None


def output_format(path: str, explicit: str | None = None) -> str:
    """The output format for ``path``: ``bvh``, ``gltf`` or ``glb``."""
    if explicit:
        fmt = explicit.lower().lstrip(".")
    else:
        fmt = os.path.splitext(path)[1].lower().lstrip(".")
    if fmt not in ("bvh", "gltf", "glb"):
        raise GeoanimError("cannot tell the output format: use a .bvh, .gltf or .glb name"
                           " (or --format)", path)
    return fmt


def write_clip(clip, fmt: str, *, base: str | None = None) -> bytes:
    """Serialise ``clip`` as ``fmt`` (``bvh``, ``gltf``, ``glb``); returns the bytes.

    ``base`` is a glTF/GLB model whose meshes, skins and materials are kept,
    with the clip's animation written into it.
    """
    if fmt == "bvh":
        from .bvh import write_bvh
        return write_bvh(clip)
    from .gltf import write_gltf
    return write_gltf(clip, binary=(fmt == "glb"), base=base)
