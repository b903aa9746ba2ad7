"""``vfa view OUT_DIR``: serve a ``vfa animate`` output folder on 127.0.0.1 and print the URL of
its ``viewer.html`` (the animated avatar in the browser, in sync with ``preview.mp4``)."""

from __future__ import annotations

import argparse

HELP = "look at a `vfa animate` result in the browser (serves OUT_DIR/viewer.html on 127.0.0.1)"


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("out_dir", metavar="OUT_DIR", help="a folder written by `vfa animate` / `vfa demo`")
    p.add_argument("--port", type=int, default=0, help="port on 127.0.0.1 (default: a free one)")
    p.add_argument("--truth", metavar="NPZ",
                   help="ground-truth positions (T, V, 3) in the avatar's vertex order (`positions` or "
                        "`vertices` in an .npz, or an .npy): turns on the error heat map (mm, for an avatar in metres)")
    p.add_argument("--seconds", type=float, default=None,
                   help="stop serving after this many seconds (default: until Ctrl-C)")
    p.add_argument("--open", action="store_true", help="also open the page in the default browser")


def run(args: argparse.Namespace) -> int:
    import time

    from vfa.errors import InputError
    from vfa.export.serve import ViewerServer, load_truth

    server = ViewerServer(args.out_dir, port=args.port)
    try:
        if args.truth:
            try:
                server.set_truth(load_truth(args.truth))
            except ValueError as err:
                raise InputError(str(err), args.truth) from None
        url = server.url
        print(f"serving {server.root} on {url}  (Ctrl-C stops)", flush=True)
        if server.generated:
            print("  (no viewer.html in the folder: serving one made from animation.glb)", flush=True)
        if args.open:
            import webbrowser

            webbrowser.open(url)
        thread = server.start()
        deadline = None if args.seconds is None else time.monotonic() + args.seconds
        while thread.is_alive() and (deadline is None or time.monotonic() < deadline):
            time.sleep(0.2)
    finally:
        server.close()
    return 0
