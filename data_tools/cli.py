"""``usseg-data``: one sub-command per module.

Each module in ``COMMANDS`` provides ``add_parser(subparsers)`` which registers
its sub-command and sets ``func`` (args -> exit code) as the parser default.
"""

from __future__ import annotations

import argparse
import importlib

from usseg.cli_util import run_cli

COMMANDS = [
    "data_tools.simulate",
    "data_tools.import_images",
    "data_tools.import_mcap",
    "data_tools.import_video",
    "data_tools.annotations",
    "data_tools.qa",
    "data_tools.splits",
    "data_tools.merge",
    "data_tools.stats",
    "data_tools.export_nnunet",
    "data_tools.prelabel",
]


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="usseg-data", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for mod in COMMANDS:
        importlib.import_module(mod).add_parser(sub)
    return parser


def _main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    return args.func(args)


def main(argv=None) -> int:
    raise SystemExit(run_cli(_main, argv))
