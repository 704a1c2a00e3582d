#!/usr/bin/env python3
"""Generate the bundled sample clips deterministically.

    python samples/make_samples.py [--out DIR]

Writes ``walk.bvh`` and (when :func:`geoanim.io.gltf_write.write_gltf` is available)
``walk.glb`` into DIR (default: this folder).  ``walk.glb`` is the same clip
written by ``write_gltf`` into a skinned model built here: the skeleton's
nodes, a skin and a mesh of one box per bone, each rigidly bound to its joint.

The clip: a procedural 22-joint humanoid in metres (Y up, facing +Z, T-pose rest,
about 1.72 m tall) walking for 4 s at 60 fps (241 frames, 4 strides of 1 s)
with root motion (1.2 m/s forward, vertical bob, lateral sway).  Joint angles are
sums of a few harmonics of the gait phase, so that interpolation methods differ.
Rotation orders are mixed: ZXY on most joints, YXZ on the neck and head, XZY
on the shoulders and upper arms.  No randomness: the bytes depend only on this script and on
geoanim's writers.
"""

from __future__ import annotations

import argparse
import os
import sys

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, os.path.join(os.path.dirname(HERE), "src"))

from geoanim.core import quaternion as qm  # noqa: E402
from geoanim.io.bvh import read_bvh, write_bvh  # noqa: E402
from geoanim.clip import Clip, Skeleton  # noqa: E402

FPS = 60
SECONDS = 4.0
CYCLE = 1.0  # seconds per stride (left + right step)
SPEED = 1.2  # m/s

POS = ("Xposition", "Yposition", "Zposition")

# name, parent, offset (m), rotation order, end site
JOINTS = [
    ("Hips", None, (0.0, 0.95, 0.0), "ZXY", None),
    ("Spine", "Hips", (0.0, 0.10, -0.01), "ZXY", None),
    ("Spine1", "Spine", (0.0, 0.12, 0.0), "ZXY", None),
    ("Chest", "Spine1", (0.0, 0.12, 0.01), "ZXY", None),
    ("Neck", "Chest", (0.0, 0.16, 0.0), "YXZ", None),
    ("Head", "Neck", (0.0, 0.10, 0.02), "YXZ", (0.0, 0.18, 0.0)),
    ("LeftShoulder", "Chest", (0.04, 0.12, 0.0), "XZY", None),
    ("LeftArm", "LeftShoulder", (0.14, 0.0, 0.0), "XZY", None),
    ("LeftForeArm", "LeftArm", (0.28, 0.0, 0.0), "ZXY", None),
    ("LeftHand", "LeftForeArm", (0.25, 0.0, 0.0), "ZXY", (0.09, 0.0, 0.0)),
    ("RightShoulder", "Chest", (-0.04, 0.12, 0.0), "XZY", None),
    ("RightArm", "RightShoulder", (-0.14, 0.0, 0.0), "XZY", None),
    ("RightForeArm", "RightArm", (-0.28, 0.0, 0.0), "ZXY", None),
    ("RightHand", "RightForeArm", (-0.25, 0.0, 0.0), "ZXY", (-0.09, 0.0, 0.0)),
    ("LeftUpLeg", "Hips", (0.09, -0.05, 0.0), "ZXY", None),
    ("LeftLeg", "LeftUpLeg", (0.0, -0.42, 0.0), "ZXY", None),
    ("LeftFoot", "LeftLeg", (0.0, -0.42, -0.01), "ZXY", None),
    ("LeftToe", "LeftFoot", (0.0, -0.05, 0.12), "ZXY", (0.0, 0.0, 0.05)),
    ("RightUpLeg", "Hips", (-0.09, -0.05, 0.0), "ZXY", None),
    ("RightLeg", "RightUpLeg", (0.0, -0.42, 0.0), "ZXY", None),
    ("RightFoot", "RightLeg", (0.0, -0.42, -0.01), "ZXY", None),
    ("RightToe", "RightFoot", (0.0, -0.05, 0.12), "ZXY", (0.0, 0.0, 0.05)),
]


def harmonics(phase, *terms):
    """sum of a * sin(k * phase + p) over terms (k, a, p); degrees."""
    out = np.zeros_like(phase)
    for k, a, p in terms:
        out = out + a * np.sin(k * phase + p)
    return out


def angles(phase: np.ndarray) -> dict:
    """Per joint (x, y, z) angles in degrees, arrays of the phase's shape."""
    z = np.zeros_like(phase)
    a = {}
    a["Hips"] = (harmonics(phase, (2, 1.5, 1.2)) + 2.0,            # pitch
                 harmonics(phase, (1, 5.0, 0.0), (3, 0.8, 0.3)),    # yaw with the stride
                 harmonics(phase, (1, 3.0, np.pi / 2)))             # roll
    a["Spine"] = (harmonics(phase, (2, 1.0, 0.4)) + 1.0, harmonics(phase, (1, -2.5, 0.1)), z)
    a["Spine1"] = (harmonics(phase, (2, 0.8, 0.6)), harmonics(phase, (1, -2.5, 0.2)),
                   harmonics(phase, (1, -1.0, np.pi / 2)))
    a["Chest"] = (harmonics(phase, (2, 0.8, 0.8)) - 2.0, harmonics(phase, (1, -3.0, 0.3)), z)
    a["Neck"] = (harmonics(phase, (2, -1.0, 1.0)) + 4.0, harmonics(phase, (1, 3.0, 0.4)), z)
    a["Head"] = (harmonics(phase, (2, -1.5, 1.1)) - 3.0, harmonics(phase, (1, 2.5, 0.5)),
                 harmonics(phase, (1, -1.5, np.pi / 2)))
    for side, s, ph in (("Left", 1.0, 0.0), ("Right", -1.0, np.pi)):
        p = phase + ph
        # arms (order XZY: Rx Rz Ry): hang down from the T-pose (about Z), then swing
        # opposite to the leg (about X, applied last); elbows bend forward
        a[side + "Shoulder"] = (z, z, s * (5.0 + harmonics(p, (2, 1.0, 0.0))))
        a[side + "Arm"] = (harmonics(p, (1, 22.0, np.pi), (2, 3.0, 0.7)),
                           s * harmonics(p, (1, 4.0, 0.2)),
                           -s * (72.0 + harmonics(p, (1, 3.0, 0.5))))
        a[side + "ForeArm"] = (z, -s * (20.0 + harmonics(p, (1, 12.0, np.pi + 0.4), (2, 3.0, 0.1))), z)
        a[side + "Hand"] = (harmonics(p, (1, 6.0, np.pi + 0.8)), z, s * harmonics(p, (2, 3.0, 0.3)))
        # legs: flexion about X (positive = forward swing of the thigh)
        a[side + "UpLeg"] = (-(harmonics(p, (1, 25.0, 0.0), (2, 4.0, 0.6), (3, 1.5, 1.0)) + 10.0),
                             s * harmonics(p, (1, 3.0, 0.3)),
                             s * (2.0 + harmonics(p, (1, 2.0, np.pi / 2))))
        # knee flexion stays positive: 26 - 19 - 5 - 2 = 0 at worst
        a[side + "Leg"] = (26.0 + harmonics(p, (1, 19.0, -1.3), (2, 5.0, 0.2), (3, 2.0, 0.9)), z, z)
        a[side + "Foot"] = (harmonics(p, (1, -12.0, 0.9), (2, 5.0, 0.3)), s * harmonics(p, (1, 2.0, 0.0)), z)
        a[side + "Toe"] = (harmonics(p, (1, -14.0, 2.2), (2, 6.0, 0.4)) - 6.0, z, z)
    return a


def make_clip() -> Clip:
    frames = int(round(SECONDS * FPS)) + 1
    t = np.arange(frames) / FPS
    phase = 2 * np.pi * t / CYCLE
    names = [j[0] for j in JOINTS]
    parents = [names.index(j[1]) if j[1] else -1 for j in JOINTS]
    offsets = np.array([j[2] for j in JOINTS], dtype=np.float64)
    orders = [j[3] for j in JOINTS]
    J = len(names)
    ang = angles(phase)
    euler = np.zeros((frames, J, 3))
    for j, (name, order) in enumerate(zip(names, orders)):
        xyz = ang[name]
        for i, axis in enumerate(order):
            euler[:, j, i] = xyz["XYZ".index(axis)]
    channels = []
    for j, order in enumerate(orders):
        rot = tuple(f"{a}rotation" for a in order)
        channels.append((POS + rot) if parents[j] < 0 else rot)
    rotations = np.empty((frames, J, 4))
    for order in sorted(set(orders)):
        idx = [j for j in range(J) if orders[j] == order]
        rotations[:, idx] = qm.from_euler(order, euler[:, idx])
    translations = np.broadcast_to(offsets, (frames, J, 3)).copy()
    translations[:, 0, 0] = 0.025 * np.sin(phase) + 0.004 * np.sin(3 * phase + 0.4)
    translations[:, 0, 1] = 0.95 + 0.022 * np.cos(2 * phase) + 0.004 * np.sin(4 * phase)
    translations[:, 0, 2] = SPEED * t + 0.012 * np.sin(2 * phase + 0.8)
    end_sites = [np.array(j[4]) if j[4] is not None else None for j in JOINTS]
    sk = Skeleton(names=names, parents=parents, offsets=offsets, bvh_channels=channels,
                  end_sites=end_sites)
    anim_t = np.array([p < 0 for p in parents])
    return Clip(skeleton=sk, fps=float(FPS), rotations=rotations, translations=translations,
                animated_rotation=np.ones(J, bool), animated_translation=anim_t, name="walk",
                source_format="bvh", extra={"bvh_euler_deg": euler, "bvh_rotation_orders": orders})


# ---------------------------------------------------------------------------
# a skinned body for walk.glb: one box per bone, rigidly bound to the bone
# ---------------------------------------------------------------------------

BONE_HALF_WIDTH = {"Hips": 0.07, "Spine": 0.08, "Spine1": 0.09, "Chest": 0.09, "Neck": 0.035,
                   "Head": 0.08, "LeftUpLeg": 0.06, "RightUpLeg": 0.06, "LeftLeg": 0.045,
                   "RightLeg": 0.045, "LeftFoot": 0.04, "RightFoot": 0.04}
DEFAULT_HALF_WIDTH = 0.03


def _box(a, b, w):
    """8 corners and 12 triangles (outward winding) of a box of half-width w around a->b."""
    d = np.asarray(b, float) - np.asarray(a, float)
    d = d / np.linalg.norm(d)
    ref = np.array([0.0, 0.0, 1.0]) if abs(d[2]) < 0.9 else np.array([1.0, 0.0, 0.0])
    u = np.cross(d, ref)
    u /= np.linalg.norm(u)
    v = np.cross(d, u)
    corners = []
    for end in (a, b):
        for su, sv in ((-1, -1), (1, -1), (1, 1), (-1, 1)):
            corners.append(np.asarray(end, float) + w * (su * u + sv * v))
    quads = [(0, 3, 2, 1), (4, 5, 6, 7), (0, 1, 5, 4), (1, 2, 6, 5), (2, 3, 7, 6), (3, 0, 4, 7)]
    tris = []
    for q0, q1, q2, q3 in quads:
        tris += [(q0, q1, q2), (q0, q2, q3)]
    return np.array(corners), np.array(tris)


def _glb(doc: dict, blob: bytes) -> bytes:
    import json
    import struct
    js = json.dumps(doc, sort_keys=True, separators=(",", ":")).encode()
    js += b" " * (-len(js) % 4)
    blob += b"\0" * (-len(blob) % 4)
    total = 12 + 8 + len(js) + 8 + len(blob)
    return (struct.pack("<III", 0x46546C67, 2, total) + struct.pack("<II", len(js), 0x4E4F534A) + js
            + struct.pack("<II", len(blob), 0x004E4942) + blob)


def base_model(clip: Clip) -> bytes:
    """A GLB with the rest skeleton (one node per joint, named as the joints), a
    skin and a mesh of boxes, each rigidly bound to one joint; no animation."""
    sk = clip.skeleton
    J = sk.joints
    world = np.zeros((J, 3))
    for j in range(J):
        p = sk.parents[j]
        world[j] = sk.offsets[j] + (world[p] if p >= 0 else 0.0)
    positions, joints, indices = [], [], []
    for j in range(J):
        ends = [world[c] for c in sk.children(j)]
        if sk.end_sites[j] is not None:
            ends.append(world[j] + sk.end_sites[j])
        for e in ends:
            w = BONE_HALF_WIDTH.get(sk.names[j], DEFAULT_HALF_WIDTH)
            corners, tris = _box(world[j], e, w)
            indices.append(tris + sum(len(c) for c in positions))
            positions.append(corners)
            joints.append(np.full(len(corners), j))
    pos = np.concatenate(positions).astype("<f4")
    jnt = np.zeros((len(pos), 4), dtype=np.uint8)
    jnt[:, 0] = np.concatenate(joints)
    wgt = np.zeros((len(pos), 4), dtype="<f4")
    wgt[:, 0] = 1.0
    idx = np.concatenate(indices).astype("<u2").ravel()
    ibm = np.zeros((J, 4, 4), dtype="<f4")
    ibm[:] = np.eye(4)
    ibm[:, 3, :3] = -world  # column-major: translation in the last column
    chunks, views, accessors = [], [], []

    def add(arr, target=None):
        off = sum(len(c) for c in chunks)
        data = arr.tobytes()
        chunks.append(data + b"\0" * (-len(data) % 4))
        view = {"buffer": 0, "byteOffset": off, "byteLength": len(data)}
        if target:
            view["target"] = target
        views.append(view)
        return len(views) - 1

    accessors.append({"bufferView": add(pos, 34962), "componentType": 5126, "count": len(pos),
                      "type": "VEC3", "min": [float(x) for x in pos.min(0)],
                      "max": [float(x) for x in pos.max(0)]})
    accessors.append({"bufferView": add(jnt, 34962), "componentType": 5121, "count": len(pos),
                      "type": "VEC4"})
    accessors.append({"bufferView": add(wgt, 34962), "componentType": 5126, "count": len(pos),
                      "type": "VEC4"})
    accessors.append({"bufferView": add(idx, 34963), "componentType": 5123, "count": len(idx),
                      "type": "SCALAR"})
    accessors.append({"bufferView": add(ibm), "componentType": 5126, "count": J, "type": "MAT4"})
    nodes = []
    for j in range(J):
        node = {"name": sk.names[j], "translation": [float(x) for x in sk.offsets[j]]}
        kids = sk.children(j)
        if kids:
            node["children"] = kids
        nodes.append(node)
    nodes.append({"name": "Body", "mesh": 0, "skin": 0})
    roots = [j for j in range(J) if sk.parents[j] < 0]
    doc = {
        "asset": {"version": "2.0", "generator": "geoanim samples/make_samples.py"},
        "scene": 0,
        "scenes": [{"name": "walk", "nodes": roots + [J]}],
        "nodes": nodes,
        "skins": [{"name": "Armature", "joints": list(range(J)), "skeleton": roots[0],
                   "inverseBindMatrices": 4}],
        "meshes": [{"name": "Body", "primitives": [{
            "attributes": {"POSITION": 0, "JOINTS_0": 1, "WEIGHTS_0": 2}, "indices": 3,
            "material": 0}]}],
        "materials": [{"name": "Skin", "pbrMetallicRoughness": {
            "baseColorFactor": [0.8, 0.62, 0.5, 1.0], "metallicFactor": 0.0, "roughnessFactor": 0.8}}],
        "accessors": accessors,
        "bufferViews": views,
        "buffers": [{"byteLength": sum(len(c) for c in chunks)}],
    }
    return _glb(doc, b"".join(chunks))


def write_samples(out_dir: str) -> list:
    written = []
    bvh = write_bvh(make_clip())
    path = os.path.join(out_dir, "walk.bvh")
    with open(path, "wb") as f:
        f.write(bvh)
    written.append(path)
    try:
        from geoanim.io.gltf_write import write_gltf
    except ImportError:
        print("geoanim.io.gltf_write.write_gltf not available: walk.glb not written", file=sys.stderr)
        return written
    # the GLB's animation is what converting walk.bvh gives, written into a
    # skinned model of the same skeleton
    import tempfile
    clip = read_bvh(bvh, path)
    with tempfile.TemporaryDirectory() as tmp:
        base = os.path.join(tmp, "base.glb")
        with open(base, "wb") as f:
            f.write(base_model(clip))
        glb = write_gltf(clip, binary=True, base=base)
    path = os.path.join(out_dir, "walk.glb")
    with open(path, "wb") as f:
        f.write(glb)
    written.append(path)
    return written


def three_animation_model() -> bytes:
    """A GLB with the skinned body of ``walk.glb`` and three animations, "Walk" (the first two
    seconds of the walk), "Run" (the walk at twice the speed) and "Idle" (a fifth of the walk's
    motion around the rest pose, with a root that does not advance)."""
    import tempfile
    from geoanim.io.gltf_write import write_gltf
    clip = read_bvh(write_bvh(make_clip()), "walk.bvh")
    sk = clip.skeleton
    walk = clip.window(0, 121).copy_with(name="Walk")
    run = clip.copy_with(rotations=clip.rotations[::2], translations=clip.translations[::2],
                         name="Run")
    rest = np.broadcast_to(sk.rest_rotations, clip.rotations.shape)
    idle_rot = qm.slerp(rest, clip.rotations, 0.2)
    idle_tra = clip.translations.copy()
    idle_tra[:, 0, 2] = idle_tra[0, 0, 2]
    idle = clip.copy_with(rotations=idle_rot, translations=idle_tra, name="Idle")
    with tempfile.TemporaryDirectory() as tmp:
        cur = os.path.join(tmp, "base.glb")
        with open(cur, "wb") as f:
            f.write(base_model(clip))
        for k, c in enumerate((walk, run, idle)):
            data = write_gltf(c, binary=True, base=cur)
            cur = os.path.join(tmp, f"m{k}.glb")
            with open(cur, "wb") as f:
                f.write(data)
    return data


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", default=HERE, help="output folder (default: the samples folder)")
    args = ap.parse_args(argv)
    os.makedirs(args.out, exist_ok=True)
    for p in write_samples(args.out):
        print(p)
    return 0


if __name__ == "__main__":
    sys.exit(main())
