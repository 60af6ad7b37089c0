"""``usseg-data``: one sub-command per module (see ``usseg.cli_util.subcommand_main``)."""

from __future__ import annotations

import argparse

from usseg.cli_util import build_subcommand_parser, subcommand_main

COMMANDS = [
    "usseg.data_tools.simulate",
    "usseg.data_tools.import_images",
    "usseg.data_tools.import_mcap",
    "usseg.data_tools.import_video",
    "usseg.data_tools.annotations",
    "usseg.data_tools.qa",
    "usseg.data_tools.splits",
    "usseg.data_tools.merge",
    "usseg.data_tools.stats",
    "usseg.data_tools.export_nnunet",
    "usseg.data_tools.prelabel",
    "usseg.data_tools.vessel_free",
]
DESCRIPTION = "usseg-data: make, import, annotate and check ultrasound vessel datasets"


def build_parser() -> argparse.ArgumentParser:
    return build_subcommand_parser("usseg-data", DESCRIPTION, COMMANDS)


def run(argv: list[str] | None = None) -> int:
    """The command with one-line errors; returns the exit code."""
    return subcommand_main("usseg-data", DESCRIPTION, COMMANDS, argv)


def main(argv: list[str] | None = None) -> int:
    raise SystemExit(run(argv))
