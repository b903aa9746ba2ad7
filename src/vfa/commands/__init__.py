"""One module per ``vfa`` subcommand.

Each module defines ``HELP`` (one line), ``add_arguments(parser)`` and ``run(args) -> int``.
Keep the top of these modules light (argparse only): heavy imports (torch, mediapipe) go
inside ``run`` so that ``vfa --help`` stays instant. ``cli.py`` discovers the modules here.
"""
