"""``vfa render MESH --out DIR``: an RGBD render of a mesh, framed like a face crop."""

from __future__ import annotations

import argparse

from vfa.commands._args import float_range, int_range, vec3

HELP = "render a mesh to color.png, depth.png (uint16 mm) and camera.json"


_size = int_range(16, 8192)
_fov = float_range(1.0, 120.0, " degrees")


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("mesh", help="mesh file: .obj .ply .glb .gltf .stl .off")
    p.add_argument("--out", required=True, help="output directory")
    p.add_argument("--size", type=_size, default=256, help="image width and height in pixels (default 256)")
    p.add_argument("--fov-deg", type=_fov, default=20.0, help="vertical field of view in degrees (default 20)")
    p.add_argument("--fill", type=float, default=0.85, help="fraction of the image the mesh spans (default 0.85)")
    p.add_argument("--front", type=vec3, default=None,
                   help="direction the face looks towards in the file's coordinates, e.g. '0,0,1' "
                        "(default: detected, as vfa animate does)")
    p.add_argument("--up", type=vec3, default=None,
                   help="the mesh's up direction in the file's coordinates, e.g. '0,0,1' (default: "
                        "detected; '0,1,0' when MediaPipe finds no face in any view)")
    p.add_argument("--units", choices=["m", "cm", "mm", "in"], default=None,
                   help="the mesh file's units (default: detected from its size, as vfa animate does)")
    p.add_argument("--light", type=vec3, default=None,
                   help="camera-space direction towards the light (default '-0.3,-0.45,-1')")
    p.add_argument("--shading", choices=["smooth", "flat", "none"], default="smooth")


def run(args: argparse.Namespace) -> int:
    import json

    import numpy as np
    from PIL import Image

    from vfa.errors import InputError
    from vfa.geometry.camera import frame_mesh
    from vfa.geometry.mesh import load_mesh
    from vfa.geometry.orientation import detect_avatar_frame, internal_front, to_internal_mesh
    from vfa.geometry.render import Light, Renderer

    if not 0.05 <= args.fill <= 1.5:
        raise InputError(f"--fill must be between 0.05 and 1.5, got {args.fill}")
    from vfa.outputs import OutputSet, check_out_dir

    out = check_out_dir(args.out)  # before any work
    file_mesh = load_mesh(args.mesh)
    try:  # units and orientation: the same rule as vfa animate
        frame = detect_avatar_frame(file_mesh, up=args.up, front=args.front, units=args.units)
    except ValueError as err:
        raise InputError(str(err), args.mesh) from None
    mesh = to_internal_mesh(file_mesh, frame)
    camera = frame_mesh(mesh.vertices, args.size, args.size, front=internal_front(mesh, args.front is not None),
                        up=(0.0, 1.0, 0.0),
                        fov_deg=args.fov_deg, fill=args.fill, faces=mesh.faces)
    light = Light() if args.light is None else Light(direction=args.light)
    result = Renderer(mesh).render(camera, light=light, shading=args.shading)

    depth_mm = np.round(result.depth.astype(np.float64) * 1000.0)
    if depth_mm.max() > 65535:
        raise InputError(
            f"depth reaches {depth_mm.max() / 1000:.1f} m, beyond the 65.535 m a uint16 mm PNG holds "
            f"(read as {frame.units}; give its units with --units)", args.mesh)
    meta = {
        "mesh": str(args.mesh),
        "image_size": [camera.width, camera.height],
        "depth_scale_m": 0.001,
        "depth_units": "depth.png value * depth_scale_m = camera z in metres (0 = background)",
        **camera.to_dict(),
        # the camera sees the mesh in metres, up +Y, face towards +Z: X_world = mesh_to_world @ [X_file, 1]
        "mesh_to_world": np.block([[frame.scale * frame.R, np.zeros((3, 1))],
                                   [np.zeros((1, 3)), np.ones((1, 1))]]).tolist(),
        "mesh_frame": frame.to_dict(),
    }
    with OutputSet(out, ("color.png", "depth.png", "camera.json")) as o:  # one unit
        Image.fromarray(result.color).save(o.dir / "color.png", format="PNG")
        Image.fromarray(depth_mm.astype(np.uint16)).save(o.dir / "depth.png", format="PNG")
        (o.dir / "camera.json").write_text(json.dumps(meta, indent=2))
        o.commit()
    print(f"wrote {out / 'color.png'}, {out / 'depth.png'}, {out / 'camera.json'} "
          f"({mesh.n_vertices} vertices, {len(mesh.faces)} faces, {mesh.n_components} connected "
          f"component(s), {int(result.mask.sum())} pixels on the mesh)")
    from vfa.commands.animate import describe_frame

    print(describe_frame(frame.to_dict()).replace("; outputs in the file's units and axes", ""))
    return 0
