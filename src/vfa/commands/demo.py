"""``vfa demo``: animate the bundled stylised avatar from the bundled driving clip."""

from __future__ import annotations

import argparse

HELP = "animate the bundled avatar from the bundled RGBD clip with the bundled checkpoint"


def add_arguments(p: argparse.ArgumentParser) -> None:
    from vfa.commands.animate import add_common

    p.add_argument("--out", default="vfa-demo", help="output directory (default ./vfa-demo)")
    add_common(p)


def demo_paths():
    """(avatar mesh, driving clip) shipped in the package."""
    from importlib import resources
    from pathlib import Path

    root = Path(str(resources.files("vfa") / "assets" / "demo"))
    avatar = root / "avatar.obj"
    clips = sorted((root / "driving").glob("*/*/color/*.mp4"))
    return avatar, (clips[0] if clips else None)


def run(args: argparse.Namespace) -> int:
    from vfa.commands.animate import options_from, print_summary
    from vfa.errors import InputError
    from vfa.pipeline import animate

    avatar, driving = demo_paths()
    if not avatar.exists() or driving is None:
        raise InputError("this install has no demo data (src/vfa/assets/demo); rebuild it with "
                         "`python scripts/make_demo_assets.py`")
    print(f"avatar:  {avatar}\ndriving: {driving}")
    summary = animate(avatar, driving, args.out, options_from(args))
    print_summary(summary, args.out)
    print(f"open {args.out}/preview.mp4 (driving | animated color | animated depth | avatar), "
          f"or import {args.out}/animation.glb into Blender or three.js")
    return 0
