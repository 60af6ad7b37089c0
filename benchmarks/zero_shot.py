"""Zero-shot: the simulation-only pre-training, scored on real recordings, over several training seeds.

    python benchmarks/zero_shot.py [--data DIR] [--out outputs/zero_shot] [--seeds 0,1,2] [--ensemble K]
        [--checkpoint best.pt|last.pt|last.pt:optimiser] [--frames 1600] [--frames-per-sweep 8] [--steps 800] [--sim-seed 11]
        [--weight-ema DECAY] [--mirror] [--curve] [--vessel-free DIR] [--preset NAME] [--torch-threads N]
        [-- extra usseg-data simulate options]

The first two stages of ``scripts/train_carotid.sh``: its simulated neck views (``NECK``, the same options;
``--frames`` of them, ``--frames-per-sweep`` per scene (8), ``--sim-seed``, 10 % beside the artery), then
``usseg-train`` for ``--steps`` steps with each training seed (``--weight-ema``: its moving average of the
weights is the model; ``--preset``: that network, not usseg-train's default). Each seed's best.pt (the
checkpoint the recipe fine-tunes from) is exported and scored with ``usseg-eval segment`` on every recording
of ``--data`` (blob tracking within a recording), and on ``--vessel-free`` views (``usseg-data
vessel-free``; ``--track none``) when given: how many of them the model reports a vessel in. The spread
between seeds is part of the result: the goal (issue 12) is a mean of recordings >= 0.85 and a worst
recording >= 0.75 with every seed.

``--ensemble K`` also scores consecutive groups of K seeds as one model (``usseg-export onnx`` with K
checkpoints: the mean of their probabilities), e.g. ``--seeds 0,1,2,3,4,5,6,7,8 --ensemble 3`` gives three
independent 3-member ensembles beside the nine single trainings. One simulation-only training is a draw: on
the same scenes, seeds differ by up to 0.17 in mean Dice on the real recordings and a recording can fail in one
seed and not in the next; the mean of several is what holds.

Runs one training at a time (two side by side on a 2-core machine are each ~5.5x slower) and resumes: a seed
already scored is kept, a killed training continues. Writes ``OUT/summary.json``, ``OUT/table.md`` and
``OUT/zero_shot.png`` (Dice per recording and seed); per seed ``OUT/pre_sK/`` (checkpoints, ``real.json``).
``--checkpoint last.pt`` scores the end of each schedule instead (trainings already done are reused) and
writes the same files with a ``_last`` suffix: best.pt is chosen on simulated validation frames, which can
pick a step that is far worse on real ones. ``--checkpoint last.pt:optimiser`` scores, for runs trained with
``--weight-ema``, the optimiser's own weights of the same last step (``_last_optimiser`` files): the average and
the weights it averages, from one training. ``--mirror`` scores each model with test-time mirroring
(``usseg-export onnx --mirror``: the mean of the net on the frame and on its left-right flip), from the same
trainings, into files with a further ``_mirror`` suffix. ``model.onnx`` in a seed's folder is the export scored
last. ``--curve`` has each training keep its model every 100 steps (``usseg-train --keep-every``) and scores
every one of them: the real-data Dice along the schedule, per seed (``curve.md``, ``curve.json``,
``zero_shot_curve.png``), which shows how much of one seed's number is the step it happened to stop at.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
from carotid_cv import DEFAULT_DATA, train_command, vessel_free_score  # benchmarks/ is the script's folder
from label_efficiency import main_one_line, recordings_of, score, short, steps_done

from usseg.atomic import atomic_write_json, atomic_write_text
from usseg.cli_util import run_cli
from usseg.errors import UsageError
from usseg.model import PRESETS
from usseg.train.checkpoint import load_checkpoint, save_checkpoint
from usseg.train.trainer import snapshots

# scripts/train_carotid.sh's NECK array (tests/test_sim_to_real_tools.py checks that the two agree)
NECK = ["--scene", "neck", "--appearance", "scanner", "--workers", "2", "--radius-mm", "2.5:5.5", "--gain-db=-20:4",
        "--dynamic-range-db", "55:95", "--tilt-deg", "0:25", "--quiet"]  # fmt: skip
GOALS = {"mean": 0.85, "worst": 0.75}
OPTIMISER = "last.pt:optimiser"  # --checkpoint choice: last.pt's train_model


def parse_seeds(text: str) -> list[int]:
    try:
        seeds = [int(v) for v in text.split(",") if v.strip()]
    except ValueError:
        raise UsageError(f"--seeds {text!r}: expected whole numbers separated by commas, e.g. 0,1,2") from None
    if not seeds or len(set(seeds)) != len(seeds) or min(seeds) < 0:
        raise UsageError(f"--seeds {text!r}: give at least one seed, each >= 0 and once")
    return seeds


def simulate(out: Path, frames: int, seed: int, extra: list[str], per_sweep: int = 8) -> Path:
    """The recipe's simulated pre-training views (skipped when ``out`` is complete; ``simulate`` resumes)."""
    if not (out / "dataset.json").is_file():
        exe = Path(sys.executable).parent
        subprocess.run(
            [str(exe / "usseg-data"), "simulate", "--out", str(out), *NECK, "--n", str(frames),
             "--frames-per-sweep", str(per_sweep), "--seed", str(seed), "--no-vessel-rate", "0.1", *extra],
            check=True,
        )  # fmt: skip
    return out


CURVE_EVERY = 100  # --curve: a snapshot at every validation of the pre-training


def pretrain(
    run: Path,
    sim: Path,
    steps: int,
    seed: int,
    threads: int,
    weight_ema: float = 0.0,
    curve: bool = False,
    preset: str = "",
) -> None:
    if steps_done(run) >= steps:
        return
    resume = ["--resume"] if (run / "last.pt").exists() else []
    options = (
        (["--weight-ema", str(weight_ema)] if weight_ema else [])
        + (["--keep-every", str(CURVE_EVERY)] if curve else [])
        + (["--preset", preset] if preset else [])
    )
    with open(run.parent / f"{run.name}_train.log", "a") as log:
        subprocess.run(
            [*train_command(threads), "--data", str(sim), "--out", str(run), "--max-steps", str(steps),
             "--val-every", str(CURVE_EVERY), "--seed", str(seed), "--no-progress", *options, *resume],
            check=True, stdout=log, stderr=subprocess.STDOUT,
        )  # fmt: skip


def ensembles_of(seeds: list[int], k: int) -> list[list[int]]:
    """Consecutive groups of ``k`` seeds (none for k = 1)."""
    if k < 1 or len(seeds) % k:
        raise UsageError(
            f"--ensemble {k}: the {len(seeds)} seeds must split into groups of {k}; give a multiple of {k} seeds "
            f"(e.g. --seeds {','.join(map(str, range(3 * k)))} for three ensembles)"
        )
    return [seeds[i : i + k] for i in range(0, len(seeds), k)] if k > 1 else []


def label(row: dict) -> str:
    return f"seed {row['seed']}" if "seed" in row else "ensemble " + "+".join(map(str, row["seeds"]))


def seed_row(seed: int | list[int], dice: dict[str, float], free: dict | None, minutes: float) -> dict:
    vals = list(dice.values())
    return {("seeds" if isinstance(seed, list) else "seed"): seed, "dice_per_recording": dice, "mean_of_recordings": float(np.mean(vals)),
            "worst": float(min(vals)), "vessel_free": free, "minutes": minutes,
            "meets_goal": bool(np.mean(vals) >= GOALS["mean"] and min(vals) >= GOALS["worst"])}  # fmt: skip


TAGS = {"best.pt": "", "last.pt": "_last", OPTIMISER: "_last_optimiser"}


def checkpoint_file(run: Path, choice: str) -> str:
    """The file name of ``choice`` in ``run``; for OPTIMISER, ``last_optimiser.pt`` is written from last.pt:
    its ``train_model`` (the optimiser's weights of a --weight-ema run) as the model."""
    if choice != OPTIMISER:
        return choice
    ckpt = load_checkpoint(run / "last.pt")
    if "train_model" not in ckpt:
        raise UsageError(
            f"{run / 'last.pt'}: trained without --weight-ema, so its model is the optimiser's; use --checkpoint last.pt"
        )
    rest = {k: v for k, v in ckpt.items() if k not in ("format", "model", "train_model")}
    save_checkpoint(run / "last_optimiser.pt", {**rest, "model": ckpt["train_model"]})
    return "last_optimiser.pt"


def scored_row(folder: Path, tag: str, seed: int | list[int], members: list[Path] | None, a, seconds: float) -> dict:
    """Score ``folder``'s checkpoint (or the ensemble of ``members``') on the real recordings and the vessel-free
    views, and keep the row as ``folder/zero_shot{tag}.json`` (what a resumed run reads back)."""
    for run in members or [folder]:  # every member gets the file; its name is the same in each
        name = checkpoint_file(run, a.checkpoint)
    dice = score(folder, a.data, a.data, None, checkpoint=name, name=f"real{tag}", members=members, mirror=a.mirror)
    free = vessel_free_score(folder, a.vessel_free, None, f"vessel_free{tag}") if a.vessel_free else None
    row = seed_row(seed, dice, free, seconds / 60)
    atomic_write_json(folder / f"zero_shot{tag}.json", row)
    return row


def curve_of(run: Path, a) -> dict[int, dict[str, float]]:
    """Dice per recording of every snapshot of ``run`` (``--curve``), by step; each is scored once and kept as
    ``run/curve/stepNNNNNN/dice{_mirror}.json``."""
    kept = snapshots(run)
    if not kept:
        raise UsageError(f"{run}: its training kept no snapshots (it ran without --curve); use a new --out for --curve")
    suffix = "_mirror" if a.mirror else ""
    curve = {}
    for step, path in kept.items():
        folder = run / "curve" / path.stem
        done = folder / f"dice{suffix}.json"
        if not done.is_file():
            folder.mkdir(parents=True, exist_ok=True)
            dice = score(
                folder, a.data, a.data, None, checkpoint=str(path.resolve()), name=f"real{suffix}", mirror=a.mirror
            )
            atomic_write_json(done, dice)
            (folder / "model.onnx").unlink(missing_ok=True)  # the snapshot stays and exports again in seconds
        curve[step] = json.loads(done.read_text())
    return curve


def curve_md(curves: dict[int, dict[int, dict[str, float]]]) -> str:
    """Per seed and step: Dice per recording, mean, worst; then the mean over seeds at each step."""
    first = next(iter(next(iter(curves.values())).values()))
    recs = list(first)
    lines = ["| seed | step | " + " / ".join(short(r) for r in recs) + " | mean of recordings | worst |",
             "|---|---|---|---|---|"]  # fmt: skip
    for seed, curve in curves.items():
        for step, dice in curve.items():
            v = list(dice.values())
            lines.append(f"| {seed} | {step} | " + " / ".join(f"{dice[r]:.3f}" for r in recs)
                         + f" | {np.mean(v):.3f} | {min(v):.3f} |")  # fmt: skip
    steps = sorted(set.intersection(*(set(c) for c in curves.values())))
    lines += ["", "| step | " + " | ".join(map(str, steps)) + " |", "|---|" + "---|" * len(steps)]
    means = [np.mean([np.mean(list(c[s].values())) for c in curves.values()]) for s in steps]
    lines.append("| mean over seeds | " + " | ".join(f"{m:.3f}" for m in means) + " |")
    return "\n".join(lines) + "\n"


def plot_curve(curves: dict[int, dict[int, dict[str, float]]], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(9, 3.4), sharey=True)
    for ax, (what, stat) in zip(axes, (("mean of recordings", np.mean), ("worst recording", np.min))):
        for seed, curve in curves.items():
            ax.plot(
                list(curve), [stat(list(d.values())) for d in curve.values()], marker="o", ms=3, label=f"seed {seed}"
            )
        ax.axhline(GOALS["mean" if stat is np.mean else "worst"], color="k", ls="--", lw=0.8, label="goal")
        ax.set_xlabel("pre-training step")
        ax.set_title(f"zero-shot Dice along the schedule: {what}", fontsize=9)
        ax.set_ylim(0, 1)
    axes[0].set_ylabel("Dice on the real recordings")
    axes[1].legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def table_md(rows: list[dict]) -> str:
    recs = list(rows[0]["dice_per_recording"])
    head = (
        "| model | "
        + " / ".join(short(r) for r in recs)
        + " | mean of recordings | worst | vessel-free views with a vessel |"
    )
    lines = [head, "|---|---|---|---|---|"]
    for r in rows:
        free = r["vessel_free"]
        lines.append(
            f"| {label(r)} | " + " / ".join(f"{r['dice_per_recording'][k]:.3f}" for k in recs)
            + f" | {r['mean_of_recordings']:.3f} | {r['worst']:.3f} | "
            + (f"{free['with_vessel']}/{free['frames']}" if free else "") + " |"
        )  # fmt: skip
    lines.append("")
    for kind, group in kinds(rows):
        means = [r["mean_of_recordings"] for r in group]
        sd = f" (SD {np.std(means, ddof=1):.3f})" if len(means) > 1 else ""
        met = sum(r["meets_goal"] for r in group)
        lines.append(
            f"Mean over {kind} {np.mean(means):.3f}{sd}, worst recording {min(r['worst'] for r in group):.3f}; goal "
            f"(mean >= {GOALS['mean']}, worst >= {GOALS['worst']}) met by {met} of {len(group)} {kind}."
        )
    return "\n".join(lines) + "\n\n"


def kinds(rows: list[dict]) -> list[tuple[str, list[dict]]]:
    singles = [r for r in rows if "seed" in r]
    ensembles = [r for r in rows if "seeds" in r]
    return [(k, g) for k, g in (("single seeds", singles), ("ensembles", ensembles)) if g]


def plot(rows: list[dict], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    recs = list(rows[0]["dice_per_recording"])
    panels = kinds(rows)
    fig, axes = plt.subplots(len(panels), 1, figsize=(6.8, 3.2 + 2.6 * (len(panels) - 1)), squeeze=False)
    for ax, (kind, group) in zip(axes[:, 0], panels):
        w = 0.8 / len(group)
        for i, r in enumerate(group):
            x = np.arange(len(recs)) + (i - (len(group) - 1) / 2) * w
            ax.bar(
                x, [r["dice_per_recording"][k] for k in recs], w, label=f"{label(r)} ({r['mean_of_recordings']:.3f})"
            )
        ax.set_xticks(range(len(recs)), [short(k) for k in recs], fontsize=8)
        ax.axhline(GOALS["mean"], color="k", ls="--", lw=0.8, label=f"goal: mean {GOALS['mean']}")
        ax.axhline(GOALS["worst"], color="grey", ls=":", lw=0.8, label=f"goal: worst {GOALS['worst']}")
        ax.set_ylim(0, 1)
        ax.set_ylabel("Dice (simulation only)")
        ax.set_title(f"zero-shot on the real recordings: {kind}", fontsize=9)
        ax.legend(fontsize=6.5, loc="upper center", bbox_to_anchor=(0.5, -0.12), ncol=4, frameon=False)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv: list[str]) -> int:
    extra = argv[argv.index("--") + 1 :] if "--" in argv else []
    argv = argv[: argv.index("--")] if "--" in argv else argv
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", type=Path, default=DEFAULT_DATA, help="labelled real recordings to score on")
    ap.add_argument("--out", type=Path, default=Path("outputs/zero_shot"))
    ap.add_argument("--seeds", default="0,1,2", help="training seeds (default 0,1,2)")
    ap.add_argument("--ensemble", type=int, default=1, metavar="K", help="also score groups of K seeds as one model")
    ap.add_argument(
        "--checkpoint",
        choices=tuple(TAGS),
        default="best.pt",
        help="which checkpoint of each training to score (default best.pt, the one the recipe fine-tunes from; "
        f"last.pt: the end of the schedule; {OPTIMISER}: the optimiser's own weights at the end of a --weight-ema "
        "run, not their average; scores of each are kept apart, with a _last or _last_optimiser suffix)",
    )
    ap.add_argument("--frames", type=int, default=1600, help="simulated frames (default: the recipe's 1600)")
    ap.add_argument(
        "--frames-per-sweep", type=int, default=8, help="views per simulated scene (default: the recipe's 8)"
    )
    ap.add_argument("--steps", type=int, default=800, help="pre-training steps (default: the recipe's 800)")
    ap.add_argument("--sim-seed", type=int, default=11, help="seed of the simulated views (default: the recipe's 11)")
    ap.add_argument("--vessel-free", type=Path, default=None, metavar="DIR", help="real vessel-free views to score")
    ap.add_argument("--torch-threads", type=int, default=0, help="threads per training run (0: the trainer's default)")
    ap.add_argument(
        "--weight-ema", type=float, default=0.0, metavar="DECAY", help="usseg-train --weight-ema (default 0: off)"
    )
    ap.add_argument("--mirror", action="store_true", help="score with test-time mirroring (usseg-export onnx --mirror)")
    ap.add_argument(
        "--preset", default="", choices=("", *sorted(PRESETS)), help="network preset (default: usseg-train's)"
    )
    ap.add_argument(
        "--curve",
        action="store_true",
        help=f"keep a snapshot of each training every {CURVE_EVERY} steps and score them all: Dice along the "
        "schedule per seed (curve.md, curve.json, zero_shot_curve.png; _mirror with --mirror)",
    )
    a = ap.parse_args(argv)
    seeds = parse_seeds(a.seeds)
    groups = ensembles_of(seeds, a.ensemble)
    tag = TAGS[a.checkpoint] + ("_mirror" if a.mirror else "")
    if a.checkpoint == OPTIMISER and not a.weight_ema:
        raise UsageError(f"--checkpoint {OPTIMISER} needs runs trained with --weight-ema (give the same as theirs)")
    if not 0 <= a.weight_ema < 1:
        raise UsageError(f"--weight-ema {a.weight_ema}: must be within [0, 1) (0: off), e.g. 0.995")
    if a.frames_per_sweep < 1 or a.frames < a.frames_per_sweep or a.steps < 1:
        raise UsageError(
            "--frames must be at least --frames-per-sweep (one scene), --frames-per-sweep and --steps at least 1"
        )
    if not (a.data / "images").is_dir():
        raise UsageError(f"--data {a.data}: no images/ folder (is ../shared present?); give a labelled folder")
    recordings_of(a.data)  # one clear line for a folder without recordings, before any simulation
    if a.vessel_free is not None and not (a.vessel_free / "images").is_dir():
        raise UsageError(f"--vessel-free {a.vessel_free}: no images/ folder; make one with usseg-data vessel-free")
    plan = {"frames": a.frames, "steps": a.steps, "sim_seed": a.sim_seed, "neck": NECK, "simulate_args": extra,
            "data": str(a.data), **({"weight_ema": a.weight_ema} if a.weight_ema else {}),
            **({"frames_per_sweep": a.frames_per_sweep} if a.frames_per_sweep != 8 else {}),
            **({"preset": a.preset} if a.preset else {})}  # fmt: skip
    a.out.mkdir(parents=True, exist_ok=True)
    plan_path = a.out / "plan.json"
    if plan_path.is_file() and json.loads(plan_path.read_text()) != plan:
        raise UsageError(
            f"{a.out}: holds a zero-shot run with other settings ({plan_path}); use another --out or the same options"
        )
    atomic_write_json(plan_path, plan)
    sim = simulate(a.out / "sim", a.frames, a.sim_seed, extra, a.frames_per_sweep)
    rows = []
    for k, seed in enumerate(seeds, 1):
        run = a.out / f"pre_s{seed}"
        if (run / f"zero_shot{tag}.json").is_file():
            rows.append(json.loads((run / f"zero_shot{tag}.json").read_text()))
            continue
        todo = f"{a.steps} steps of pre-training" if steps_done(run) < a.steps else f"scoring its {a.checkpoint}"
        print(f"[{k}/{len(seeds)}] seed {seed}: {todo} ...", flush=True)
        t0 = time.perf_counter()
        pretrain(run, sim, a.steps, seed, a.torch_threads, a.weight_ema, a.curve, a.preset)
        row = scored_row(run, tag, seed, None, a, time.perf_counter() - t0)
        rows.append(row)
        print(
            "    " + " ".join(f"{short(r)} {v:.3f}" for r, v in row["dice_per_recording"].items())
            + f" | mean {row['mean_of_recordings']:.3f}, worst {row['worst']:.3f} ({row['minutes']:.1f} min)",
            flush=True,
        )  # fmt: skip
    for k, group in enumerate(groups, 1):
        folder = a.out / ("ens_s" + "_".join(map(str, group)) + tag)
        if (folder / "zero_shot.json").is_file():
            rows.append(json.loads((folder / "zero_shot.json").read_text()))
            continue
        folder.mkdir(exist_ok=True)
        members = [a.out / f"pre_s{seed}" for seed in group]
        minutes = sum(r["minutes"] for r in rows if r.get("seed") in group)
        row = scored_row(folder, "", group, members, a, 60 * minutes)
        rows.append(row)
        print(f"[ensemble {k}/{len(groups)}] {label(row)}: mean {row['mean_of_recordings']:.3f}, worst "
              f"{row['worst']:.3f}", flush=True)  # fmt: skip
    summary = {**plan, "checkpoint": a.checkpoint, "mirror": a.mirror, "goals": GOALS, "seeds": [r for r in rows if "seed" in r],
               "ensembles": [r for r in rows if "seeds" in r]}  # fmt: skip
    outs = [a.out / f"summary{tag}.json", a.out / f"table{tag}.md", a.out / f"zero_shot{tag}.png"]
    atomic_write_json(outs[0], summary)
    atomic_write_text(outs[1], table_md(rows))
    plot(rows, outs[2])
    print(table_md(rows) + "-> " + ", ".join(map(str, outs)))
    if a.curve:
        suffix = "_mirror" if a.mirror else ""
        print(f"scoring the snapshots of {len(seeds)} trainings ...", flush=True)
        curves = {seed: curve_of(a.out / f"pre_s{seed}", a) for seed in seeds}
        couts = [a.out / f"curve{suffix}.json", a.out / f"curve{suffix}.md", a.out / f"zero_shot_curve{suffix}.png"]
        atomic_write_json(couts[0], {str(s): {str(k): v for k, v in c.items()} for s, c in curves.items()})
        atomic_write_text(couts[1], curve_md(curves))
        plot_curve(curves, couts[2])
        print(curve_md(curves) + "-> " + ", ".join(map(str, couts)))
    return 0


if __name__ == "__main__":
    raise SystemExit(run_cli(lambda argv: main_one_line(argv, main), sys.argv[1:]))
