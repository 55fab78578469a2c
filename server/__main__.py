"""``python -m server [--config FILE] [--host HOST] [--port PORT]``: the same as
``telestitch serve``."""

from __future__ import annotations

import argparse
import sys

from . import serve

if __name__ == "__main__":
    parser = argparse.ArgumentParser(prog="python -m server", description="Run the live service.")
    sub = parser.add_subparsers(dest="command")
    serve.add_command(sub)
    argv = sys.argv[1:]
    if not argv or argv[0] != "serve":
        argv = ["serve", *argv]
    args = parser.parse_args(argv)
    sys.exit(args.func(args))
