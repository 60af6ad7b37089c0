"""How many labels does a real recording need? Dice on held-out recordings against the labels used.

    python benchmarks/label_efficiency.py --pretrain CKPT [--data DIR] [--out outputs/label_efficiency]
        [--recordings 1,2,3,5] [--frames 5,10,30] [--draws 3] [--steps 600] [--affine 0.8,0.2,0.7:1.3]
        [--inits pretrained,scratch] [--vessel-free DIR [--train-negatives [--negatives-steps 150]
        [--negatives-extra DIR]]] [--cotrain SIM [--cotrain-ratio 1]] [--mirror] [--only ID,...]
        [--torch-threads N] [-- extra usseg-train options]

Two experiments on a folder of labelled recordings (``sequence`` / ``recording``
of its manifest; split and scored by recording, never by frame):

* **recordings**: fine-tune on N whole recordings (every frame), score every
  other recording. N = 1 and N = R - 1 use every choice of the training (held-out)
  recordings; other N use ``--draws`` random choices (seeded, distinct).
* **frames**: fine-tune on K frames of ONE recording, evenly spaced along it in
  acquisition order with a random phase, score the other recordings; ``--draws``
  choices of (recording with at least K frames, phase).

Each choice is fine-tuned twice at the same step budget and augmentation (the
recipe's ``--affine``): from the simulation pre-training ``--pretrain`` and from
scratch. Every labelled frame trains: ``usseg-train --split dataset`` takes its
validation (a monitor only; the last checkpoint is scored) from 20 frames of the
pre-training's simulated data; a run with fewer training frames than the batch
(``-- --batch-size``, else usseg-train's 10) trains on all of them in each step,
the same number of steps. Scored with ``usseg-eval segment`` (the exported
model, blob tracking within a recording). A run already done is skipped, a killed
one resumes. Writes ``OUT/summary.json``, ``OUT/table.md`` and
``OUT/label_efficiency.png``; per run ``OUT/runs/ID/`` (checkpoints, ``heldout.json``).
With one labelled recording the table also holds the labelled x held-out matrix of
predicted / expert area and one outline scale per recording fitted to it
(``label_scale`` in the summary): a net copies its recording's outline, and the
masks' areas alone bound the Dice it can reach on another recording's labels.
For every row, the table also splits the shortfall (``outline`` in the summary):
Dice with each mask moved onto the expert's centroid, also scaled to the expert's
area (the outline's shape alone), and with each held-out recording's masks scaled
by one factor (as if its labels were drawn at the net's outline size).

``--vessel-free DIR`` (``usseg-data vessel-free``) also scores the held-out
recordings' vessel-free views (share with a vessel reported). ``--train-negatives``
adds the recipe's last stage (``scripts/train_carotid.sh``, ``NEG_STEPS``) to
every run: from its fine-tuned model, ``--negatives-steps`` of dice + BCE at lr
3e-4 on the same labelled frames plus the training recordings' vessel-free views
(empty masks: "no vessel here") and any ``--negatives-extra`` folder (the recipe
adds 60 simulated views beside the artery); that stage's model is the one scored.

``--cotrain SIM`` fine-tunes on ``--cotrain-ratio`` simulated frames per labelled
frame (links to SIM's training split, evenly spread) beside the labelled ones.

``--mirror`` scores each model exported with ``usseg-export onnx --mirror`` (test-time
mirroring: the mean of the net on the frame and on its left-right flip). Trainings
are shared with the plain scores; the results are kept apart (``heldout_mirror.json``,
``summary_mirror.json``, ``table_mirror.md``, ``label_efficiency_mirror.png``), and
``model.onnx`` in a run folder is the export scored last.
"""

from __future__ import annotations

import argparse
import csv
import itertools
import json
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
from carotid_cv import (  # benchmarks/ is the script's folder
    DEFAULT_DATA,
    TWO_RECORDINGS,
    train_command,
    vessel_free_score,
)

from usseg.atomic import atomic_write_json, atomic_write_text
from usseg.cli_util import run_cli
from usseg.dataset import MANIFEST_NAME, DatasetIndex, natural_key, open_dataset, write_manifest
from usseg.errors import UsageError
from usseg.eval.segment import area_ratio_median
from usseg.grouping import recording_of

GOALS = {"one_recording": 0.93, "one_recording_worst": 0.88, "ten_frames": 0.90, "five_recordings": 0.95}


def parse_counts(text: str, flag: str) -> list[int]:
    try:
        vals = sorted({int(v) for v in text.split(",") if v.strip()})
    except ValueError:
        raise UsageError(f"{flag} {text!r}: expected counts like 1,2,3") from None
    if any(v < 1 for v in vals):
        raise UsageError(f"{flag} {text!r}: counts must be at least 1")
    return vals


def plan_runs(recs: dict[str, list[str]], n_recordings: list[int], n_frames: list[int], draws: int, seed: int = 0):
    """[(id, experiment, count, training frames {recording: [names]}, held-out recordings)]."""
    names = sorted(recs, key=natural_key)
    r = len(names)
    too_many = [n for n in n_recordings if n > r - 1]
    if too_many:
        raise UsageError(
            f"--recordings {','.join(map(str, too_many))}: the data has {r} recordings and one must stay held out; "
            f"ask for at most {r - 1}"
        )
    largest = max(len(v) for v in recs.values())
    too_big = [k for k in n_frames if k > largest]
    if too_big:
        raise UsageError(
            f"--frames {','.join(map(str, too_big))}: the longest recording has {largest} frames; ask for at most {largest}"
        )
    runs = []
    for n in n_recordings:  # draws seeded per count: asking for fewer counts keeps the same choices
        combos = list(itertools.combinations(names, n))
        if n not in (1, r - 1) and len(combos) > draws:
            pick = np.random.default_rng([seed, n]).choice(len(combos), size=draws, replace=False)
            combos = [combos[i] for i in sorted(pick)]
        for c in combos:
            rid = f"rec{n}_" + "-".join(short(x) for x in c)
            runs.append((rid, "recordings", n, {x: recs[x] for x in c}, [x for x in names if x not in c]))
    for k in n_frames:
        eligible = sorted((x for x in names if len(recs[x]) >= k), key=lambda x: -len(recs[x]))
        rng = np.random.default_rng([seed, 1000 + k])
        for d in range(draws):
            x = eligible[d % len(eligible)]
            phase = float(rng.uniform())
            frames = recs[x]
            pick = sorted({frames[int((i + phase) * len(frames) / k)] for i in range(k)}, key=natural_key)
            runs.append((f"frm{k}_{short(x)}_d{d}", "frames", k, {x: pick}, [y for y in names if y != x]))
    return runs


def batch_size_of(extra: list[str]) -> int:
    """The fine-tuning batch: ``-- --batch-size N`` when given, else usseg-train's default."""
    for k, arg in enumerate(extra):
        value = arg.split("=", 1)[1] if arg.startswith("--batch-size=") else None
        if arg == "--batch-size" and k + 1 < len(extra):
            value = extra[k + 1]
        if value is not None:
            try:
                return int(value)
            except ValueError:
                raise UsageError(f"--batch-size {value!r}: expected a whole number") from None
    from dataclasses import fields

    from usseg.train.trainer import TrainConfig

    return next(int(f.default) for f in fields(TrainConfig) if f.name == "batch_size")  # type: ignore[arg-type]


def run_batch(frames: dict[str, list[str]], negatives: dict[str, int], batch: int) -> int:
    """The batch of one fine-tuning: ``batch``, or every training frame (labelled + the training recordings'
    negatives) when there are fewer (usseg-train refuses a batch larger than its data; the carotid
    recording 0028 has 2 frames). The step budget stays the same."""
    return max(1, min(batch, sum(len(v) + negatives.get(r, 0) for r, v in frames.items())))


def short(recording: str) -> str:
    """'202201121748100022VAS' -> '0022' (the carotid recordings' distinguishing digits)."""
    digits = "".join(ch for ch in recording if ch.isdigit())
    return digits[-4:] if len(digits) >= 4 else recording


def link_frames(index: DatasetIndex, out: Path, rows: list[dict], info: dict) -> Path:
    """A dataset folder at ``out`` of links to ``index``'s frames named in ``rows`` (its manifest rows)."""
    for sub in ("images", "masks"):
        (out / sub).mkdir(parents=True, exist_ok=True)
    for row in rows:
        for sub, files in (("images", index.image_files), ("masks", index.mask_files)):
            link = out / sub / files[row["name"]].name
            if not link.exists():
                link.symlink_to(files[row["name"]].resolve())
    write_manifest(out, info, rows)
    return out


def labelled_subset(data: Path, out: Path, frames: dict[str, list[str]]) -> Path:
    """A dataset folder of links to the chosen real frames, every one in the training split."""
    if (out / MANIFEST_NAME).is_file():
        return out
    rows = [{"name": n, "sequence": rec, "split": "train"} for rec, names in frames.items() for n in names]
    info = {"source": str(data), "note": "links to labelled frames (label-efficiency benchmark)"}
    return link_frames(open_dataset(data), out, rows, info)


def validation_folder(sim: Path, out: Path, n: int = 20) -> Path:
    """Links to n simulated frames, all in the validation split (a training monitor; never trained on)."""
    if (out / MANIFEST_NAME).is_file():
        return out
    index = open_dataset(sim)
    if not index.names:
        raise UsageError(f"{sim}: no simulated frames for the validation monitor; give --val-data")
    pick = index.names[:: max(1, len(index.names) // n)][:n]
    return link_frames(index, out, [{"name": x, "sweep_id": "val", "split": "val"} for x in pick], {"source": str(sim)})


def cotrain_subset(sim: Path, out: Path, n: int, exclude: frozenset[str] = frozenset()) -> Path:
    """Links to ``n`` simulated frames of ``sim``'s training split (less ``exclude``: the monitor's), evenly
    spread over it, all in the training split: fine-tuning on them beside the real frames keeps the simulated
    prior where the labels are few."""
    if (out / MANIFEST_NAME).is_file():
        return out
    index = open_dataset(sim)
    pool = [x for x in index.names if index.rows.get(x, {}).get("split", "train") == "train" and x not in exclude]
    if len(pool) < n:
        raise UsageError(f"--cotrain {sim}: {len(pool)} training frames, {n} wanted; lower --cotrain-ratio")
    rows = [
        {"name": x, "sweep_id": index.rows.get(x, {}).get("sweep_id", "sim"), "split": "train"}
        for x in (pool[int(i * len(pool) / n)] for i in range(n))
    ]
    return link_frames(
        index, out, rows, {"source": str(sim), "note": "simulated frames trained beside the labelled ones"}
    )


def steps_done(run: Path) -> int:
    try:
        with open(run / "log.csv", newline="") as f:
            steps = [int(r["step"]) for r in csv.DictReader(f)]
    except (OSError, ValueError, KeyError):
        return 0
    return max(steps, default=0)


def fine_tune(
    run: Path, train_data: list[Path], val: Path, init: str | None, a, extra: list[str], steps: int | None = None
) -> None:
    """``steps`` (default ``a.steps``) of usseg-train on ``train_data``, resumed when killed."""
    steps = a.steps if steps is None else steps
    args = [
        *[x for d in train_data for x in ("--data", str(d))], "--data", str(val), "--out", str(run), "--split", "dataset",
        "--max-steps", str(steps), "--val-every", str(min(100, steps)), "--seed", "0", "--no-progress",
        "--affine", a.affine, *(["--init", init] if init else []), *extra,
    ]  # fmt: skip
    resume = ["--resume"] if (run / "last.pt").exists() else []
    with open(run.parent / f"{run.name}_train.log", "a") as log:
        subprocess.run(
            [*train_command(a.torch_threads), *args, *resume], check=True, stdout=log, stderr=subprocess.STDOUT
        )


def score(
    run: Path,
    data: Path,
    verify: Path,
    held: list[str] | None,
    checkpoint: str = "last.pt",
    name: str = "heldout",
    members: list[Path] | None = None,
    mirror: bool = False,
) -> dict:
    """Dice per recording of ``run/checkpoint`` (or of the ensemble of ``members``' checkpoints), exported to
    ``run/model.onnx`` (verified on ``verify``'s frames; ``mirror``: ``usseg-export onnx --mirror``) and scored
    with tracking on the ``held`` recordings of ``data`` (None: every recording); the summary is ``run/name.json``."""
    exe = Path(sys.executable).parent
    sources = [run / checkpoint] if members is None else [m / checkpoint for m in members]
    subprocess.run(
        [str(exe / "usseg-export"), "onnx", *[a for c in sources for a in ("--checkpoint", str(c))],
         "--out", str(run / "model.onnx"), "--verify-data", str(verify), *(["--mirror"] if mirror else [])],
        check=True, stdout=subprocess.DEVNULL,
    )  # fmt: skip
    groups = [] if held is None else ["--groups", ",".join(held)]
    subprocess.run(
        [str(exe / "usseg-eval"), "segment", "--model", str(run / "model.onnx"), "--data", str(data), *groups,
         "--json", str(run / f"{name}.json"), "--no-progress"],
        check=True, stdout=subprocess.DEVNULL,
    )  # fmt: skip
    s = json.loads((run / f"{name}.json").read_text())
    return {r: float(v["dice_mean"]) for r, v in sorted(s.get("per_recording", {}).items())}


def false_positive_rate(run: Path, vessel_free: Path, held: list[str], name: str = "vessel_free") -> float | None:
    """Share of the held-out recordings' vessel-free views in which ``run/model.onnx`` reports a vessel."""
    score = vessel_free_score(run, vessel_free, held, name)
    return None if score is None else score["rate"]


def negatives_stage(
    run: Path, labelled: Path, negatives: list[Path], val: Path, a, extra: list[str], batch: int
) -> Path:
    """The recipe's last stage from ``run``'s fine-tuned model: dice + BCE at lr 3e-4 on the labelled frames plus
    the vessel-free views. Returns the stage's run folder."""
    stage = run.parent / f"{run.name}_negatives{a.negatives_steps}"  # another budget is another stage
    if steps_done(stage) < a.negatives_steps:
        fine_tune(
            stage, [labelled, *negatives], val, str(run / "last.pt"), a,
            [*extra, "--batch-size", str(batch), "--loss", "dice_bce", "--lr", "3e-4"], steps=a.negatives_steps,
        )  # fmt: skip
    return stage


def negatives_per_recording(vessel_free: Path) -> dict[str, int]:
    counts: dict[str, int] = {}
    for r in recording_of(open_dataset(vessel_free)).values():
        counts[r] = counts.get(r, 0) + 1
    return counts


def negatives_subset(vessel_free: Path, out: Path, recordings: list[str]) -> Path:
    """Links to the vessel-free views of the training recordings (empty masks), all in the training split."""
    if (out / MANIFEST_NAME).is_file():
        return out
    index = open_dataset(vessel_free)
    groups = recording_of(index)
    frames = {r: [n for n in index.names if groups[n] == r] for r in recordings}
    return labelled_subset(vessel_free, out, {r: v for r, v in frames.items() if v})


def aggregate(results: list[dict]) -> list[dict]:
    """One row per (init, experiment, count): mean +- SD over choices of the held-out mean, worst recording."""
    rows = []
    keys = sorted({(r["init"], r["experiment"], r["count"]) for r in results}, key=lambda k: (k[1], k[2], k[0]))
    for init, exp, count in keys:
        rs = [r for r in results if (r["init"], r["experiment"], r["count"]) == (init, exp, count)]
        means = np.array([np.mean(list(r["dice"].values())) for r in rs])
        worst = min(min(r["dice"].values()) for r in rs)
        fps = [r["false_positive_rate"] for r in rs if r.get("false_positive_rate") is not None]
        rows.append(
            {
                "init": init,
                "experiment": exp,
                "count": count,
                "runs": len(rs),
                "dice_mean": float(means.mean()),
                "dice_sd": float(means.std(ddof=1)) if len(means) > 1 else float("nan"),
                "worst_recording": float(worst),
                "false_positive_rate": float(np.mean(fps)) if fps else None,
                "per_run": {r["id"]: r["dice"] for r in rs},
            }
        )
    return rows


def table_md(rows: list[dict]) -> str:
    lines = [
        "| labels | runs | simulation pre-training: mean ± SD (worst recording) | from scratch: mean ± SD (worst) |",
        "|---|---|---|---|",
    ]
    for exp, unit in (("recordings", "recording"), ("frames", "frame")):
        for count in sorted({r["count"] for r in rows if r["experiment"] == exp}):
            cell, runs = {}, 0
            for init in ("pretrained", "scratch"):
                m = [r for r in rows if (r["experiment"], r["count"], r["init"]) == (exp, count, init)]
                cell[init] = (
                    f"{m[0]['dice_mean']:.3f} ± {m[0]['dice_sd']:.3f} ({m[0]['worst_recording']:.3f})" if m else "-"
                )
                if m and m[0]["false_positive_rate"] is not None:
                    cell[init] += f", vessel-free FP {m[0]['false_positive_rate']:.0%}"
                runs = max(runs, m[0]["runs"] if m else 0)  # one init alone (--inits) still counts its runs
            what = f"{count} {unit}{'s' if count > 1 else ''}" + (" of one recording" if exp == "frames" else "")
            lines.append(f"| {what} | {runs} | {cell['pretrained']} | {cell['scratch']} |")
    return "\n".join(lines) + "\n"


def per_image_rows(run: Path, name: str) -> list[dict]:
    """``run/name_per_image.csv`` (``usseg-eval segment``), numbers as floats."""
    with open(run / f"{name}_per_image.csv", newline="") as f:
        numeric = ("dice", "pred_px", "ref_px", "dice_centred", "dice_shape", "dice_rescaled")
        return [{**r, **{k: float(r[k]) for k in numeric if k in r}} for r in csv.DictReader(f)]


def held_out_area_ratios(run: Path, name: str) -> dict[str, tuple[float, float]]:
    """Per held-out recording of ``run/name_per_image.csv``, over the frames with a labelled vessel: the median of
    the predicted over the expert's area (``usseg-eval segment``'s ``area_ratio_median``) and the mean of the
    Dice each frame's area ratio alone allows (``area_dice_bound``): the most that recording can score with masks
    of those sizes."""
    rows = per_image_rows(run, name)
    out = {}
    for rec in sorted({r["recording"] for r in rows}):
        mine = [r for r in rows if r["recording"] == rec]
        bounds = [area_dice_bound(r["pred_px"] / r["ref_px"]) for r in mine if r["ref_px"] > 0]
        out[rec] = (area_ratio_median(mine), float(np.mean(bounds)) if bounds else float("nan"))
    return out


OUTLINE_PARTS = ("dice", "dice_centred", "dice_shape", "dice_rescaled", "area_bound")


def held_out_outline_parts(run: Path, name: str) -> dict[str, float] | None:
    """Means over the held-out recordings (each the mean over its frames with a labelled vessel) of the Dice, the
    Dice with each mask moved onto the expert's centroid, also scaled to its area (the outline's shape alone;
    ``usseg.metrics.outline_dice``), with each recording's masks scaled by one factor (``usseg-eval segment``'s
    ``dice_rescaled``: as if that recording's labels were drawn at the net's outline size), and the Dice the areas
    alone allow; with the worst recording's Dice as drawn and rescaled (``*_worst``). None for a CSV written before
    ``usseg-eval segment`` reported them."""
    rows = [r for r in per_image_rows(run, name) if r["ref_px"] > 0]
    if not rows or "dice_rescaled" not in rows[0]:
        return None
    for r in rows:
        r["area_bound"] = area_dice_bound(r["pred_px"] / r["ref_px"])
    recs = sorted({r["recording"] for r in rows})
    by_rec = {k: [float(np.mean([r[k] for r in rows if r["recording"] == rec])) for rec in recs] for k in OUTLINE_PARTS}
    return {
        **{k: float(np.mean(v)) for k, v in by_rec.items()},
        "dice_worst": min(by_rec["dice"]),
        "dice_rescaled_worst": min(by_rec["dice_rescaled"]),
    }


def outline_report(results: list[dict], out: Path, name: str) -> tuple[list[dict], str]:
    """Per (init, experiment, count), the mean over choices of ``held_out_outline_parts`` (the worst: over choices
    too): how much of the shortfall is where and how large the nets draw the lumen against the labels, and how
    much its shape."""
    report = []
    for init, exp, count in sorted({(r["init"], r["experiment"], r["count"]) for r in results}):
        parts = [
            held_out_outline_parts(out / "runs" / f"{init}_{r['id']}", name)
            for r in results
            if (r["init"], r["experiment"], r["count"]) == (init, exp, count)
            and (out / "runs" / f"{init}_{r['id']}" / f"{name}_per_image.csv").is_file()
        ]
        got = [p for p in parts if p is not None]
        if got:
            means = {k: float(np.mean([p[k] for p in got])) for k in OUTLINE_PARTS}
            worst = {k: min(p[k] for p in got) for k in ("dice_worst", "dice_rescaled_worst")}
            report.append({"init": init, "experiment": exp, "count": count, "runs": len(got), **means, **worst})
    if not report:
        return [], ""
    lines = [
        "\nWhere the Dice is lost (frames with a labelled vessel; mean of held-out recordings, mean over choices, "
        "worst recording of any choice): the nets' masks as drawn, moved onto the expert's centroid, also scaled "
        "to the expert's area (the outline's shape alone), each held-out recording's masks scaled by one factor "
        "(as if its labels were drawn at the net's outline size: this reads the labels), and the most the masks' "
        "areas alone allow\n",
        "| labels | init | runs | Dice (worst) | centred | centred and scaled: shape alone | one size per recording (worst) "
        "| areas alone allow |",
        "|---|---|---|---|---|---|---|---|",
        *[
            f"| {r['count']} {r['experiment'] if r['count'] > 1 else r['experiment'][:-1]} | {r['init']} | {r['runs']} "
            f"| {r['dice']:.3f} ({r['dice_worst']:.3f}) | {r['dice_centred']:.3f} | {r['dice_shape']:.3f} "
            f"| {r['dice_rescaled']:.3f} ({r['dice_rescaled_worst']:.3f}) | {r['area_bound']:.3f} |"
            for r in report
        ],
    ]
    return report, "\n".join(lines) + "\n"


def fit_label_scales(ratios: dict[tuple[str, str], float]) -> tuple[dict[str, float], float]:
    """One outline scale per recording from the area ratios of nets fine-tuned on one recording and scored on another:
    log ratio(labelled, held out) = a_labelled - a_held_out, least squares with sum(a) = 0. A net copies the outline of
    the recording it learned from, so exp(a) says how large each recording's labels are drawn against the others'.
    Returns ({recording: exp(a)}, R^2 of the fit on the log ratios)."""
    recs = sorted({r for pair in ratios for r in pair})
    pairs = [p for p in ratios if np.isfinite(ratios[p]) and ratios[p] > 0]
    design = np.zeros((len(pairs) + 1, len(recs)))
    target = np.zeros(len(pairs) + 1)
    for i, (lab, held) in enumerate(pairs):
        design[i, recs.index(lab)], design[i, recs.index(held)], target[i] = 1.0, -1.0, np.log(ratios[lab, held])
    design[-1] = 1.0  # the scales' geometric mean is 1
    a = np.linalg.lstsq(design, target, rcond=None)[0]
    resid = target[:-1] - design[:-1] @ a
    spread = target[:-1].var()
    return {r: float(np.exp(x)) for r, x in zip(recs, a)}, float(1 - resid.var() / spread) if spread > 0 else 1.0


def area_dice_bound(ratio: float) -> float:
    """The highest Dice two masks can have when one has ``ratio`` times the other's area."""
    return 2 * min(ratio, 1.0) / (1 + ratio)


def label_scale_report(results: list[dict], out: Path, name: str) -> tuple[dict, str]:
    """For the one-recording runs of each init: the labelled x held-out matrix of area ratios, the outline scale
    per recording fitted to it, and the Dice that the masks' areas alone allow (per pair, its worst, and the mean
    over choices as the goal counts it), as json and markdown."""
    report, lines = {}, []
    for init in sorted({r["init"] for r in results}):
        runs = [r for r in results if (r["init"], r["experiment"], r["count"]) == (init, "recordings", 1)]
        if len(runs) < 2:
            continue
        areas = {}  # (labelled, held out): (median area ratio, Dice bound)
        for r in runs:
            run = out / "runs" / f"{init}_{r['id']}"
            if not (run / f"{name}_per_image.csv").is_file():  # a run folder removed since: no areas to read
                continue
            lab = short(r["train"][0])
            areas.update({(lab, short(held)): v for held, v in held_out_area_ratios(run, name).items()})
        if len({lab for lab, _ in areas}) < 2:
            continue
        ratios = {p: q for p, (q, _) in areas.items()}
        bounds = {p: b for p, (_, b) in areas.items()}
        scales, r2 = fit_label_scales(ratios)
        worst = min(bounds, key=lambda p: bounds[p])
        recs = sorted(scales)
        by_choice = [np.mean([b for (lab, _), b in bounds.items() if lab == c]) for c in {p[0] for p in bounds}]
        report[init] = {"area_ratio": {f"{a}>{b}": q for (a, b), q in sorted(ratios.items())}, "scale": scales,
                        "r2": r2, "dice_bound": {f"{a}>{b}": v for (a, b), v in sorted(bounds.items())},
                        "worst_pair": list(worst), "worst_pair_dice_bound": bounds[worst],
                        "mean_dice_bound": float(np.mean(by_choice))}  # fmt: skip
        lines += [
            f"\n{init}, one labelled recording: predicted area / expert's on the held-out recordings (median over "
            "frames; rows: the labelled recording)\n",
            "| labelled | " + " | ".join(recs) + " |",
            "|---" * (len(recs) + 1) + "|",
            *[
                f"| {a} | "
                + " | ".join("-" if a == b else f"{ratios.get((a, b), float('nan')):.2f}" for b in recs)
                + " |"
                for a in recs
            ],
            f"| outline scale fitted (R^2 {r2:.2f}) | " + " | ".join(f"{scales[b]:.2f}" for b in recs) + " |",
            f"\nThe masks' areas alone allow Dice {bounds[worst]:.3f} on the worst pair (labelled {worst[0]}, held out "
            f"{worst[1]}) and {np.mean(by_choice):.3f} on the mean over choices, however well the outlines are placed.",
        ]
    return report, "\n".join(lines) + ("\n" if lines else "")


def plot(rows: list[dict], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(9.0, 3.4), sharey=True)
    for ax, exp, xlabel in (
        (axes[0], "recordings", "labelled recordings"),
        (axes[1], "frames", "labelled frames (one recording)"),
    ):
        for init, colour in (("pretrained", "tab:blue"), ("scratch", "tab:orange")):
            m = sorted((r for r in rows if r["experiment"] == exp and r["init"] == init), key=lambda r: r["count"])
            if not m:
                continue
            x = [r["count"] for r in m]
            ax.errorbar(x, [r["dice_mean"] for r in m], yerr=[np.nan_to_num(r["dice_sd"]) for r in m], marker="o",
                        capsize=3, color=colour, label=f"{init} (mean ± SD over choices)")  # fmt: skip
            ax.plot(
                x, [r["worst_recording"] for r in m], ls=":", marker="v", color=colour, label=f"{init}: worst recording"
            )
        ax.set_xscale("log")
        ax.set_xticks(sorted({r["count"] for r in rows if r["experiment"] == exp}) or [1])
        ax.get_xaxis().set_major_formatter(matplotlib.ticker.ScalarFormatter())
        ax.set_xlabel(xlabel)
        ax.grid(alpha=0.3)
    axes[0].axhline(GOALS["one_recording"], color="k", ls="--", lw=0.7)
    axes[1].axhline(GOALS["ten_frames"], color="k", ls="--", lw=0.7)
    axes[0].set_ylabel("Dice on held-out recordings")
    legend_ax = axes[0] if axes[0].get_legend_handles_labels()[0] else axes[1]  # a frames-only run: the right panel
    legend_ax.legend(fontsize=6, loc="lower right")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def recordings_of(data: Path) -> dict[str, list[str]]:
    index = open_dataset(data)
    groups = recording_of(index)
    recs: dict[str, list[str]] = {}
    for n in index.names:
        recs.setdefault(groups[n], []).append(n)
    if len(recs) < 2:
        raise UsageError(
            f"{data}: {len(recs)} recording; the benchmark trains on some recordings and scores the others, so give "
            + TWO_RECORDINGS
        )
    for v in recs.values():
        v.sort(key=natural_key)
    return recs


def main(argv: list[str]) -> int:
    extra = argv[argv.index("--") + 1 :] if "--" in argv else []
    argv = argv[: argv.index("--")] if "--" in argv else argv
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--pretrain", required=True, type=Path, help="simulation pre-training checkpoint (best.pt/last.pt)")
    ap.add_argument("--data", type=Path, default=DEFAULT_DATA)
    ap.add_argument("--out", type=Path, default=Path("outputs/label_efficiency"))
    ap.add_argument("--recordings", default="1,2,3,5", help="numbers of labelled recordings")
    ap.add_argument(
        "--frames",
        default="5,10,30",
        help="numbers of labelled frames of one recording ('' for none)",
    )
    ap.add_argument("--draws", type=int, default=3, help="random choices where there are more (default 3)")
    ap.add_argument("--steps", type=int, default=600, help="fine-tuning steps, every run (default 600)")
    ap.add_argument("--affine", default="0.8,0.2,0.7:1.3", help="usseg-train --affine (default: the recipe's)")
    ap.add_argument("--inits", default="pretrained,scratch")
    ap.add_argument(
        "--val-data", type=Path, default=None, help="simulated frames for the monitor (default: CKPT's data)"
    )
    ap.add_argument("--torch-threads", type=int, default=0, help="threads per training run (0: the trainer's default)")
    ap.add_argument(
        "--vessel-free", type=Path, default=None, metavar="DIR",
        help="vessel-free views by recording (usseg-data vessel-free): the held-out ones are scored",
    )  # fmt: skip
    ap.add_argument(
        "--train-negatives", action="store_true",
        help="then the recipe's last stage: dice + BCE with the training recordings' vessel-free views",
    )  # fmt: skip
    ap.add_argument("--negatives-steps", type=int, default=150, help="steps of that stage (default: the recipe's 150)")
    ap.add_argument(
        "--negatives-extra", type=Path, action="append", default=[], metavar="DIR",
        help="more vessel-free views for that stage (repeatable; the recipe adds simulated ones)",
    )  # fmt: skip
    ap.add_argument(
        "--cotrain",
        type=Path,
        default=None,
        metavar="SIM",
        help="fine-tune on simulated frames of SIM's training split beside the labelled ones",
    )
    ap.add_argument(
        "--cotrain-ratio",
        type=float,
        default=1.0,
        help="simulated frames per labelled frame with --cotrain (default 1: half of each batch on average)",
    )
    ap.add_argument(
        "--mirror", action="store_true",
        help="score the models with test-time mirroring (usseg-export onnx --mirror); the trainings are the same",
    )  # fmt: skip
    ap.add_argument("--only", default="", metavar="ID[,ID]", help="run only these planned choices (e.g. rec1_0022)")
    a = ap.parse_args(argv)
    if not a.pretrain.is_file():
        raise UsageError(f"--pretrain {a.pretrain}: no such checkpoint")
    if a.draws < 1 or a.steps < 1:
        raise UsageError("--draws and --steps must be at least 1")
    inits = [i for i in a.inits.split(",") if i]
    if not inits or set(inits) - {"pretrained", "scratch"}:
        raise UsageError(f"--inits {a.inits!r}: expected pretrained, scratch or both")
    if a.train_negatives and a.vessel_free is None:
        raise UsageError("--train-negatives needs --vessel-free DIR (usseg-data vessel-free)")
    if (a.negatives_extra or a.negatives_steps != 150) and not a.train_negatives:
        raise UsageError("--negatives-extra and --negatives-steps need --train-negatives")
    if a.negatives_steps < 1:
        raise UsageError(f"--negatives-steps {a.negatives_steps}: must be at least 1")
    if a.cotrain is not None and not (a.cotrain / "images").is_dir():
        raise UsageError(f"--cotrain {a.cotrain}: no images/ folder; give a simulated dataset folder")
    if a.cotrain_ratio <= 0 or (a.cotrain_ratio != 1.0 and a.cotrain is None):
        raise UsageError(f"--cotrain-ratio {a.cotrain_ratio:g}: must be > 0 and goes with --cotrain SIM")
    for d in a.negatives_extra:
        if not (d / "images").is_dir():
            raise UsageError(f"--negatives-extra {d}: no images/ folder; give a dataset folder of vessel-free views")
    recs = recordings_of(a.data)
    runs = plan_runs(
        recs,
        parse_counts(a.recordings, "--recordings"),
        parse_counts(a.frames, "--frames") if a.frames else [],
        a.draws,
    )
    batch = batch_size_of(extra)
    negatives = negatives_per_recording(a.vessel_free) if a.train_negatives else {}
    n_extra = sum(len(open_dataset(d).names) for d in a.negatives_extra)
    stage_steps = a.negatives_steps if a.train_negatives else None
    only = {x for x in a.only.split(",") if x}
    unknown = only - {r[0] for r in runs}
    if unknown:
        raise UsageError(
            f"--only {','.join(sorted(unknown))}: not planned; planned are {', '.join(r[0] for r in runs)}"
        )
    val_src = a.val_data
    if val_src is None:
        cfg = (
            json.loads((a.pretrain.parent / "config.json").read_text())
            if (a.pretrain.parent / "config.json").is_file()
            else {}
        )
        if not cfg.get("data"):
            raise UsageError(
                f"{a.pretrain.parent}/config.json names no training data; give --val-data (simulated frames)"
            )
        val_src = Path(cfg["data"][0])
    a.out.mkdir(parents=True, exist_ok=True)
    val = validation_folder(val_src, a.out / "val_sim")
    monitor = frozenset(open_dataset(val).names)
    results_path = a.out / "results.jsonl"
    done = {}
    if results_path.is_file():
        for line in results_path.read_text().splitlines():
            r = json.loads(line)
            if (r.get("negatives_steps"), bool(r.get("cotrain_frames")), bool(r.get("mirror"))) == (
                stage_steps,
                bool(a.cotrain),
                a.mirror,
            ):
                # a run of the other kind does not count as done
                done[(r["init"], r["id"])] = r
    jobs = [(init, run) for run in runs for init in inits if not only or run[0] in only]
    n_done = sum((init, run[0]) in done for init, run in jobs)
    print(
        f"{len(jobs)} runs ({len(jobs) // len(inits)} label choices x {len(inits)} inits), {a.steps} steps each; {n_done} done"
    )
    for k, (init, (rid, exp, count, frames, held)) in enumerate(jobs, 1):
        if (init, rid) in done:
            continue
        t0 = time.perf_counter()
        run = a.out / "runs" / f"{init}_{rid}"
        run.parent.mkdir(parents=True, exist_ok=True)
        sub = labelled_subset(a.data, a.out / "subsets" / rid, frames)
        n_lab = sum(len(v) for v in frames.values())
        n_sim = max(1, round(a.cotrain_ratio * n_lab)) if a.cotrain else 0
        train_data = [sub] + (
            [cotrain_subset(a.cotrain, a.out / "subsets" / f"{rid}_sim{n_sim}", n_sim, monitor)] if n_sim else []
        )
        b = min(batch, run_batch(frames, {}, batch) + n_sim)
        sim_text = f" + {n_sim} simulated" if n_sim else ""
        print(
            f"[{k}/{len(jobs)}] {init} {rid}: {n_lab} labelled{sim_text} frames (batch {b}), "
            f"held out {len(held)} recordings ...",
            flush=True,
        )
        if steps_done(run) < a.steps:
            fine_tune(
                run,
                train_data,
                val,
                str(a.pretrain) if init == "pretrained" else None,
                a,
                [*extra, "--batch-size", str(b)],
            )
        scored = run
        if a.train_negatives:
            negs = negatives_subset(a.vessel_free, a.out / "subsets" / f"{rid}_negatives", sorted(frames))
            b_neg = min(batch, run_batch(frames, negatives, batch) + n_extra)
            scored = negatives_stage(run, sub, [negs, *a.negatives_extra], val, a, extra, b_neg)
        suffix = "_mirror" if a.mirror else ""
        dice = score(scored, a.data, sub, held, name=f"heldout{suffix}", mirror=a.mirror)
        fp = false_positive_rate(scored, a.vessel_free, held, f"vessel_free{suffix}") if a.vessel_free else None
        r = {"init": init, "id": rid, "experiment": exp, "count": count, "n_labelled_frames": n_lab,
             "batch": b, "train": sorted(frames), "cotrain_frames": n_sim, "dice": dice, "false_positive_rate": fp,
             "negatives_steps": stage_steps, "mirror": a.mirror,
             "minutes": (time.perf_counter() - t0) / 60}  # fmt: skip
        with open(results_path, "a") as f:
            f.write(json.dumps(r) + "\n")
        done[(init, rid)] = r
        fp_text = "" if fp is None else f", vessel-free views with a vessel {fp:.1%}"
        print(
            f"    held-out mean {np.mean(list(dice.values())):.3f}, worst {min(dice.values()):.3f}{fp_text} "
            f"({r['minutes']:.1f} min)"
        )
    rows = aggregate(list(done.values()))
    summary = {"data": str(a.data), "pretrain": str(a.pretrain), "steps": a.steps, "affine": a.affine,
               "negatives": {"steps": stage_steps, "vessel_free": str(a.vessel_free),
                             "extra": [str(d) for d in a.negatives_extra]} if a.train_negatives else None,
               "cotrain": {"sim": str(a.cotrain), "ratio": a.cotrain_ratio} if a.cotrain else None,
               "mirror": a.mirror,
               "train_args": extra, "draws": a.draws, "goals": GOALS, "rows": rows}  # fmt: skip
    suffix = "_mirror" if a.mirror else ""
    outs = [a.out / f"summary{suffix}.json", a.out / f"table{suffix}.md", a.out / f"label_efficiency{suffix}.png"]
    summary["label_scale"], scale_md = label_scale_report(list(done.values()), a.out, f"heldout{suffix}")
    summary["outline"], outline_md = outline_report(list(done.values()), a.out, f"heldout{suffix}")
    atomic_write_json(outs[0], summary)
    atomic_write_text(outs[1], table_md(rows) + scale_md + outline_md)
    plot(rows, outs[2])
    print(table_md(rows) + "-> " + ", ".join(map(str, outs)))
    return 0


def main_one_line(argv: list[str], main=main) -> int:
    """``main`` (or another benchmark's) with a failed sub-command as one line (usseg errors: ``run_cli``)."""
    try:
        return main(argv)
    except subprocess.CalledProcessError as e:
        print(
            f"error: {Path(e.cmd[0]).name} failed (exit {e.returncode}); its log is under the run folder",
            file=sys.stderr,
        )
        return 1


if __name__ == "__main__":
    raise SystemExit(run_cli(main_one_line, sys.argv[1:]))
