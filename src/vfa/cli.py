"""The ``vfa`` command line: ``vfa <command> [options]``; ``vfa <command> --help`` for each.

Subcommands live in :mod:`vfa.commands` (one module each). Any :class:`vfa.errors.InputError`
becomes a one-line ``vfa: error: ...`` message and exit code 2.
"""

from __future__ import annotations

import argparse
import contextlib
import importlib
import pkgutil
import sys

from vfa import __version__
from vfa.errors import InputError


def _command_modules() -> dict[str, object]:
    import vfa.commands as pkg

    mods = {}
    for info in sorted(pkgutil.iter_modules(pkg.__path__), key=lambda i: i.name):
        if info.name.startswith("_"):
            continue
        mods[info.name] = importlib.import_module(f"vfa.commands.{info.name}")
    return mods


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="vfa",
        description="Versatile Face Animator: drive any 3D face mesh from an RGBD video.",
    )
    parser.add_argument("--version", action="version", version=f"vfa {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name, mod in _command_modules().items():
        p = sub.add_parser(name.replace("_", "-"), help=mod.HELP, description=mod.HELP)
        mod.add_arguments(p)
        p.add_argument("--verbose", action="store_true",
                       help="show third-party log lines (MediaPipe, TensorFlow Lite, absl)")
        p.set_defaults(_run=mod.run)
    return parser


class Terminated(KeyboardInterrupt):
    """SIGTERM, raised like Ctrl-C so that temporary outputs are cleaned up on the way out."""


def _on_sigterm(signum, frame):
    raise Terminated()


def _catch_sigterm() -> None:
    import signal
    import threading

    if threading.current_thread() is threading.main_thread() and \
            signal.getsignal(signal.SIGTERM) == signal.SIG_DFL:
        signal.signal(signal.SIGTERM, _on_sigterm)


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "command", None):
        parser.print_help()
        return 2
    quiet = contextlib.nullcontext()
    if argv is None:  # the `vfa` program itself (not a call from Python code)
        _catch_sigterm()
        if not args.verbose:
            from vfa.quiet import native_stderr_filtered

            quiet = native_stderr_filtered()
    with quiet:
        return _run(args)


def _run(args) -> int:
    try:
        return int(args._run(args) or 0)
    except InputError as err:
        print(f"vfa: error: {err}", file=sys.stderr)
        return 2
    except Terminated:
        print("vfa: terminated", file=sys.stderr)
        return 143
    except KeyboardInterrupt:
        print("vfa: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
