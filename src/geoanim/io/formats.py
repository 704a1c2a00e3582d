"""Format detection and dispatch: read any supported file into a Clip, write a Clip.

Formats are recognised by content, not by name (so standard input works):
``.geoanim`` by its magic, GLB by ``glTF`` magic, glTF JSON by a leading ``{``,
BVH by ``HIERARCHY``.  Output formats are chosen by the output's extension
(``.bvh``, ``.gltf``, ``.glb``), or explicitly.
"""

from __future__ import annotations

import json
import os
import struct

from ..errors import FormatError, GeoanimError
from ..fileio import read_bytes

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
        from ..decode import decode_bytes
        return decode_bytes(data, path, fps=fps)
    except GeoanimError as e:
        raise e.with_path(path)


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
    from .gltf_write import write_gltf
    return write_gltf(clip, binary=(fmt == "glb"), base=base)


def channel_record(clip) -> tuple[dict, list]:
    sk = clip.skeleton
    counts = {"rotation": int(clip.animated_rotation.sum()),
              "translation": int(clip.animated_translation.sum()),
              "scale": int(clip.animated_scale.sum())}
    per = []
    for j, name in enumerate(sk.names):
        ch = [c for c, flags in (("rotation", clip.animated_rotation),
                                  ("translation", clip.animated_translation),
                                  ("scale", clip.animated_scale)) if flags[j]]
        rec = {"name": name, "parent": (sk.names[sk.parents[j]] if sk.parents[j] >= 0 else None),
               "channels": ch}
        if sk.bvh_channels is not None and sk.bvh_channels[j] is not None:
            rec["bvh_channels"] = list(sk.bvh_channels[j])
        per.append(rec)
    return counts, per


def info_record(path: str, animation, fps) -> dict:
    """The ``geoanim info`` record of one file: format, size, joints, frames, channels,
    glTF animations, the container's summary."""
    data = read_bytes(path)
    try:
        kind = detect(data)
    except GeoanimError as e:
        raise e.with_path(path)
    rec = {"file": path, "format": kind, "bytes": len(data)}
    if kind in ("gltf", "glb"):
        anims = animation_summaries(gltf_document(data, path))
        rec["animations"] = anims
        if not anims:
            doc = gltf_document(data, path)
            joints = sorted({j for s in (doc.get("skins") or []) if isinstance(s, dict)
                             for j in (s.get("joints") or []) if isinstance(j, int)})
            rec.update(joints=len(joints), frames=0, fps=None, duration_s=0.0, animation=None,
                       channels={"rotation": 0, "translation": 0, "scale": 0}, joint_list=[])
            return rec
    if kind == "geoanim":
        from ..decode import container_info
        from .multi import is_multi, multi_info, pick
        if is_multi(data):                  # several animations: list them, describe one
            try:
                rec.update(multi_info(data, path))
                data = pick(data, path, animation if animation is not None else 0)
            except GeoanimError as e:
                raise e.with_path(path)
        try:
            cinfo = container_info(data, path)
        except GeoanimError as e:
            raise e.with_path(path)
    clip = read_clip(path, animation=animation, fps=fps, data=data)
    counts, per = channel_record(clip)
    rec.update(joints=clip.joints, frames=clip.frames, fps=float(clip.fps),
               duration_s=max(0.0, float(clip.duration)), channels=counts, joint_list=per)
    above = root_parent_record(clip)
    if above is not None:
        rec["root_parent"] = above
    if kind in ("gltf", "glb"):
        rec["animation"] = clip.name
        ex = clip.extra if isinstance(clip.extra, dict) else {}
        rec["animation_index"] = int(ex.get("gltf_animation_index", 0))
    if kind == "geoanim":
        for k, v in dict(cinfo).items():
            rec.setdefault(k, v)
    return rec


def root_parent_record(clip):
    """``{name, scale, rotation_deg, translation}`` of a glTF clip's static transform above
    the skeleton root (``clip.extra["gltf_root_parent"]``), or None."""
    if not (isinstance(clip.extra, dict) and "gltf_root_parent" in clip.extra):
        return None
    import numpy as np
    from .gltf import nearest_similarity, root_parent
    m, name = root_parent(clip)
    if m is None:
        return None
    r, s, _ = nearest_similarity(m[:3, :3])
    ang = float(np.degrees(np.arccos(np.clip((np.trace(r) - 1.0) / 2.0, -1.0, 1.0))))
    return {"name": name, "scale": s, "rotation_deg": ang,
            "translation": [float(x) for x in m[:3, 3]]}


def gltf_document(data: bytes, path: str) -> dict:
    """The JSON of a .gltf or the JSON chunk of a .glb (without reading buffers)."""
    if data[:4] == b"glTF":
        if len(data) < 20:
            raise FormatError("truncated GLB header", path)
        length0, type0 = struct.unpack_from("<II", data, 12)
        if type0 != 0x4E4F534A:
            raise FormatError("GLB: the first chunk is not JSON", path)
        raw = data[20:20 + length0]
    else:
        raw = data
    try:
        doc = json.loads(raw.decode("utf-8-sig"))
    except (UnicodeDecodeError, ValueError) as e:
        raise FormatError(f"invalid glTF JSON: {e}", path) from None
    if not isinstance(doc, dict):
        raise FormatError("glTF JSON is not an object", path)
    return doc


def animation_summaries(doc: dict) -> list:
    """Per animation: index, name, channels, keyframes (largest input count), start_s,
    end_s (the extremes of its sampler inputs) and duration_s = end_s - start_s."""
    acc = doc.get("accessors") if isinstance(doc.get("accessors"), list) else []
    out = []
    anims = doc.get("animations") if isinstance(doc.get("animations"), list) else []
    for i, a in enumerate(anims):
        if not isinstance(a, dict):
            continue
        keys, lo, hi = 0, None, None
        for s in a.get("samplers") or []:
            k = s.get("input") if isinstance(s, dict) else None
            if not (isinstance(k, int) and 0 <= k < len(acc) and isinstance(acc[k], dict)):
                continue
            a_ = acc[k]
            if isinstance(a_.get("count"), int):
                keys = max(keys, a_["count"])
            try:
                mn, mx = float(a_["min"][0]), float(a_["max"][0])
                lo = mn if lo is None else min(lo, mn)
                hi = mx if hi is None else max(hi, mx)
            except (KeyError, IndexError, TypeError, ValueError):
                pass
        out.append({"index": i, "name": str(a.get("name", "")),
                    "channels": len(a.get("channels") or []), "keyframes": keys,
                    "start_s": lo, "end_s": hi,
                    "duration_s": (hi - lo) if hi is not None else None})
    return out


def encode_output_kind(output: str, folder: bool, container_options=()) -> str:
    """What ``geoanim encode`` writes for the name ``output``: ``geoanim`` (``.geoanim``, a name
    without extension, stdout, folders), ``glb`` / ``gltf`` (the whole model, compact) or ``bvh``
    (the decoded clip); any other extension is refused (GeoanimError), and so are the
    ``container_options`` given (``--step`` ...) with a glTF output (click.UsageError)."""
    if folder or output == "-":
        return "geoanim"
    ext = os.path.splitext(output)[1].lower().lstrip(".")
    if ext not in ("", "geoanim", "glb", "gltf", "bvh"):
        raise GeoanimError("cannot tell what to write from the name: use .geoanim (container), "
                           ".glb / .gltf (the whole model, compact) or .bvh", output)
    if ext in ("glb", "gltf") and container_options:
        import click
        raise click.UsageError(f"{', '.join('--' + n for n in container_options)} applies to "
                               f".geoanim output; a .{ext} output takes --max-error, --error-metric "
                               "and --shell")
    return ext or "geoanim"


def decoded_bvh(blob: bytes, path: str) -> bytes:
    """The BVH of a container's decoded clip (``geoanim encode X -o Y.bvh``)."""
    from ..decode import decode_bytes
    from .bvh import write_bvh
    return write_bvh(decode_bytes(blob, path))
