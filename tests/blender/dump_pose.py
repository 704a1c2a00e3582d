"""Run inside Blender: import one BVH or glTF/GLB file with Blender's own
importer and dump the world positions of every bone head (and every object)
at a set of frames to JSON.

Usage (headless)::

    blender -b --factory-startup --python-exit-code 3 --python tests/blender/dump_pose.py -- \
        --input FILE.bvh|FILE.glb|FILE.gltf --output OUT.json --frames 1,2,10.5 [--scene-fps 30]

``--frames`` are Blender frame numbers (floats allowed: the fractional part is
passed to ``scene.frame_set`` as ``subframe``).  ``--scene-fps`` sets
``scene.render.fps`` (an integer) *before* a glTF import: Blender's glTF
importer places a key at time ``t`` seconds on frame ``t * scene.render.fps``
(it ignores ``fps_base``).

BVH import settings (Blender 3.4 ``import_anim.bvh``), passed explicitly so
the comparison does not depend on the add-on's defaults changing:
``axis_forward='-Z', axis_up='Y'`` (BVH Y-up to Blender Z-up: a point
``(x, y, z)`` becomes ``(x, -z, y)``), ``global_scale=1``,
``rotate_mode='NATIVE'``, ``frame_start=1`` (BVH frame ``k`` lands on Blender
frame ``1 + k``), ``use_fps_scale=False``, ``update_scene_fps=True``,
``update_scene_duration=True``.

Blender 3.4's BVH importer opens the file with ``open(path, 'rU')``, which
Python 3.11 rejects (``ValueError: invalid mode: 'rU'``).  We do not touch
Blender's files: the importer module's global name ``open`` is shadowed by a
wrapper that drops ``'U'`` from the mode (text mode already uses universal
newlines, so nothing else changes).

Blender 3.4's glTF importer needs numpy in Blender's Python (Debian:
``python3-numpy``) and uses ``np.bool``, which NumPy 1.24 (Debian 12's) no
longer has: the alias is restored in this process before the import (again
without touching Blender's files).

Output JSON::

    {"blender": "3.4.1", "format": "bvh"|"gltf", "settings": {...},
     "scene": {"fps": int, "fps_base": float, "frame_start": int, "frame_end": int},
     "frames": [...],
     "armatures": {name: {"bones": [...], "parents": [...], "rest_heads": {bone: [x,y,z]},
                          "action": {...} | null}},
     "heads": {bone: [[x, y, z] per frame]},        # world space, all armatures
     "objects": {name: [[x, y, z] per frame]},      # world translation of non-armature objects
     "object_actions": {name: {...}}}

``action`` holds ``name``, ``frame_range`` and ``key_frames`` (the sorted
distinct frame numbers of all keyframes of the action's F-curves) and
``fcurves`` (their count).
"""

import builtins
import json
import math
import sys
import traceback


def _args():
    argv = sys.argv[sys.argv.index("--") + 1:] if "--" in sys.argv else []
    out = {"scene_fps": None}
    i = 0
    while i < len(argv):
        a = argv[i]
        if a in ("--input", "--output", "--frames", "--scene-fps"):
            out[a[2:].replace("-", "_")] = argv[i + 1]
            i += 2
        else:
            raise SystemExit(f"dump_pose.py: unknown argument {a!r}")
    for k in ("input", "output", "frames"):
        if k not in out:
            raise SystemExit(f"dump_pose.py: --{k} is required")
    out["frames"] = [float(x) for x in out["frames"].split(",") if x.strip()]
    return out


def _open_without_u(file, mode="r", *args, **kwargs):
    """``open`` that accepts the Python-2 era ``'U'`` mode flag by dropping it."""
    if isinstance(mode, str) and "U" in mode:
        mode = mode.replace("U", "") or "r"
    return builtins.open(file, mode, *args, **kwargs)


BVH_SETTINGS = dict(axis_forward="-Z", axis_up="Y", global_scale=1.0, rotate_mode="NATIVE",
                    frame_start=1, use_fps_scale=False, update_scene_fps=True,
                    update_scene_duration=True, target="ARMATURE")


def import_bvh(bpy, path):
    import io_anim_bvh.import_bvh as importer  # the module the operator uses
    importer.open = _open_without_u            # shadows builtins.open inside that module only
    r = bpy.ops.import_anim.bvh(filepath=path, **BVH_SETTINGS)
    if "FINISHED" not in r:
        raise RuntimeError(f"BVH import returned {r}")
    return dict(BVH_SETTINGS)


NO_NUMPY_EXIT = 4  # exit status when Blender's Python lacks numpy (glTF import needs it)


def _numpy_aliases():
    """Blender 3.4's glTF mesh importer uses ``np.bool`` (gltf2_blender_mesh.py),
    an alias NumPy 1.24 removed; Debian 12 ships NumPy 1.24.  Restore the alias
    (it was exactly the builtin ``bool``) in the running process only."""
    try:
        import numpy
    except ImportError:
        print(f"dump_pose.py: Blender's Python ({sys.prefix}) has no numpy; "
              "Debian: apt-get install python3-numpy", file=sys.stderr)
        sys.exit(NO_NUMPY_EXIT)
    if "bool" not in numpy.__dict__:
        numpy.bool = bool


def import_gltf(bpy, path):
    _numpy_aliases()
    settings = dict(bone_heuristic="TEMPERANCE", guess_original_bind_pose=True)
    r = bpy.ops.import_scene.gltf(filepath=path, **settings)
    if "FINISHED" not in r:
        raise RuntimeError(f"glTF import returned {r}")
    return settings


def _action_info(action):
    if action is None:
        return None
    keys = set()
    for fc in action.fcurves:
        for kp in fc.keyframe_points:
            keys.add(round(float(kp.co[0]), 4))
    return {"name": action.name, "frame_range": [float(action.frame_range[0]), float(action.frame_range[1])],
            "key_frames": sorted(keys), "fcurves": len(action.fcurves)}


def main():
    import bpy
    args = _args()
    bpy.ops.wm.read_factory_settings(use_empty=True)  # no default cube, camera, light
    scene = bpy.context.scene
    if args["scene_fps"] is not None:
        scene.render.fps = int(args["scene_fps"])
        scene.render.fps_base = 1.0
    path = args["input"]
    lower = path.lower()
    if lower.endswith(".bvh"):
        fmt, settings = "bvh", import_bvh(bpy, path)
    elif lower.endswith((".glb", ".gltf")):
        fmt, settings = "gltf", import_gltf(bpy, path)
    else:
        raise SystemExit(f"dump_pose.py: cannot tell the format of {path!r}")

    armatures = [o for o in scene.objects if o.type == "ARMATURE"]
    others = [o for o in scene.objects if o.type != "ARMATURE"]
    out = {
        "blender": bpy.app.version_string, "format": fmt, "settings": settings,
        "scene": {"fps": scene.render.fps, "fps_base": scene.render.fps_base,
                  "frame_start": scene.frame_start, "frame_end": scene.frame_end},
        "frames": args["frames"], "armatures": {}, "heads": {}, "objects": {}, "object_actions": {},
    }
    for arm in armatures:
        bones = list(arm.data.bones)
        ad = arm.animation_data
        out["armatures"][arm.name] = {
            "bones": [b.name for b in bones],
            "parents": [b.parent.name if b.parent else None for b in bones],
            "rest_heads": {b.name: list(arm.matrix_world @ b.head_local) for b in bones},
            "action": _action_info(ad.action if ad else None),
        }
        for b in bones:
            out["heads"][b.name] = []
    for o in others:
        out["objects"][o.name] = []
        ad = o.animation_data
        if ad and ad.action:
            out["object_actions"][o.name] = _action_info(ad.action)

    for f in args["frames"]:
        whole = math.floor(f)
        scene.frame_set(int(whole), subframe=float(f - whole))
        for arm in armatures:
            mw = arm.matrix_world
            for pb in arm.pose.bones:
                out["heads"][pb.name].append(list(mw @ pb.head))
        for o in others:
            out["objects"][o.name].append(list(o.matrix_world.translation))

    with builtins.open(args["output"], "w") as fh:
        json.dump(out, fh)


if __name__ == "__main__":
    try:
        main()
    except SystemExit:
        raise
    except Exception:
        traceback.print_exc()
        sys.exit(3)
