"""Carotid Dice on recordings a model has never seen: cross-validation by recording.

    python benchmarks/carotid_cv.py --name NAME [--init CKPT | --init none] [--steps 1200] [--folds 3|loro]
                                    [--affine 0.8,0.2,0.7:1.3] [--data DIR] [--out outputs/carotid_cv]
                                    [--vessel-free DIR [--train-negatives [--negatives-steps 150]
                                    [--negatives-extra DIR]]] [--sim-free DIR] [--mirror]
                                    [-- extra usseg-train args]

For every fold, trains on the other recordings (``usseg-train --holdout``,
every frame of them: ``--split frame``; the fine-tuning step budget and
``--affine`` of ``scripts/train_carotid.sh`` by default), exports the last checkpoint to ONNX
and scores the held-out recordings with ``usseg-eval segment`` (blob tracking
within a recording, as the paper). Runs are step-budgeted, so the numbers do
not depend on machine load. ``--folds 3`` (default) uses three fixed groups
of the six carotid_momot_dev recordings (90 / 36 / 51 frames); ``loro``
leaves one recording out at a time. Prints and writes (``OUT/NAME/summary.json``,
``OUT/NAME/per_recording.png``) Dice per recording, their mean and the
frame-weighted mean. An existing fold is re-scored, not re-trained.

``--vessel-free DIR`` (``usseg-data vessel-free``) also reports, per
fold, the share of the held-out recordings' vessel-free views in which the
model reports a vessel (``--track none``). ``--train-negatives`` adds the
recipe's last stage to every fold: ``--negatives-steps`` (150) of dice + BCE at
lr 3e-4 on the fold's training recordings, their vessel-free views
(``--holdout`` keeps the held-out ones out) and ``--negatives-extra DIR``
(e.g. simulated vessel-free frames); the usseg-train options after ``--`` apply
to the first stage only. ``--sim-free DIR`` scores a simulated vessel-free set
the same way with every fold's model. ``--mirror`` exports every fold's model with test-time mirroring
(``usseg-export onnx --mirror``, ``model_mirror.onnx``) and scores it into ``*_mirror`` files (``summary_mirror.json``,
``per_recording_mirror.png``): trained folds are reused, so plain and mirrored come from the same weights.
"""

from __future__ import annotations

import argparse
import csv
import json
import subprocess
import sys
from pathlib import Path

import numpy as np

from usseg.dataset import open_dataset
from usseg.grouping import recording_of

DEFAULT_DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "carotid_momot_dev"
THREE_FOLDS = [
    ["202201121748100022VAS"],
    ["202201121805150026VAS", "202201121807410028VAS"],
    ["202201121752220024VAS", "202201121806070027VAS", "202201121808450029VAS"],
]


#: what to give when a split by recording finds fewer than two (label_efficiency says it too)
TWO_RECORDINGS = "a --data folder whose manifest names at least two (a sequence or recording column, or sweep_id)"


def recordings(data: Path) -> list[str]:
    """The dataset's recordings by the rule usseg-train's --holdout splits by (usseg.grouping)."""
    return sorted(set(recording_of(open_dataset(data)).values()))


def train_command(threads: int) -> list[str]:
    """usseg-train, or the same with ``threads`` torch threads (the trainer takes every core). One thread helps
    when other jobs hold cores; two trainings side by side on a 2-core machine were each 5.5x slower than one
    alone (README, label efficiency), so run them one at a time."""
    if threads <= 0:
        return [str(Path(sys.executable).parent / "usseg-train")]
    shim = f"import os, sys; os.cpu_count = lambda: {threads}; from usseg.train.cli import main; main(sys.argv[1:])"
    return [sys.executable, "-c", shim]


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    extra = argv[argv.index("--") + 1 :] if "--" in argv else []
    argv = argv[: argv.index("--")] if "--" in argv else argv
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--name", required=True)
    ap.add_argument("--init", default="none", help="checkpoint to fine-tune from, or 'none' (from scratch)")
    ap.add_argument("--steps", type=int, default=1200)
    ap.add_argument("--affine", default="0.8,0.2,0.7:1.3", help="usseg-train --affine (default: the recipe's)")
    ap.add_argument("--folds", default="3", choices=["3", "loro"])
    ap.add_argument("--data", type=Path, default=DEFAULT_DATA)
    ap.add_argument("--out", type=Path, default=Path("outputs/carotid_cv"))
    ap.add_argument("--checkpoint", default="last.pt", choices=["last.pt", "best.pt"])
    ap.add_argument(
        "--torch-threads", type=int, default=0, help="threads per training run (0: the trainer's default, all cores)"
    )
    ap.add_argument("--vessel-free", type=Path, default=None, metavar="DIR", help="vessel-free views by recording")
    ap.add_argument(
        "--train-negatives",
        action="store_true",
        help="then fine-tune on the other recordings' frames and vessel-free views with dice + BCE (the recipe's stage)",
    )
    ap.add_argument("--negatives-steps", type=int, default=150, help="steps of that stage (default 150)")
    ap.add_argument(
        "--negatives-extra", type=Path, action="append", default=[], metavar="DIR", help="more negatives (repeatable)"
    )
    ap.add_argument("--sim-free", type=Path, default=None, metavar="DIR", help="simulated vessel-free frames to score")
    ap.add_argument("--mirror", action="store_true", help="score with test-time mirroring (usseg-export onnx --mirror)")
    a = ap.parse_args(argv)
    tag = "_mirror" if a.mirror else ""
    model = f"model{tag}.onnx"
    if a.negatives_extra and not a.train_negatives:
        print("error: --negatives-extra needs --train-negatives", file=sys.stderr)
        return 2
    if a.train_negatives and a.vessel_free is None:
        print("error: --train-negatives needs --vessel-free DIR (usseg-data vessel-free)", file=sys.stderr)
        return 2
    for d in (a.vessel_free, a.sim_free):
        if d is not None and not (d / "images").is_dir():
            print(f"error: {d}: no images/ folder; give a dataset folder of vessel-free frames", file=sys.stderr)
            return 2
    if not (a.data / "images").is_dir():
        print(f"error: {a.data}: no images/ folder; give a dataset folder (is ../shared present?)", file=sys.stderr)
        return 2
    recs = recordings(a.data)
    if len(recs) < 2:
        print(f"error: {a.data}: {len(recs)} recording; a split by recording needs {TWO_RECORDINGS}", file=sys.stderr)
        return 2
    folds = THREE_FOLDS if a.folds == "3" else [[r] for r in recs]
    missing = sorted({r for f in folds for r in f} - set(recs))
    if missing:
        print(f"error: {a.data}: recordings {missing} are not in its manifest; use --folds loro", file=sys.stderr)
        return 2
    exe = Path(sys.executable).parent
    root = a.out / a.name
    root.mkdir(parents=True, exist_ok=True)
    init = [] if a.init == "none" else ["--init", a.init]
    dice: dict[str, list[float]] = {}
    free: dict[str, list[dict]] = {"real": [], "sim": []}
    for k, hold in enumerate(folds):
        run = root / f"fold{k}"
        if not (run / a.checkpoint).exists():
            with open(root / f"fold{k}_train.log", "w") as log:
                subprocess.run(
                    [
                        *train_command(a.torch_threads),
                        "--data",
                        str(a.data),
                        "--out",
                        str(run),
                        "--holdout",
                        ",".join(hold),
                        "--split",
                        "frame",
                        "--max-steps",
                        str(a.steps),
                        "--val-every",
                        "100",
                        "--seed",
                        "0",
                        "--no-progress",
                        "--affine",
                        a.affine,
                        *init,
                        *extra,
                    ],
                    check=True,
                    stdout=log,
                    stderr=subprocess.STDOUT,
                )
        final = run / a.checkpoint
        if a.train_negatives:
            final = negatives_stage(a, run, hold, root / f"fold{k}_negatives.log")
        subprocess.run(
            [
                str(exe / "usseg-export"),
                "onnx",
                "--checkpoint",
                str(final),
                "--out",
                str(run / model),
                "--verify-data",
                str(a.data),
                *(["--mirror"] if a.mirror else []),
            ],
            check=True,
            stdout=subprocess.DEVNULL,
        )
        subprocess.run(
            [
                str(exe / "usseg-eval"),
                "segment",
                "--model",
                str(run / model),
                "--data",
                str(a.data),
                "--groups",
                ",".join(hold),
                "--json",
                str(run / f"heldout{tag}.json"),
                "--no-progress",
            ],
            check=True,
            stdout=subprocess.DEVNULL,
        )
        with open(run / f"heldout{tag}_per_image.csv", newline="") as f:
            for r in csv.DictReader(f):
                dice.setdefault(r["recording"], []).append(float(r["dice"]))
        real = (
            vessel_free_score(run, a.vessel_free, hold, f"vessel_free_heldout{tag}", model) if a.vessel_free else None
        )
        if real is not None:
            free["real"].append(real)
        if a.sim_free is not None:
            free["sim"].append(vessel_free_score(run, a.sim_free, None, f"vessel_free_sim{tag}", model))
    per = {r: float(np.mean(v)) for r, v in sorted(dice.items())}
    every = np.concatenate([np.asarray(v) for v in dice.values()])
    summary = {
        "name": a.name,
        "init": a.init,
        "steps": a.steps,
        "affine": a.affine,
        "folds": folds,
        "train_args": extra,
        "checkpoint": a.checkpoint,
        "mirror": a.mirror,
        "negatives": (
            {
                "vessel_free": str(a.vessel_free),
                "extra": [str(d) for d in a.negatives_extra],
                "steps": a.negatives_steps,
            }
            if a.train_negatives
            else None
        ),
        "dice_per_recording": per,
        "n_per_recording": {r: len(v) for r, v in dice.items()},
        "dice_mean_of_recordings": float(np.mean(list(per.values()))),
        "dice_frame_weighted": float(every.mean()),
        "dice_sd_frames": float(every.std(ddof=1)),
    }
    for kind, scores in free.items():
        if scores:
            summary[f"vessel_free_{kind}"] = pooled_false_positives(scores)
    from usseg.atomic import atomic_write_json

    atomic_write_json(root / f"summary{tag}.json", summary)
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6.4, 3.2))
    ax.bar(range(len(per)), list(per.values()), color="tab:blue")
    ax.set_xticks(range(len(per)), [f"{r[-7:-3]}\n(n={len(dice[r])})" for r in per], fontsize=8)
    ax.axhline(0.93, color="k", ls="--", lw=0.8, label="goal 0.93")
    ax.axhline(0.90, color="grey", ls=":", lw=0.8, label="baseline ~0.90")
    ax.set_ylim(0.6, 1.0)
    ax.set_ylabel("Dice, unseen recording")
    ax.set_title(
        f"{a.name}{' (mirrored)' if a.mirror else ''}: mean {summary['dice_mean_of_recordings']:.3f}", fontsize=9
    )
    ax.legend(fontsize=7, loc="lower right")
    fig.tight_layout()
    fig.savefig(root / f"per_recording{tag}.png", dpi=110)
    print(
        f"{a.name}: "
        + " ".join(f"{r[-7:-3]} {v:.3f}" for r, v in per.items())
        + f" | mean of recordings {summary['dice_mean_of_recordings']:.4f}, frame-weighted "
        f"{summary['dice_frame_weighted']:.4f} -> {root / f'summary{tag}.json'}"
    )
    for kind in free:
        if f"vessel_free_{kind}" in summary:
            v = summary[f"vessel_free_{kind}"]
            print(f"  {kind} vessel-free frames with a vessel: {v['with_vessel']} / {v['frames']} ({v['rate']:.3f})")
    return 0


def negatives_stage(a: argparse.Namespace, run: Path, hold: list[str], log_path: Path) -> Path:
    """``scripts/train_carotid.sh``'s last stage: from the fold's model, a short dice + BCE fine-tune on its
    training recordings plus their vessel-free views (and ``--negatives-extra``) at lr 3e-4. Returns its last.pt."""
    stage = run / "negatives"
    if not (stage / "last.pt").exists():
        extra_data = [x for d in [a.vessel_free, *a.negatives_extra] for x in ("--data", str(d))]
        with open(log_path, "w") as log:
            subprocess.run(
                [*train_command(a.torch_threads), "--data", str(a.data), *extra_data, "--out", str(stage),
                 "--holdout", ",".join(hold), "--split", "frame", "--init", str(run / a.checkpoint),
                 "--max-steps", str(a.negatives_steps), "--val-every", "50", "--seed", "0", "--no-progress",
                 "--affine", a.affine, "--lr", "3e-4", "--loss", "dice_bce"],
                check=True, stdout=log, stderr=subprocess.STDOUT,
            )  # fmt: skip
    return stage / "last.pt"


def vessel_free_score(
    run: Path, frames: Path, hold: list[str] | None, name: str, model: str = "model.onnx"
) -> dict | None:
    """How many of ``frames`` ``run/model`` reports a vessel in: those of the ``hold`` recordings (None when they
    have none: a recording may have no room for a vessel-free view), or all of them; kept as ``run/name.json``."""
    groups = []
    if hold is not None:
        have = sorted(set(recording_of(open_dataset(frames)).values()) & set(hold))
        if not have:
            return None
        groups = ["--groups", ",".join(have)]
    exe = Path(sys.executable).parent
    subprocess.run(
        [str(exe / "usseg-eval"), "segment", "--model", str(run / model), "--data", str(frames), *groups,
         "--json", str(run / f"{name}.json"), "--no-progress", "--track", "none"],
        check=True, stdout=subprocess.DEVNULL,
    )  # fmt: skip
    s = json.loads((run / f"{name}.json").read_text())
    n = int(s["n_vessel_free"])
    return {"rate": s["false_positive_rate"], "frames": n, "with_vessel": int(round(s["false_positive_rate"] * n))}


def pooled_false_positives(scores: list[dict]) -> dict:
    """Vessel-free frames with a vessel over every fold (held-out views are each fold's own)."""
    frames = sum(s["frames"] for s in scores)
    hits = sum(s["with_vessel"] for s in scores)
    return {"with_vessel": hits, "frames": frames, "rate": hits / frames if frames else float("nan"),
            "per_fold": [s["rate"] for s in scores]}  # fmt: skip


if __name__ == "__main__":
    from usseg.cli_util import run_cli  # a bad dataset folder is one line, not a traceback

    raise SystemExit(run_cli(main, sys.argv[1:]))
