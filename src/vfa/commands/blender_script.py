"""``vfa blender-script``: print the path of the Blender import script shipped in the package."""

from __future__ import annotations

import argparse

HELP = "print the path of the Blender script that loads a result with its fps and frame range"


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.epilog = ('use: blender --python "$(vfa blender-script)" -- OUT_DIR [--cache AVATAR.obj]')


def script_path():
    from importlib import resources
    from pathlib import Path

    return Path(str(resources.files("vfa") / "blender" / "vfa_import.py"))


def run(args: argparse.Namespace) -> int:
    print(script_path())
    return 0
