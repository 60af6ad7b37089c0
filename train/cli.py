"""``usseg-train``: train the GroupNorm U-Net on one or more usseg dataset folders.

    usseg-train --data DIR [--data DIR2 ...] --out RUN [--preset realtime|fast|paper] [--max-steps N]
                [--epochs N] [--max-minutes M] [--init CKPT] [--resume] [--seed S]

Writes RUN/best.pt, RUN/last.pt, RUN/config.json, RUN/split.json, RUN/log.csv,
RUN/tb/ (TensorBoard), RUN/loss.png (Fig. 7) and RUN/augment_preview.png.
Multi-GPU / multi-node: ``torchrun --nproc_per_node N -m usseg.train.cli ...``.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from usseg.cli_util import UsageError, run_cli
from usseg.losses import LOSSES
from usseg.model import PRESETS

from .trainer import DEFAULTS, DEVICES, SPLITS, ConfigError, TrainConfig, Trainer

D = DEFAULTS  # every default below is the TrainConfig field's
# TrainConfig fields whose option is not --FIELD-WITH-DASHES: (option, argparse dest)
OPTION_OF = {
    "input_hw": ("--input-size", "input_size"),
    "p_affine": ("--affine", "affine"),
    "affine_translate": ("--affine", "affine"),
    "affine_scale": ("--affine", "affine"),
}


def _hw(hw: tuple[int, int]) -> str:
    return f"{hw[0]}x{hw[1]}"


def _affine(p: float, shift: float, scale: tuple[float, float]) -> str:
    return f"{p:g},{shift:g},{scale[0]:g}:{scale[1]:g}"


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="usseg-train", description=__doc__.splitlines()[0])
    g = p.add_argument_group("data")
    g.add_argument(
        "--data", action="append", required=True, metavar="DIR", help="dataset folder (images/, masks/); repeatable"
    )
    g.add_argument("--out", required=True, type=Path, metavar="RUN", help="run folder for checkpoints, logs and plots")
    g.add_argument(
        "--split",
        default=D.split,
        choices=SPLITS,
        help="90/10 split by recording/sweep (default), by frame (the paper), or the manifest's split column",
    )
    g.add_argument("--val-fraction", type=float, default=D.val_fraction, help="validation share (default %(default)s)")
    g.add_argument(
        "--holdout", default="", metavar="REC[,REC]", help="recordings to leave out entirely (leave-one-out tests)"
    )
    g.add_argument(
        "--input-size", default=_hw(D.input_hw), metavar="HxW", help="network input size (default %(default)s)"
    )
    g.add_argument("--no-augment", action="store_true", help="train without augmentation")
    g.add_argument(
        "--affine",
        default=_affine(D.p_affine, D.affine_translate, D.affine_scale),
        metavar="P,SHIFT,LO:HI",
        help="geometric augmentation: probability, +- shift as a fraction of the image, scale range "
        "(default %(default)s; few real recordings want more, e.g. 0.8,0.2,0.7:1.3)",
    )
    g.add_argument(
        "--workers", type=int, default=D.workers, help="DataLoader workers (default %(default)s: 2-core machines)"
    )
    m = p.add_argument_group("model")
    m.add_argument(
        "--preset",
        default=None,
        help=f"network preset: {', '.join(sorted(PRESETS))} (default {D.preset}; with --init: the checkpoint's)",
    )
    m.add_argument("--base-channels", type=int, default=D.base_channels, help="override the preset's base width")
    m.add_argument(
        "--init", type=Path, default=None, metavar="CKPT", help="start from this checkpoint's weights (fine-tuning)"
    )
    o = p.add_argument_group("optimisation")
    o.add_argument(
        "--batch-size", type=int, default=D.batch_size, help="batch per process (default %(default)s, as the paper)"
    )
    o.add_argument("--lr", type=float, default=D.lr, help="Adam learning rate (default %(default)s)")
    o.add_argument("--loss", default=D.loss, choices=sorted(LOSSES), help="Eq. 1 soft dice (default) or dice + BCE")
    o.add_argument(
        "--plateau-window",
        type=int,
        default=D.plateau_window,
        help="iterations per step of the lr rule (/10 when the loss changes < 1e-4 for 10 steps); default %(default)s",
    )
    o.add_argument(
        "--final-decay",
        type=float,
        default=D.final_decay,
        metavar="FRACTION",
        help="lr / 10 for the last FRACTION of the run's budget (default %(default)s; 0: the paper's rule only)",
    )
    o.add_argument(
        "--weight-ema",
        type=float,
        default=D.weight_ema,
        metavar="DECAY",
        help="keep an exponential moving average of the weights with this decay per step and deliver it "
        "(validation, best.pt's and last.pt's model, export); 0 (default): off; e.g. 0.995",
    )
    o.add_argument("--epochs", type=int, default=D.epochs, help="stop after N epochs (0: no limit)")
    o.add_argument("--max-steps", type=int, default=D.max_steps, help="stop after N steps (0: no limit)")
    o.add_argument(
        "--max-minutes", type=float, default=D.max_minutes, help="stop after M minutes of training (0: no limit)"
    )
    o.add_argument(
        "--val-every", type=int, default=D.val_every, help="validate + checkpoint every N steps (0: every epoch)"
    )
    o.add_argument(
        "--keep-every",
        type=int,
        default=D.keep_every,
        metavar="N",
        help="also keep the model of every N-th step in RUN/snapshots/ (a multiple of --val-every; default 0: off)",
    )
    o.add_argument("--seed", type=int, default=D.seed)
    o.add_argument("--device", default=D.device, choices=DEVICES)
    o.add_argument("--no-amp", action="store_true", help="disable mixed precision on CUDA")
    o.add_argument("--resume", action="store_true", help="continue RUN from its last.pt (same options)")
    o.add_argument("--no-progress", action="store_true", help="no progress bar")
    return p


def parse_hw(text: str) -> tuple[int, int]:
    try:
        h, w = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise UsageError(f"--input-size {text!r}: expected HxW, e.g. 256x256") from None
    return h, w


def parse_affine(text: str) -> tuple[float, float, tuple[float, float]]:
    try:
        p, shift, scale = text.split(",")
        lo, hi = (float(v) for v in scale.split(":"))
        p, shift = float(p), float(shift)
    except ValueError:
        raise UsageError(f"--affine {text!r}: expected P,SHIFT,LO:HI, e.g. 0.8,0.2,0.7:1.3") from None
    if not (0 <= p <= 1 and 0 <= shift < 0.5 and 0 < lo <= hi):
        raise UsageError(f"--affine {text!r}: need 0 <= P <= 1, 0 <= SHIFT < 0.5 and 0 < LO <= HI")
    return p, shift, (lo, hi)


def option_error(e: ConfigError, args: argparse.Namespace) -> UsageError:
    """A TrainConfig range error as the command line spells it: ``--batch-size 0: must be >= 1``."""
    spelled = [OPTION_OF.get(f, ("--" + f.replace("_", "-"), f)) for f in e.fields]
    if len(spelled) > 1:
        return UsageError(f"{' / '.join(o for o, _ in spelled)}: {e.rule}")
    option, dest = spelled[0]
    return UsageError(f"{option} {getattr(args, dest, e.value)}: {e.rule}")


def config_from_args(args: argparse.Namespace) -> TrainConfig:
    """The run's TrainConfig, every value range-checked (nothing is read or written before)."""
    p_affine, shift, scale = parse_affine(args.affine)
    preset = args.preset or ("from-init" if args.init else D.preset)
    if preset != "from-init" and preset not in PRESETS:
        raise UsageError(f"unknown preset {preset!r}; choose one of {', '.join(sorted(PRESETS))}")
    cfg = TrainConfig(
        data=tuple(str(Path(d)) for d in args.data),
        out=str(args.out),
        preset=preset,
        base_channels=args.base_channels,
        input_hw=parse_hw(args.input_size),
        batch_size=args.batch_size,
        lr=args.lr,
        plateau_window=args.plateau_window,
        loss=args.loss,
        final_decay=args.final_decay,
        weight_ema=args.weight_ema,
        keep_every=args.keep_every,
        epochs=args.epochs,
        max_steps=args.max_steps,
        max_minutes=args.max_minutes,
        val_every=args.val_every,
        val_fraction=args.val_fraction,
        split=args.split,
        holdout=tuple(h for h in args.holdout.split(",") if h),
        seed=args.seed,
        augment=not args.no_augment,
        p_affine=p_affine,
        affine_translate=shift,
        affine_scale=scale,
        workers=args.workers,
        amp=not args.no_amp,
        device=args.device,
        init=str(args.init) if args.init else None,
        progress=not args.no_progress,
    )
    try:
        return cfg.validate()
    except ConfigError as e:
        raise option_error(e, args) from None


def _main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    cfg = config_from_args(args)
    result = Trainer(cfg, resume=args.resume).run()
    print(
        f"done: {result['step']} steps, best validation Dice {result['best_dice']:.4f}, "
        f"{result['wall_s'] / 60:.1f} min -> {result['out']}/best.pt"
    )
    return 0


def run(argv: list[str] | None = None) -> int:
    """The command with one-line errors; returns the exit code."""
    return run_cli(_main, argv)


def main(argv: list[str] | None = None) -> int:
    raise SystemExit(run(argv))


if __name__ == "__main__":
    main()
