"""``vfa animate --avatar MESH --driving VIDEO --out DIR``: the whole pipeline."""

from __future__ import annotations

import argparse

from vfa.commands._args import float_range, int_range, vec3

HELP = "animate an avatar mesh from a driving RGBD video (.glb, .pc2, .npz, preview.mp4, viewer.html)"


_angle = float_range(-89.0, 89.0, " degrees")
_count = int_range(1)


def add_common(p: argparse.ArgumentParser) -> None:
    """Options shared by ``vfa animate`` and ``vfa demo``."""
    p.add_argument("--checkpoint", default=None,
                   help="network checkpoint (file or directory from `vfa train`; default: the bundled one)")
    p.add_argument("--motion", choices=["vfa", "landmarks"], default="vfa",
                   help="vfa: the network's dense flow and depth (the paper); landmarks: MediaPipe "
                        "landmarks relative to the first frame (baseline)")
    p.add_argument("--eyes", choices=["landmarks", "network"], default="landmarks",
                   help="--motion vfa: landmarks (default) adds MediaPipe's eyelid motion, relative to "
                        "the eye corners, to the network's on the eyelid controllers (not in the paper: "
                        "the bundled network does not carry blinks); network: the flow alone")
    p.add_argument("--expression", choices=["landmarks", "network"], default="landmarks",
                   help="--motion vfa, a checkpoint with a landmark motion term (not in the paper): landmarks "
                        "(default) adds its term, read from MediaPipe's landmarks of the driving crop, to the "
                        "network's motion magnitudes; network: the paper's encoder alone. No effect on a "
                        "checkpoint without one")
    p.add_argument("--head", choices=["depth", "depth-landmarks", "network"], default="depth",
                   help="--motion vfa: the head's rigid motion from the driving depth (default; robust fit "
                        "of depth-lifted MediaPipe landmarks on the skull refined by ICP on the upper face's "
                        "depth, not in the paper; depth-landmarks: the landmark fit alone) or from the "
                        "network's flow and depth alone")
    p.add_argument("--no-steady", action="store_true",
                   help="--head depth: give the network the driving face as it came (the paper's input) "
                        "instead of steadied: the head's motion measured from the depth undone on each "
                        "frame, so the network sees the first frame's head with only the expression "
                        "changed (default; not in the paper)")
    p.add_argument("--weights", choices=["geodesic", "euclidean"], default="geodesic",
                   help="controller weights (euclidean is the paper's ablation)")
    p.add_argument("--controllers", default=None,
                   help="landmarks file placing the controllers instead of MediaPipe on the render")
    p.add_argument("--yaw", type=_angle, default=0.0, help="turn the avatar's view by this many degrees")
    p.add_argument("--pitch", type=_angle, default=0.0, help="tilt the avatar's view by this many degrees")
    p.add_argument("--front", type=vec3, default=None,
                   help="direction the avatar's face looks towards in the file's coordinates, e.g. "
                        "'0,0,1' (default: detected, see --up)")
    p.add_argument("--up", type=vec3, default=None,
                   help="the avatar's up direction in the file's coordinates, e.g. '0,0,1' for Z-up "
                        "(default: detected: the upright face MediaPipe scores best among views "
                        "from the six axes, turned by 0/90/180/270 degrees)")
    p.add_argument("--units", choices=["m", "cm", "mm", "in"], default=None,
                   help="the avatar file's units (default: detected from its size; outputs are "
                        "always written in the file's units and axes)")
    p.add_argument("--max-frames", type=_count, default=None, help="animate at most this many frames")
    p.add_argument("--glb-max-frames", type=_count, default=600,
                   help="frames stored in the .glb (one morph target each; default 600)")
    p.add_argument("--glb-normals", action="store_true",
                   help="also store every frame's normals in the .glb (twice its size; for players "
                        "that light every frame with the rest normals, such as a plain three.js page)")
    p.add_argument("--batch-size", type=_count, default=4, help="driving frames per network batch")
    p.add_argument("--device", default=None, help="torch device, e.g. cpu or cuda (default: cpu)")
    p.add_argument("--threads", type=_count, default=None,
                   help="torch CPU threads (default: torch's choice; 1 is faster on a busy machine)")
    p.add_argument("--no-preview", action="store_true", help="skip preview.mp4")
    p.add_argument("--no-rebase", action="store_true",
                   help="measure controller motion from the avatar's render instead of from the "
                        "network's output for the first driving frame (the reference pose)")
    p.add_argument("--no-crop", action="store_true",
                   help="driving frames are already face crops (default: crop, except dataset clips)")
    p.add_argument("--flow", choices=["dense", "generator"], default="dense",
                   help="--motion vfa: the flow the avatar follows: the distilled dense flow generator's "
                        "(default, the paper's) or the generator's own final-level flow (ablation)")
    p.add_argument("--smooth-frames", type=float_range(0.0, 10.0), default=None, metavar="SIGMA",
                   help="--motion vfa: smooth the animated vertices over time with a centred Gaussian of "
                        "SIGMA frames (not in the paper; default 1: the output is 2 frames late, its first "
                        "frame unchanged; 0 = off)")
    p.add_argument("--crop-scale", type=float_range(1.0, 4.0), default=None, metavar="S",
                   help="face crop side over MediaPipe's face box (default 1.34: the framing of the "
                        "training clips)")


def options_from(args):
    from vfa.pipeline import AnimateOptions

    extra = {} if args.smooth_frames is None else {"smooth_frames": args.smooth_frames}
    return AnimateOptions(**extra, checkpoint=args.checkpoint, motion=args.motion, eyes=args.eyes, head=args.head,
                          steady=not args.no_steady, flow=args.flow, expression=args.expression,
                          weights=args.weights,
                          controllers=args.controllers, yaw_deg=args.yaw, pitch_deg=args.pitch,
                          front=args.front, up=args.up, units=args.units, max_frames=args.max_frames,
                          glb_max_frames=args.glb_max_frames, glb_normals=args.glb_normals,
                          batch_size=args.batch_size,
                          device=args.device, preview=not args.no_preview, rebase=not args.no_rebase,
                          threads=args.threads,
                          crop_face=False if args.no_crop else None, crop_scale=args.crop_scale)


def describe_frame(f: dict) -> str:
    """One line on the avatar's detected units and axes (``summary['avatar_frame']``)."""
    units = "unknown units" if f["units"] == "unknown" else f["units"]
    how = {"assumed": "assumed: MediaPipe found no face in any view"}.get(f["orientation"], f["orientation"])
    return (f"avatar in {units} (x{f['metres_per_unit']:g} to metres, {f['units_how']}), up "
            f"{f['up_axis']}, front {f['front_axis']} ({how}); outputs in the file's units and axes")


def print_summary(summary: dict, out) -> None:
    if summary.get("avatar_frame"):
        print(describe_frame(summary["avatar_frame"]))
    print(f"animated {summary['frames']} frames at {summary['frames_per_second']:.2f} frames/s "
          f"({summary['frames_without_face']} without a face held the last pose; "
          f"{summary['retarget'].get('frames_fallback', 0)} retarget fallbacks)")
    for name in summary["outputs"]:
        print(f"  {out}/{name}")


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--avatar", required=True, help="avatar mesh: .obj .ply .glb .gltf .stl .off")
    p.add_argument("--driving", required=True,
                   help="driving RGBD video: Azure Kinect .mkv, Record3D .r3d, MMFace4D/VFA clip "
                        "(.../color/<clip>.mp4), or a folder with rgb|color/ and depth/")
    p.add_argument("--out", required=True, help="output directory")
    add_common(p)


def run(args: argparse.Namespace) -> int:
    from vfa.pipeline import animate

    summary = animate(args.avatar, args.driving, args.out, options_from(args))
    print_summary(summary, args.out)
    return 0
