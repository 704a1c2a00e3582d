"""Run inside Blender: import one glTF/GLB with Blender's glTF importer and dump, for every action
it created, its key frames and the world bone heads of the armature playing that action alone.

Usage (headless)::

    blender -b --factory-startup --python-exit-code 3 --python tests/blender/dump_actions.py -- \
        --input FILE.glb --output OUT.json --frames 0,1,2.5 --scene-fps 60

Import settings, the ``np.bool`` alias and the exit status without numpy are those of
``dump_pose.py`` (imported from this folder).  Each action is played alone: it is set as the
armature's active action and every NLA track is muted, then ``scene.frame_set`` is called for
each of ``--frames`` (Blender frame numbers; a glTF key at ``t`` s is on frame
``t * scene.render.fps``).

Output JSON::

    {"blender": "3.4.1", "scene_fps": int,
     "actions": {name: {"key_frames": [...], "fcurves": int,
                        "heads": {bone: [[x, y, z] per frame]}}}}
"""

import builtins
import json
import math
import os
import sys
import traceback

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

import dump_pose  # noqa: E402


def main():
    import bpy
    argv = sys.argv[sys.argv.index("--") + 1:]
    args = {argv[i][2:].replace("-", "_"): argv[i + 1] for i in range(0, len(argv), 2)}
    frames = [float(x) for x in args["frames"].split(",") if x.strip()]
    bpy.ops.wm.read_factory_settings(use_empty=True)
    scene = bpy.context.scene
    scene.render.fps = int(args["scene_fps"])
    scene.render.fps_base = 1.0
    dump_pose.import_gltf(bpy, args["input"])
    arms = [o for o in scene.objects if o.type == "ARMATURE"]
    out = {"blender": bpy.app.version_string, "scene_fps": scene.render.fps, "actions": {}}
    for act in list(bpy.data.actions):
        info = dump_pose._action_info(act)
        info["heads"] = {}
        for arm in arms:
            if arm.animation_data is None:
                arm.animation_data_create()
            ad = arm.animation_data
            for tr in ad.nla_tracks:
                tr.mute = True
            ad.action = act
        for arm in arms:
            for pb in arm.pose.bones:
                info["heads"][pb.name] = []
        for f in frames:
            whole = math.floor(f)
            scene.frame_set(int(whole), subframe=float(f - whole))
            for arm in arms:
                mw = arm.matrix_world
                for pb in arm.pose.bones:
                    info["heads"][pb.name].append(list(mw @ pb.head))
        out["actions"][act.name] = info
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
