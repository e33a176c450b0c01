"""The `bevpf` command line: one console script, one module per subcommand.

Each module in `app.commands` has `NAME`, `HELP` and `register(parser)`, which adds its arguments
and sets `func(args) -> int`. The list below is explicit: adding a command is one line.
"""

from __future__ import annotations

import argparse
import sys

from app.commands import ate, bench, console, dataset, export, log, map, replay, robustness, run, train, world
from app.commands import eval as eval_command

COMMANDS = [ate, log, dataset, map, train, world, run, eval_command, robustness, bench, export, replay, console]


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="bevpf",
        description="BEV-Patch-PF: geo-localize a ground robot on an aerial orthophoto.",
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for module in COMMANDS:
        module.register(sub.add_parser(module.NAME, help=module.HELP, description=module.HELP))
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except (ValueError, FileNotFoundError, OSError) as exc:
        # Library errors carry the file, topic or key at fault; print them without a traceback.
        print(f"bevpf {args.command}: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
