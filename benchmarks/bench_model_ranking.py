"""Does the closed loop rank segmentation models like Dice does? Models of clearly different quality,
each scored with ``usseg-eval segment`` and with ``usseg-eval closed-loop --realism paper`` (model in
the loop, appearance shift on), and the rank correlation.

    python benchmarks/bench_model_ranking.py --out outputs/ranking [--budgets 40,160,640 --unit steps]
        [--preset tiny --input-size 128x128] [--frames 1200] [--initial-error-deg 0,15,30,45] [--repeats 2]
        [--length-mm 60] [--workers 2] [--realism paper|invivo] [--scenario straight|curved|distractor|...]
        [--scene phantom|anatomy|neck|mixed] [-- extra usseg-eval closed-loop options]

Steps (each skipped when its output exists, so an interrupted run continues):
simulate a training set and a held-out test set (``usseg-data simulate``, seeds 0 and 99),
train one U-Net per budget (``usseg-train --max-steps``, or ``--max-minutes`` with
``--unit minutes``: on a shared machine steps are the reproducible budget), export it
(``usseg-export onnx``), score it on the test set (``usseg-eval segment``) and in the
loop (``usseg-eval closed-loop --model ... --realism paper``). Prints Dice beside
e_or^rea, e_ce, e_ra (as the paper measured them and exact), the Spearman rank
correlation of Dice against each closed-loop error (a perfect agreement is -1:
better Dice, smaller error) and whether the best-worst spread of each error is
larger than its sweep-to-sweep SD. Writes ranking.md / ranking.csv (with ``_REALISM_SCENARIO``
appended for another loop world; the models and their Dice are shared between worlds).
``--scene`` sets the simulated training and test sets' scene (default: the simulator's);
options after ``--`` go to every closed-loop run (e.g. ``-- --appearance-scene anatomy``)
and their loop folders carry a ``_x`` + digest suffix.
"""

from __future__ import annotations

import argparse
import csv
import hashlib
import json
import subprocess
import sys
from pathlib import Path

BIN = Path(sys.executable).parent
ERRORS = (  # (column, metrics.json key)
    ("e_or_rea_deg", "e_or_rea_pgt_deg"),
    ("e_ce_mm", "e_ce_seg_mm"),
    ("e_ra_mm", "e_ra_pgt_mm"),
    ("exact e_or_rea_deg", "e_or_rea_deg"),
    ("exact e_ce_mm", "e_ce_mm"),
    ("exact e_ra_mm", "e_ra_mm"),
)


def sh(*args) -> None:
    cmd = [str(a) for a in args]
    print("+", " ".join(cmd), flush=True)
    subprocess.run(cmd, check=True)


def prepare_data(out: Path, frames: int, workers: int, scene: str | None = None) -> tuple[Path, Path]:
    train, test = out / "data_train", out / "data_test"
    scene_args = ["--scene", scene] if scene else []
    if not (train / "dataset.json").is_file():
        sh(
            BIN / "usseg-data",
            "simulate",
            "--out",
            train,
            "--n",
            frames,
            "--seed",
            0,
            "--workers",
            workers,
            *scene_args,
        )
    if not (test / "dataset.json").is_file():
        sh(
            BIN / "usseg-data",
            "simulate",
            "--out",
            test,
            "--n",
            max(100, frames // 6),
            "--seed",
            99,
            "--workers",
            workers,
            *scene_args,
        )
    return train, test


def model_for(out: Path, train: Path, budget: float, args) -> Path:
    tag = f"{budget:g}{'min' if args.unit == 'minutes' else 'steps'}"
    run, onnx = out / f"run_{tag}", out / f"model_{tag}.onnx"
    if not onnx.is_file():
        if not (run / "best.pt").is_file():
            limit = ("--max-minutes", budget) if args.unit == "minutes" else ("--max-steps", int(budget))
            sh(
                BIN / "usseg-train",
                "--data",
                train,
                "--out",
                run,
                "--preset",
                args.preset,
                "--input-size",
                args.input_size,
                *limit,
                "--seed",
                0,
                "--no-progress",
            )
        sh(BIN / "usseg-export", "onnx", "--checkpoint", run / "best.pt", "--out", onnx, "--verify-data", train)
    return onnx


def world_suffix(args: argparse.Namespace) -> str:
    """'' for the default loop world (realism paper, straight vessel), else _REALISM_SCENARIO."""
    base = "" if (args.realism, args.scenario) == ("paper", "straight") else f"_{args.realism}_{args.scenario}"
    if args.loop_extra:
        base += "_x" + hashlib.sha1(" ".join(args.loop_extra).encode()).hexdigest()[:8]
    return base


def score(out: Path, onnx: Path, test: Path, args) -> dict:
    tag = onnx.stem
    seg_json = out / f"segment_{tag}.json"
    if not seg_json.is_file():
        sh(BIN / "usseg-eval", "segment", "--model", onnx, "--data", test, "--json", seg_json, "--no-progress")
    loop = out / f"loop_{tag}{world_suffix(args)}"
    if not (loop / "metrics.json").is_file():
        sh(
            BIN / "usseg-eval",
            "closed-loop",
            "--model",
            onnx,
            "--protocol",
            "phantom",
            "--realism",
            args.realism,
            "--scenario",
            args.scenario,
            "--initial-error-deg",
            args.initial_error_deg,
            "--repeats",
            args.repeats,
            "--length-mm",
            args.length_mm,
            "--workers",
            args.workers,
            "--record",
            "none",
            "--robot",
            args.robot,
            *args.loop_extra,
            "--out",
            loop,
        )
    seg = json.loads(seg_json.read_text())
    m = json.loads((loop / "metrics.json").read_text())
    summary = seg.get("summary", seg)
    row = {"model": tag, "dice": summary.get("dice_mean"), "n_lost": m.get("n_lost"), "n_sweeps": m.get("n_sweeps")}
    for name, key in ERRORS:
        s = m.get(key) or {}
        row[name] = s.get("mean")
        row[name + " sweep sd"] = (s.get("per_sweep_mean") or {}).get("sd")
    return row


def spearman(a: list[float], b: list[float]) -> float | None:
    from scipy.stats import spearmanr

    if len(a) < 3 or any(v is None for v in a + b):
        return None
    return float(spearmanr(a, b).statistic)


def report(rows: list[dict], out: Path, suffix: str = "") -> None:
    names = list(rows[0])
    with open(out / f"ranking{suffix}.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=names)
        w.writeheader()
        w.writerows(rows)
    fmt = lambda v: "-" if v is None else (f"{v:.3g}" if isinstance(v, float) else str(v))  # noqa: E731
    lines = ["| " + " | ".join(names) + " |", "|" + "---|" * len(names)]
    lines += ["| " + " | ".join(fmt(r[n]) for n in names) + " |" for r in rows]
    dice = [r["dice"] for r in rows]
    lines.append("")
    lost = [float(r["n_lost"] or 0) / max(int(r["n_sweeps"] or 1), 1) for r in rows]
    lines.append(f"- lost sweeps (fraction): Spearman(Dice, lost) = {fmt(spearman(dice, lost))}")
    for name, _ in ERRORS:
        vals = [r[name] for r in rows]
        rho = spearman(dice, vals)
        finite = [v for v in vals if v is not None]
        spread = max(finite) - min(finite) if finite else None
        sds = [r[name + " sweep sd"] for r in rows if r[name + " sweep sd"] is not None]
        sd = max(sds) if sds else None
        lines.append(
            f"- {name}: Spearman(Dice, error) = {fmt(rho)}; best-worst spread {fmt(spread)} vs largest "
            f"sweep-to-sweep SD {fmt(sd)} -> {'separated' if spread is not None and sd is not None and spread > sd else 'not separated'}"
        )
    text = "\n".join(lines) + "\n"
    (out / f"ranking{suffix}.md").write_text(text)
    print(text)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", required=True)
    ap.add_argument("--budgets", default="40,160,640", help="training budgets, one model each")
    ap.add_argument("--unit", default="steps", choices=("steps", "minutes"))
    ap.add_argument("--preset", default="tiny", help="usseg-train --preset")
    ap.add_argument("--input-size", default="128x128", help="usseg-train --input-size")
    ap.add_argument("--frames", type=int, default=1200, help="simulated training frames")
    ap.add_argument("--initial-error-deg", default="0,15,30,45")
    ap.add_argument("--repeats", type=int, default=2)
    ap.add_argument("--length-mm", type=float, default=60.0)
    ap.add_argument("--robot", default="mujoco", choices=("mujoco", "kinematic"))
    ap.add_argument("--realism", default="paper", help="usseg-eval closed-loop --realism of the loop runs")
    ap.add_argument("--scenario", default="straight", help="usseg-eval closed-loop --scenario (e.g. curved)")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--scene", default=None, help="usseg-data simulate --scene of the training and test sets")
    argv = sys.argv[1:]
    loop_extra = argv[argv.index("--") + 1 :] if "--" in argv else []
    args = ap.parse_args(argv[: argv.index("--")] if "--" in argv else argv)
    args.loop_extra = loop_extra
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    train, test = prepare_data(out, args.frames, args.workers, args.scene)
    rows = [score(out, model_for(out, train, float(b), args), test, args) for b in args.budgets.split(",")]
    report(rows, out, world_suffix(args))


if __name__ == "__main__":
    main()
