"""glTF 2.0 / GLB writer: a clip as a skeleton-only document, or its animation merged into a
base model whose meshes, skins and materials are kept (``docs/gltf.md``)."""

from __future__ import annotations

import json
import math
import os

import numpy as np
import pygltflib

from .. import __version__
from ..clip import Clip
from ..core import quaternion as qm
from ..errors import FormatError, GeoanimError, warn
from ..fileio import read_bytes
from .gltf_model import (Blob, accessor_refs, compact_views, doc_extensions, embed_images, finish,
                         view_refs)
from .gltf import (SAFE_EXTENSION_PREFIXES, GltfDoc, as_dict, as_int, as_list, as_numbers, decompose_matrix, few,
                   flush_warnings, is_int, node_name, parse_container, root_parent, trs_matrix)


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


def _animation_data(clip: Clip, targets, blob: Blob, accessors: list, time_offset: float) -> dict:
    """Append the clip's samplers to ``blob`` / ``accessors``; returns the animation dict.

    ``targets``: node index per joint (None: joint not written).
    """
    F = clip.frames
    times = (np.arange(F, dtype=np.float64) / clip.fps + time_offset).astype(np.float32)
    if F > 1 and np.any(np.diff(times) <= 0):
        raise GeoanimError(f"frame times are not strictly increasing in float32 "
                           f"({F} frames at {clip.fps:g} fps, offset {time_offset:g} s)")

    def add_accessor(arr: np.ndarray, atype: str, minmax: bool) -> int:
        with np.errstate(over="ignore"):
            arr = np.ascontiguousarray(arr, dtype="<f4")
        if not np.all(np.isfinite(arr)):
            raise GeoanimError("cannot write glTF: a value exceeds the float32 range (|x| > 3.4e38)")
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
    t, q, s = decompose_matrix(m.T.reshape(16), "root parent", [])
    s = np.where(np.abs(s - 1) <= 1e-12, 1.0, s)      # e.g. norms 1 + 1e-15 of float32 cos(90°) columns
    err = np.max(np.abs(trs_matrix(t, q, s) - m)) / size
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
    blob = Blob()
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
    return finish(doc, blob.data(), binary)


def _seq(v) -> list:
    return v if isinstance(v, list) else []


def _dicts(v) -> list:
    return [x for x in _seq(v) if isinstance(x, dict)]


def _map_joints(clip: Clip, doc: dict, nodes: list, need) -> list:
    """Node index per joint (None for joints without tracks that have no node)."""
    sk = clip.skeleton
    N = len(nodes)
    gl = sk.gltf_nodes
    if gl is not None and len(gl) == sk.joints and all(is_int(n) and 0 <= n < N for n in gl):
        # same model?  node names must agree with the joint names (modulo the .index suffix)
        def agrees(j):
            nm = node_name(nodes[gl[j]], gl[j])
            return sk.names[j] == nm or sk.names[j].startswith(nm + ".")
        if all(agrees(j) for j in range(sk.joints)):
            return [int(n) for n in gl]
    by_name = {}
    for n, node in enumerate(nodes):
        by_name.setdefault(node_name(node, n), n)
    out, missing = [], []
    for j, nm in enumerate(sk.names):
        n = by_name.get(nm)
        if n is None and need[j]:
            missing.append(nm)
        out.append(n)
    if missing:
        raise GeoanimError(f"{len(missing)} joint(s) of the clip have no node of the same name in the "
                           f"base model: {few([repr(m) for m in missing])}")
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
    base_data = read_bytes(base)
    warnings: list = []
    try:
        j, bin_chunk = parse_container(base_data, warnings)
        return _merge(clip, j, bin_chunk, os.path.dirname(os.path.abspath(base)), binary, warnings, base)
    except GeoanimError as e:
        raise e.with_path(base)
    except (RecursionError, MemoryError) as e:
        raise FormatError(f"base model too large or deeply nested ({type(e).__name__})", base) from None
    finally:
        flush_warnings(warnings, base)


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
        if not isinstance(tg, dict) or not is_int(si) or not 0 <= si < len(smps) \
                or not isinstance(smps[si], dict):
            continue
        node = tg.get("node")
        if node is not None and not (is_int(node) and 0 <= node < nnodes):
            continue
        if not all(is_int(smps[si].get(k)) and 0 <= smps[si][k] < naccessors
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
    src = GltfDoc(doc, bin_chunk, base_dir, warnings)
    nodes = as_list(doc, "nodes", "glTF")
    for n, node in enumerate(nodes):
        as_dict(node, f"node {n}")
    anims = as_list(doc, "animations", "glTF")
    for key in ("accessors", "bufferViews", "images", "animations", "meshes", "skins"):
        for i, obj in enumerate(as_list(doc, key, "glTF")):
            as_dict(obj, f"{key}[{i}]")

    # which animation to replace: the one of the clip's name (the source's own index when
    # several share that name), else the source's index, else none (appended)
    target = None
    idx = clip.extra.get("gltf_animation_index") if isinstance(clip.extra, dict) else None
    if clip.name:
        same = [i for i, a in enumerate(anims) if isinstance(a, dict) and a.get("name") == clip.name]
        if same:
            target = idx if is_int(idx) and idx in same else same[0]
    if target is None and is_int(idx) and 0 <= idx < len(anims):
        target = idx

    rot, tra, sca = _needs_track(clip)
    need = rot | tra | sca
    targets = _map_joints(clip, doc, nodes, need)
    _check_targets(clip, targets, need)
    # channels of the replaced animation that the clip does not cover (morph weights, nodes
    # that are not joints of the clip) are kept with their samplers
    keep_ch, keep_smp = _uncovered_channels(anims[target] if target is not None else None,
                                           {n for n in targets if n is not None}, len(nodes),
                                           len(as_list(doc, "accessors", "glTF")))

    # accessors used only by the replaced animation are dropped (when safe)
    exts = doc_extensions(doc)
    safe = all(e.startswith(SAFE_EXTENSION_PREFIXES) for e in exts)
    accessors = as_list(doc, "accessors", "glTF")
    nviews = len(as_list(doc, "bufferViews", "glTF"))
    for c, k in accessor_refs(doc, target):
        as_int(c[k], f"accessor reference {k!r}", hi=len(accessors))
    for c, k in view_refs(doc):
        as_int(c[k], "bufferView reference", hi=nviews)
    drop = set()
    if target is not None and safe:
        old = set()
        for smp in _dicts(anims[target].get("samplers")):
            for k in ("input", "output"):
                if is_int(smp.get(k)) and 0 <= smp[k] < len(accessors):
                    old.add(smp[k])
        used = {c[k] for c, k in accessor_refs(doc, target) if is_int(c[k])}
        used |= {smp[k] for smp in keep_smp for k in ("input", "output") if is_int(smp.get(k))}
        drop = old - used
    if drop:
        remap = {}
        kept = []
        for i, acc in enumerate(accessors):
            if i not in drop:
                remap[i] = len(kept)
                kept.append(acc)
        for c, k in list(accessor_refs(doc, target)) + [(smp, k) for smp in keep_smp
                                                          for k in ("input", "output") if k in smp]:
            if is_int(c[k]) and c[k] in remap:
                c[k] = remap[c[k]]
        accessors = kept
    doc["accessors"] = accessors

    # rebuild the binary buffer into buffer 0: only the bytes that kept accessors and images
    # reference (a view shared with the replaced animation's data keeps only the other spans)
    as_list(doc, "bufferViews", "glTF")
    blob = Blob()
    compact_views(doc, src, blob, keep_all=not safe)
    embed_images(doc, blob, base_dir, warnings)      # one file: external images in the buffer

    # the new animation
    anim = _animation_data(clip, targets, blob, accessors, _time_offset(clip))
    new_channels = list(anim["channels"])
    first = len(anim["samplers"])
    anim["samplers"] += keep_smp
    anim["channels"] += [dict(ch, sampler=first + ch["sampler"]) for ch in keep_ch]
    for ch in new_channels:
        node = nodes[ch["target"]["node"]]
        if "matrix" in node:
            t, q, s = decompose_matrix(as_numbers(node["matrix"], 16, "node matrix"),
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
    return finish(doc, blob.data(), binary)
