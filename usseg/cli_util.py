"""Small helpers shared by the command lines: one-line errors, A:B ranges."""

from __future__ import annotations

import argparse
import sys
from collections.abc import Callable


class UsageError(Exception):
    """A problem the user fixes by changing the command line or input files."""


def run_cli(main: Callable[[list[str] | None], int], argv: list[str] | None = None) -> int:
    """Run ``main``; turn expected errors into one line on stderr and exit code 2."""
    from .dataset import DatasetError
    from .settings import SettingsError

    try:
        return int(main(argv) or 0)
    except (UsageError, DatasetError, SettingsError, FileNotFoundError, PermissionError, NotADirectoryError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("interrupted; re-run the same command to continue", file=sys.stderr)
        return 130


def parse_range(text: str, name: str) -> tuple[float, float]:
    """'7.6' -> (7.6, 7.6); '6:8.5' -> (6.0, 8.5). A fixed value pins the setting."""
    try:
        parts = [float(p) for p in str(text).split(":")]
    except ValueError:
        raise argparse.ArgumentTypeError(f"--{name} {text!r}: expected a number or a range A:B") from None
    if len(parts) == 1:
        return parts[0], parts[0]
    if len(parts) != 2 or parts[0] > parts[1]:
        raise argparse.ArgumentTypeError(f"--{name} {text!r}: expected A:B with A <= B")
    return parts[0], parts[1]


def parse_choices(text: str, name: str) -> tuple[float, ...]:
    """'4,7.5' -> (4.0, 7.5): a set of values to draw from."""
    try:
        return tuple(float(p) for p in str(text).split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"--{name} {text!r}: expected numbers separated by commas") from None
