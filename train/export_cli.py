"""``usseg-export``: not yet available (see the training issue)."""

import sys


def main(argv=None) -> int:
    print("usseg-export: not yet available", file=sys.stderr)
    raise SystemExit(1)
