"""Several animations in one ``.geoanim`` (version 2.0, :mod:`geoanim.format.multi`): encoding
every skeletal animation of a glTF model, choosing one, decoding all, the ``info`` listing."""

from __future__ import annotations

import os
import tempfile

from ..errors import GeoanimError
from ..format.multi import is_multi, pack_multi, unpack_multi

__all__ = ["encode_output_kind", "encode_outputs", "encode_animations", "entries", "pick", "decode_all",
           "decode_job", "is_multi"]


def encode_animations(data: bytes, path: str, animations, fps, options):
    """The encode job result for a glTF input with several skeletal animations (every one, or
    those in ``animations``), or None when there is one (the single-animation path applies)."""
    head = data[:4096].lstrip(b"\xef\xbb\xbf \t\r\n")
    if not (data.startswith(b"glTF") or head.startswith(b"{")):
        if animations:
            raise GeoanimError("--animation applies to glTF/GLB input only", path)
        return None
    from .gltf_model import skeletal_animations
    base_dir = os.path.dirname(os.path.abspath(path)) if path != "-" else os.getcwd()
    clips = skeletal_animations(data, path, animations or None, fps, base_dir)
    if len(clips) < 2 and not (animations and len(animations) > 1):
        return None
    from ..encoder import encode as codec
    out, reports = [], []
    for _, clip in clips:
        try:
            blob, report = codec.encode_clip(clip, **options)
        except GeoanimError as e:
            raise e.with_path(path)
        out.append((clip.name, blob))
        reports.append(dict(report, animation=clip.name))
    if len(out) == 1:
        return {"data": out[0][1], "report": reports[0], "source_bytes": len(data),
                "source_animation_bytes": None}
    report = dict(reports[0])
    report["animations"] = reports
    report["bones"] = reports[0].get("bones")
    report["frames"] = sum(int(r.get("frames", 0)) for r in reports)
    report["keyframes"] = sum(int(r.get("keyframes", 0)) for r in reports)
    return {"data": pack_multi(out), "report": report, "source_bytes": len(data),
            "source_animation_bytes": None}


def encode_output_kind(output: str, folder: bool) -> str:
    """What ``geoanim encode`` writes for the name ``output``: ``geoanim`` (``.geoanim``, a name
    without extension, stdout, folders), ``glb`` / ``gltf`` (the whole model, compact) or ``bvh``
    (the decoded clip); any other extension is refused (GeoanimError), and so are container
    options given on the command line (``--step`` ...) with a glTF output (click.UsageError)."""
    if folder or output == "-":
        return "geoanim"
    ext = os.path.splitext(output)[1].lower().lstrip(".")
    if ext not in ("", "geoanim", "glb", "gltf", "bvh"):
        raise GeoanimError("cannot tell what to write from the name: use .geoanim (container), "
                           ".glb / .gltf (the whole model, compact) or .bvh", output)
    if ext in ("glb", "gltf"):
        import click
        ctx = click.get_current_context(silent=True)
        given = [n for n in ("step", "rate", "interp", "objective", "bits")
                 if ctx is not None and ctx.get_parameter_source(n) not in
                 (None, click.core.ParameterSource.DEFAULT)]
        if given:
            raise click.UsageError(f"{', '.join('--' + n for n in given)} applies to .geoanim output; "
                                   f"a .{ext} output takes --max-error, --error-metric and --shell")
    return ext or "geoanim"


def encode_outputs(job: dict, data: bytes, shown: str):
    """The ``geoanim encode`` result when it is not one animation into one container: a ``.glb``
    / ``.gltf`` output (the whole model), a ``.bvh`` output (the decoded clip) or several
    animations (a version-2 file); else None, with ``job["animation"]`` set to one selector (or
    None) for the single-animation path."""
    sel = tuple(job["animation"] or ())
    if job.get("kind") in ("glb", "gltf"):
        from .formats import animation_bytes, detect, read_clip, write_clip
        from .gltf_model import encode_model_job, model_summary
        src = data
        if detect(data) == "bvh":
            # no model to keep: the BVH skeleton as a glTF model (one node per joint, the
            # animation as float32 keys at the BVH rate), then compacted like any model
            clip = read_clip(job["input"], data=data)
            data = write_clip(clip, "glb")
        res = encode_model_job(job, data, shown)
        if src is not data:
            res.update(source_bytes=len(src), source_animation_bytes=animation_bytes(src, clip))
            res["report"]["source_bytes"] = len(src)
            for a in res["report"]["animations"]:
                a["source_animation_bytes"] = res["source_animation_bytes"]
        res["summary"] = model_summary(shown, job["output"] if job["output"] != "-" else "stdout", res)
        return res
    if job.get("kind", "geoanim") == "geoanim" and len(sel) != 1:
        res = encode_animations(data, job["input"], sel, job["fps"], job["options"])
        if res is not None:
            return res
    job["animation"] = sel[0] if sel else None
    if job.get("kind") == "bvh":
        from ..decode import decode_bytes
        from ..encoder import encode as codec
        from .bvh import write_bvh
        from .formats import read_clip
        clip = read_clip(job["input"], animation=job["animation"], fps=job["fps"], data=data)
        try:
            blob, report = codec.encode_clip(clip, **job["options"])
            out = write_bvh(decode_bytes(blob, shown))
        except GeoanimError as e:
            raise e.with_path(shown)
        return {"data": out, "report": report, "source_bytes": len(data),
                "source_animation_bytes": None}
    return None


def entries(data: bytes, path=None) -> list:
    """``[(name, version-1 container bytes)]``; a version-1 file is one unnamed entry."""
    if is_multi(data):
        return unpack_multi(data, path)
    return [("", bytes(data))]


def pick(data: bytes, path, animation) -> bytes:
    """The entry of a version-2 file named ``animation`` (or at that index)."""
    items = entries(data, path)
    names = [n for n, _ in items]
    if animation in names:
        return items[names.index(animation)][1]
    if str(animation).isdigit() and int(animation) < len(items):
        return items[int(animation)][1]
    raise GeoanimError(f"no animation {animation!r} (available: "
                       + ", ".join(f"{i} {n!r}" for i, n in enumerate(names)) + ")", path)


def decode_all(data: bytes, path, fmt: str, base, decode_kw: dict) -> tuple[bytes, list]:
    """Every animation of a version-2 file into one glTF/GLB (``fmt``), into ``base`` when
    given (else a skeleton-only file of the first, the others merged into it)."""
    from ..decode import decode_bytes
    from .gltf_write import write_gltf
    if fmt == "bvh":
        raise GeoanimError("a BVH holds one animation: choose one with --animation NAME", path)
    clips = []
    for name, blob in entries(data, path):
        clip = decode_bytes(blob, path, **decode_kw)
        if name and not clip.name:
            clip = clip.copy_with(name=name)
        clips.append(clip)
    binary = fmt == "glb"
    with tempfile.TemporaryDirectory(prefix="geoanim-") as tmp:
        cur = base
        out = None
        for k, clip in enumerate(clips):
            if cur is None:
                out = write_gltf(clip, binary=True)
            else:
                extra = dict(clip.extra) if isinstance(clip.extra, dict) else {}
                if k and cur != base:
                    extra.pop("gltf_animation_index", None)   # appended / matched by name
                try:
                    out = write_gltf(clip.copy_with(extra=extra), binary=True, base=cur)
                except GeoanimError as e:
                    if base is not None:
                        raise
                    raise GeoanimError(f"animation {k} {clip.name!r} has another skeleton than the "
                                       f"first ({e.message}): decode with --base MODEL, or one "
                                       "with --animation NAME", path) from None
            cur = os.path.join(tmp, f"step{k}.glb")
            with open(cur, "wb") as f:
                f.write(out)
        if not binary:
            out = write_gltf(clips[-1], binary=False, base=cur)
    return out, clips


def decode_job(job: dict, data: bytes, shown: str):
    """For ``geoanim decode`` of a ``.geoanim``: the finished result (a dict) for a version-2 file
    without ``--animation`` (every animation in one glTF), else the container bytes to decode (the
    chosen entry of a version-2 file, or ``data`` itself)."""
    if not is_multi(data) and job["animation"] is None:
        return data
    try:
        if not is_multi(data):
            raise GeoanimError("--animation applies to glTF/GLB input or several-animation "
                               ".geoanim files only")
        if job["animation"] is None:
            kw = {"fps": job["fps"], "metric": job["metric"], "force": job["force"]}
            blob, clips = decode_all(data, job["input"], job["format"], job["base"], kw)
            return {"data": blob, "source_bytes": len(data), "joints": clips[0].joints,
                    "frames": sum(c.frames for c in clips), "fps": float(clips[0].fps)}
        return pick(data, job["input"], job["animation"])
    except GeoanimError as e:
        raise e.with_path(shown)
