"""Load a `vfa animate` result into Blender with the clip's frame rate and frame range.

Run it from a shell (``vfa blender-script`` prints this file's path)::

    blender --python "$(vfa blender-script)" -- OUT_DIR               # the .glb (shape keys)
    blender --python "$(vfa blender-script)" -- OUT_DIR --cache AVATAR.obj   # OBJ + Mesh Cache (.pc2)

or in Blender's Scripting tab: open this file, set ``OUT_DIR`` below, and press Run.

What it does: sets the scene's fps to the clip's (``summary.json``'s ``fps``, else the glb's
``extras``; fractional rates such as 29.97 through ``fps_base``), so that one Blender frame is one
animation frame and nothing is blended or stretched; imports ``animation.glb`` (glTF importer,
Y-up to Z-up: its morph targets become shape keys driven by the imported action) or, with
``--cache``, the avatar's OBJ (default axes) with a Mesh Cache modifier reading ``animation.pc2``
with the modifier's **default axes** (the OBJ importer puts its Y-up to Z-up turn in the object's
rotation, so the cache and the mesh data share the file's axes); then sets the frame range to the
animation's frames. ``--check FILE.npz`` (tests) saves the evaluated world-space vertices of the
animation frames listed by ``--frames`` (default: first, second, last).

Blender 3.4's glTF importer uses ``numpy.bool``, which numpy 1.24 removed: this script puts it back.
Debian's Blender runs the system Python 3.11 (its numpy: ``apt-get install python3-numpy``) and
finds that Python's standard library through the ``python3`` on PATH: started from a shell with a
virtual environment or pyenv active, it may miss numpy (``No module named 'numpy'``); start it
from a plain shell.
"""

import json
import os
import sys

import bpy

OUT_DIR = None  # set this when running from Blender's text editor


def _args():
    argv = sys.argv[sys.argv.index("--") + 1:] if "--" in sys.argv else []
    opts = {"out_dir": OUT_DIR, "cache": None, "check": None, "frames": None, "keep": False}
    i = 0
    while i < len(argv):
        a = argv[i]
        if a == "--cache":
            opts["cache"] = argv[i + 1]
            i += 1
        elif a == "--check":
            opts["check"] = argv[i + 1]
            i += 1
        elif a == "--frames":
            opts["frames"] = [int(x) for x in argv[i + 1].split(",")]
            i += 1
        elif a == "--keep-scene":
            opts["keep"] = True
        else:
            opts["out_dir"] = a
        i += 1
    if not opts["out_dir"]:
        raise SystemExit("vfa_import: give the output folder: blender --python vfa_import.py -- OUT_DIR")
    return opts


def _glb_extras(path):
    import struct

    with open(path, "rb") as f:
        head = f.read(20)
        (jlen,) = struct.unpack_from("<I", head, 12)
        return json.loads(f.read(jlen)).get("extras") or {}


def clip_info(out_dir):
    """fps and frame counts of the result in ``out_dir``."""
    info = {}
    glb = os.path.join(out_dir, "animation.glb")
    if os.path.isfile(glb):
        info.update(_glb_extras(glb))
    summary = os.path.join(out_dir, "summary.json")
    if os.path.isfile(summary):
        with open(summary) as f:
            s = json.load(f)
        info["fps"] = s.get("fps", s.get("fps_video", info.get("fps")))
        info["frames_total"] = s.get("frames", info.get("frames_total"))
        info["avatar"] = s.get("avatar")
    if not info.get("fps"):
        raise SystemExit(f"vfa_import: {out_dir}: no fps in summary.json or animation.glb")
    return info


def set_scene_rate(scene, fps):
    whole = max(1, round(fps))
    scene.render.fps = whole
    scene.render.fps_base = whole / float(fps)


def _clear_scene():
    for obj in list(bpy.data.objects):
        bpy.data.objects.remove(obj, do_unlink=True)


def load_glb(out_dir, scene):
    import numpy

    if not hasattr(numpy, "bool"):  # Blender 3.4's glTF importer with numpy >= 1.24
        numpy.bool = bool
    before = set(bpy.data.objects)
    bpy.ops.import_scene.gltf(filepath=os.path.join(out_dir, "animation.glb"))
    objs = [o for o in bpy.data.objects if o not in before and o.type == "MESH"]
    if not objs:
        raise SystemExit("vfa_import: the glb holds no mesh")
    obj = objs[0]
    keys = obj.data.shape_keys
    action = keys.animation_data.action if keys and keys.animation_data else None
    if action is None:
        raise SystemExit("vfa_import: the glb's animation did not import (no shape-key action)")
    start, end = (int(round(x)) for x in action.frame_range)
    return obj, start, end


def load_cache(out_dir, avatar, scene, n_frames):
    before = set(bpy.data.objects)
    bpy.ops.wm.obj_import(filepath=avatar)  # default axes: forward -Z, up Y
    objs = [o for o in bpy.data.objects if o not in before and o.type == "MESH"]
    if len(objs) != 1:
        raise SystemExit(f"vfa_import: {avatar}: expected one mesh, the OBJ importer made {len(objs)}")
    obj = objs[0]
    mod = obj.modifiers.new("vfa animation", "MESH_CACHE")
    mod.cache_format = "PC2"
    mod.filepath = os.path.join(out_dir, "animation.pc2")
    mod.play_mode = "SCENE"
    mod.time_mode = "FRAME"
    mod.frame_start = 0.0  # cache sample k at scene frame k, as the glTF importer keys the glb
    mod.frame_scale = 1.0
    # mod.forward_axis / mod.up_axis stay at their defaults (+Y / +Z): no conversion, see above
    return obj, 0, n_frames - 1


def save_check(path, obj, scene, frames, start):
    import numpy as np

    out = {}
    for k in frames:
        scene.frame_set(start + k)
        dg = bpy.context.evaluated_depsgraph_get()
        ev = obj.evaluated_get(dg)
        me = ev.to_mesh()
        co = np.empty(len(me.vertices) * 3, dtype=np.float64)
        me.vertices.foreach_get("co", co)
        M = np.array(ev.matrix_world, dtype=np.float64)
        co = co.reshape(-1, 3) @ M[:3, :3].T + M[:3, 3]
        ev.to_mesh_clear()
        out[f"frame_{k}"] = co
    out["scene"] = np.array([scene.render.fps, scene.render.fps_base, scene.frame_start, scene.frame_end], float)
    images = [n.image for m in obj.data.materials if m and m.use_nodes for n in m.node_tree.nodes
              if n.type == "TEX_IMAGE" and n.image is not None]
    out["image_sizes"] = np.array([list(i.size) for i in images], dtype=np.int64).reshape(-1, 2)
    np.savez(path, **out)


def main():
    opts = _args()
    out_dir = os.path.abspath(opts["out_dir"])
    info = clip_info(out_dir)
    scene = bpy.context.scene
    if not opts["keep"]:
        _clear_scene()
    set_scene_rate(scene, float(info["fps"]))  # before importing: the glTF importer keys frames at scene fps
    if opts["cache"]:
        n = int(info.get("frames_total") or info.get("frames"))
        obj, start, end = load_cache(out_dir, os.path.abspath(opts["cache"]), scene, n)
    else:
        obj, start, end = load_glb(out_dir, scene)
    scene.frame_start, scene.frame_end = start, end
    scene.frame_set(start)
    print(f"vfa_import: {obj.name}: frames {start}-{end} at {info['fps']:g} fps "
          f"({'Mesh Cache ' + 'animation.pc2' if opts['cache'] else 'animation.glb shape keys'})")
    if opts["check"]:
        frames = opts["frames"] or [0, 1, end - start]
        save_check(opts["check"], obj, scene, frames, start)


if __name__ == "__main__":
    main()
