"""``usseg-export onnx``: checkpoint -> verified ONNX model with embedded metadata.

    usseg-export onnx --checkpoint RUN/best.pt [--checkpoint RUN2/best.pt ...] --out model.onnx [--mirror]
        [--fp16] [--int8 --calibration DIR]

Several ``--checkpoint`` give one model whose probability is the mean of theirs
(an ensemble: its zero-shot Dice varies less from draw to draw than one
simulation-only training's, at the members' summed latency). ``--mirror`` also
averages in each member's prediction on the frame flipped left-right (test-time
mirroring, twice the latency). The fp32 model is
always written (after verification). ``--fp16`` and
``--int8`` add ``MODEL.fp16.onnx`` / ``MODEL.int8.onnx`` beside it and report
their Dice change on the calibration / validation folder and their latency.
"""

from __future__ import annotations

import argparse
import math
from pathlib import Path

from usseg.cli_util import UsageError, subcommand_main
from usseg.dataset import open_dataset
from usseg.outputs import check_file_writable

from .export import MASK_TOLERANCE, TOLERANCE, export_checkpoint

DESCRIPTION = __doc__.splitlines()[0]
COMMANDS = ["usseg.train.export_cli"]  # one sub-command, onnx (add_parser below)


def add_parser(subparsers) -> None:
    p = subparsers.add_parser("onnx", help="export a checkpoint to ONNX (verified against PyTorch)")
    p.add_argument(
        "--checkpoint",
        required=True,
        type=Path,
        action="append",
        help="usseg-train checkpoint (best.pt / last.pt); repeat it for one model that averages the members' "
        "vessel probabilities (e.g. simulation-only trainings with different --seed)",
    )
    p.add_argument("--out", required=True, type=Path, help="output .onnx path (written only if verification passes)")
    p.add_argument(
        "--mirror",
        action="store_true",
        help="average each network's probability with that of the frame flipped left-right (twice the latency)",
    )
    p.add_argument(
        "--tolerance",
        type=float,
        default=TOLERANCE,
        help="max |logit difference| relative to the logits' scale, max(1, max |logit|) (default %(default)s)",
    )
    p.add_argument(
        "--mask-tolerance",
        type=float,
        default=MASK_TOLERANCE,
        help="share of pixels whose thresholded masks may differ (default %(default)s)",
    )
    p.add_argument(
        "--verify-data",
        type=Path,
        default=None,
        metavar="DIR",
        help="verify on frames of this dataset instead of synthetic B-mode-like frames",
    )
    p.add_argument("--fp16", action="store_true", help="also write MODEL.fp16.onnx and report its Dice change/latency")
    p.add_argument("--int8", action="store_true", help="also write a static int8 MODEL.int8.onnx (needs --calibration)")
    p.add_argument("--calibration", type=Path, help="dataset folder for int8 calibration and the Dice comparison")
    p.add_argument("--threads", type=int, default=2, help="onnxruntime threads for the latency report")
    p.set_defaults(func=run_onnx)


def run_onnx(args: argparse.Namespace) -> int:
    for flag, value in (("--tolerance", args.tolerance), ("--mask-tolerance", args.mask_tolerance)):
        if not (math.isfinite(value) and value >= 0):
            raise UsageError(f"{flag} {value}: must be a finite number >= 0")
    if args.threads < 1:
        raise UsageError(f"--threads {args.threads}: must be >= 1")
    if args.int8 and args.calibration is None:
        raise UsageError("--int8 needs --calibration DIR (a dataset folder with images/ and masks/)")
    for suffix, wanted in ((".fp16.onnx", args.fp16), (".int8.onnx", args.int8)):
        if wanted:
            check_file_writable(args.out.with_suffix(suffix))
    for folder in (args.verify_data, args.calibration):  # read before the work, not after model.onnx is written
        if folder is not None:
            open_dataset(folder)
    export_checkpoint(
        args.checkpoint,
        args.out,
        tolerance=args.tolerance,
        verify_data=args.verify_data,
        mask_tolerance=args.mask_tolerance,
        mirror=args.mirror,
    )
    if args.fp16 or args.int8:
        from .variants import export_variants

        export_variants(args.out, fp16=args.fp16, int8=args.int8, data=args.calibration, threads=args.threads)
    return 0


def run(argv: list[str] | None = None) -> int:
    """The command with one-line errors; returns the exit code."""
    return subcommand_main("usseg-export", DESCRIPTION, COMMANDS, argv)


def main(argv: list[str] | None = None) -> int:
    raise SystemExit(run(argv))


if __name__ == "__main__":
    main()
