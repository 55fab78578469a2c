"""The ``telestitch`` command line: align, stitch, bench, serve."""

from __future__ import annotations

import argparse
import sys

from bench import align as bench_align
from bench import drive as bench_drive
from bench import encode as bench_encode
from bench import safety as bench_safety
from bench import serve as bench_serve
from bench import stitch as bench_stitch
from stitching import commands as stitching_commands

from . import health as health_command
from . import serve as serve_command
from .control import command as ground_command


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="telestitch",
        description="Stitch a forward wide-angle and a downward fisheye camera into one video.",
    )
    sub = parser.add_subparsers(dest="command", required=True)
    stitching_commands.add_align_command(sub)
    stitching_commands.add_stitch_command(sub)
    bench = sub.add_parser("bench", help="measure quality and speed").add_subparsers(
        dest="bench", required=True
    )
    bench_align.add_command(bench)
    bench_stitch.add_command(bench)
    bench_drive.add_command(bench)
    bench_serve.add_command(bench)
    bench_encode.add_command(bench)
    bench_safety.add_command(bench)
    serve_command.add_command(sub)
    ground_command.add_command(sub)
    health_command.add_command(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    return int(args.func(args) or 0)


if __name__ == "__main__":
    sys.exit(main())
