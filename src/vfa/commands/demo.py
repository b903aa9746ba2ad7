"""``vfa demo``: animate the bundled avatar (or, with ``--stylised``, the stylised head) from the bundled driving clip."""

from __future__ import annotations

import argparse

HELP = "animate the bundled avatar from the bundled RGBD clip with the bundled checkpoint"

AVATARS = {False: "avatar.obj", True: "stylised.obj"}


def add_arguments(p: argparse.ArgumentParser) -> None:
    from vfa.commands.animate import add_common

    p.add_argument("--out", default="vfa-demo", help="output directory (default ./vfa-demo)")
    p.add_argument("--stylised", action="store_true",
                   help="the stylised non-human head instead of the remeshed face (out of the "
                        "default checkpoint's training distribution: expect weaker motion)")
    add_common(p)


def demo_paths(stylised: bool = False):
    """(avatar mesh, driving clip) shipped in the package."""
    from importlib import resources
    from pathlib import Path

    root = Path(str(resources.files("vfa") / "assets" / "demo"))
    avatar = root / AVATARS[stylised]
    clips = sorted((root / "driving").glob("*/*/color/*.mp4"))
    return avatar, (clips[0] if clips else None)


def run(args: argparse.Namespace) -> int:
    from vfa.commands.animate import options_from, print_summary
    from vfa.errors import InputError
    from vfa.pipeline import animate

    avatar, driving = demo_paths(args.stylised)
    if not avatar.exists() or driving is None:
        raise InputError("this install has no demo data (src/vfa/assets/demo); rebuild it with "
                         "`python scripts/make_demo_assets.py`")
    print(f"avatar:  {avatar}\ndriving: {driving}")
    summary = animate(avatar, driving, args.out, options_from(args))
    print_summary(summary, args.out)
    if "preview.mp4" in summary["outputs"]:
        print(f"watch {args.out}/preview.mp4 (driving | animated color | animated depth | avatar)")
    print(f"look at it in the browser: vfa view {args.out}")
    print(f"open it in Blender: blender --python \"$(vfa blender-script)\" -- {args.out}  (animation.glb; "
          f"or add --cache {avatar} for the OBJ + animation.pc2 Mesh Cache)")
    return 0
