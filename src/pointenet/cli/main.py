"""The ``pointenet`` command: one sub-command per file in this package."""

from __future__ import annotations

import argparse
import sys

from .. import __version__
from . import eval as eval_cmd
from . import bench, detect, export, info, predict, train

COMMANDS = (train, eval_cmd, predict, info, bench, export, detect)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="pointenet", description="PointeNet point cloud analysis")
    parser.add_argument("--version", action="version", version=f"pointenet {__version__}")
    sub = parser.add_subparsers(dest="command", required=True)
    for cmd in COMMANDS:
        cmd.add_parser(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    from ..engine.runtime import tune_allocator

    tune_allocator()
    try:
        return int(args.run(args) or 0)
    except (ValueError, FloatingPointError, ImportError, OSError) as err:
        print(f"pointenet {args.command}: error: {err}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("pointenet: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
