"""``vfa animate --avatar MESH --driving VIDEO --out DIR``: the whole pipeline."""

from __future__ import annotations

import argparse

from vfa.commands._args import float_range, int_range, vec3

HELP = "animate an avatar mesh from a driving RGBD video (.glb, .pc2, .npz, preview.mp4)"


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
    p.add_argument("--head", choices=["depth", "network"], default="depth",
                   help="--motion vfa: the head's rigid motion from the driving depth (default; robust fit "
                        "of depth-lifted MediaPipe landmarks on the skull, not in the paper) or from the "
                        "network's flow and depth alone")
    p.add_argument("--weights", choices=["geodesic", "euclidean"], default="geodesic",
                   help="controller weights (euclidean is the paper's ablation)")
    p.add_argument("--controllers", default=None,
                   help="landmarks file placing the controllers instead of MediaPipe on the render")
    p.add_argument("--yaw", type=_angle, default=0.0, help="turn the avatar's view by this many degrees")
    p.add_argument("--pitch", type=_angle, default=0.0, help="tilt the avatar's view by this many degrees")
    p.add_argument("--front", type=vec3, default=None,
                   help="direction the avatar's face looks towards, e.g. '0,0,1' (default: estimated)")
    p.add_argument("--max-frames", type=_count, default=None, help="animate at most this many frames")
    p.add_argument("--glb-max-frames", type=_count, default=600,
                   help="frames stored in the .glb (one morph target each; default 600)")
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


def options_from(args):
    from vfa.pipeline import AnimateOptions

    return AnimateOptions(checkpoint=args.checkpoint, motion=args.motion, eyes=args.eyes, head=args.head,
                          weights=args.weights,
                          controllers=args.controllers, yaw_deg=args.yaw, pitch_deg=args.pitch,
                          front=args.front, max_frames=args.max_frames,
                          glb_max_frames=args.glb_max_frames, batch_size=args.batch_size,
                          device=args.device, preview=not args.no_preview, rebase=not args.no_rebase,
                          threads=args.threads,
                          crop_face=False if args.no_crop else None)


def print_summary(summary: dict, out) -> None:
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
