"""Format detection and dispatch: read any supported file into a Clip, write a Clip.

Formats are recognised by content, not by name (so standard input works):
``.geoanim`` by its magic, GLB by ``glTF`` magic, glTF JSON by a leading ``{``,
BVH by ``HIERARCHY``.  Output formats are chosen by the output's extension
(``.bvh``, ``.gltf``, ``.glb``), or explicitly.
"""

from __future__ import annotations

import os

from ..errors import GeoanimError
from ..fileio import read_bytes
from ..format.contents import MAGIC as GEOANIM_MAGIC

__all__ = ["detect", "read_clip", "write_clip", "output_format"]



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
        raise e.with_path(_shown(path))


def animation_bytes(data: bytes, clip) -> int | None:
    """Bytes of the source file's animation data, which compression ratios divide:
    glTF/GLB: the animation accessors' bytes (:func:`geoanim.io.gltf.animation_data_bytes`);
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
        raise e.with_path(_shown(path))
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
        from ..format.multi import is_multi, unpack_multi
        if is_multi(data):                  # several animations: list them, describe one
            try:
                items = unpack_multi(data, path)
                rec["version"], rec["animations"] = "2.0", []
                for i, (name, blob) in enumerate(items):
                    ci = container_info(blob, path)
                    rec["animations"].append({"index": i, "name": name, "bytes": len(blob),
                                              "frames": ci.get("frames"), "fps": ci.get("fps"),
                                              "joints": ci.get("joints"), "channels": ci.get("joints"),
                                              "keyframes": ci.get("keyframes"),
                                              "duration_s": ci.get("duration_s")})
                sel = 0 if animation is None else animation
                names = [n for n, _ in items]
                k = names.index(sel) if sel in names else int(sel) if str(sel).isdigit() else -1
                if not 0 <= k < len(items):
                    raise GeoanimError(f"no animation {sel!r} (available: "
                                       + ", ".join(f"{i} {n!r}" for i, n in enumerate(names)) + ")")
                data = items[k][1]
            except GeoanimError as e:
                raise e.with_path(path)
        try:
            cinfo = container_info(data, path)
        except GeoanimError as e:
            raise e.with_path(_shown(path))
    clip = read_clip(path, animation=animation, fps=fps, data=data)
    counts, per = channel_record(clip)
    rec.update(joints=clip.joints, frames=clip.frames, fps=float(clip.fps),
               duration_s=max(0.0, float(clip.duration)), channels=counts, joint_list=per)
    above = root_parent_record(clip)
    if above is not None:
        rec["root_parent"] = above
    ex = clip.extra if isinstance(clip.extra, dict) else {}
    if isinstance(ex.get("gltf_time_grid"), dict):      # how the glTF key times became frames
        rec["time_grid"] = dict(ex["gltf_time_grid"], time_offset_s=ex.get("gltf_time_offset"))
    if kind in ("gltf", "glb"):
        rec["animation"] = clip.name
        ex = clip.extra if isinstance(clip.extra, dict) else {}
        rec["animation_index"] = int(ex.get("gltf_animation_index", 0))
    if kind == "geoanim":
        for k, v in dict(cinfo).items():
            rec.setdefault(k, v)
    return rec


def time_grid_text(tg: dict) -> str:
    """One line on how glTF key times became frames (``clip.extra["gltf_time_grid"]``)."""
    def err():
        if tg.get("max_rot_deg") is None:
            return ""
        return (f", max resampling error {tg['max_rot_deg']:.3g} deg / {tg['max_rel']:.3g} of the height"
                f" (bound {tg.get('bound_rot_deg', 0):g} deg / {tg.get('bound_rel', 0):g})")
    kg, mode = tg.get("key_grid_fps"), tg.get("mode")
    if mode == "keys":
        text = f"keys on a {_fps_text(kg)} fps grid"
        if tg.get("fps") != kg:
            text += f", sampled at {_fps_text(tg.get('fps'))} fps (CUBICSPLINE)"
    elif mode == "resampled":
        text = ("non-uniform keys" if kg is None else f"keys only on a fine {_fps_text(kg)} fps grid")
        text += f" resampled at {_fps_text(tg.get('fps'))} fps" + err()
    elif mode == "fps":
        text = f"keys resampled at --fps {_fps_text(tg.get('fps'))}" + err()
    else:
        text = "one key time"
    off = tg.get("time_offset_s")
    if isinstance(off, (int, float)) and off != 0:
        text += (f"; first key at {off:.6g} s, shifted to 0"
                 + (" (restored on glTF output)" if off > 0 else " (glTF output starts at 0 s)"))
    return text


def _fps_text(fps) -> str:
    return "?" if fps is None else f"{round(float(fps), 3):g}"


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
    """The JSON of a .gltf or the JSON chunk of a .glb (without reading buffers), checked by
    the glTF reader's own container parser (:func:`geoanim.io.gltf.parse_container`), so that
    ``info`` words a bad file as ``encode`` does."""
    from .gltf import parse_container
    try:
        return parse_container(data, [])[0]
    except GeoanimError as e:
        raise e.with_path(_shown(path))


def _shown(path: str) -> str:
    """A path as messages show it (``-`` is ``stdin``)."""
    return "stdin" if path == "-" else path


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
