"""Per-frame cost of the centreline optimiser and of the whole closed loop.

    python benchmarks/bench_closed_loop.py [--model M.onnx] [--robot mujoco|kinematic] [--length-mm 60]
        [--realism paper [--rounds 6]] [--estimator usseg] [--spin off|on|both]
    python benchmarks/bench_closed_loop.py --model A.onnx --model B.onnx [--rounds 6]

Prints median and p95 ms of: the Eq. 6 solve on a full ring buffer (tick-tock
SLSQP, analytic gradients) and, from one real sweep, render / segment / fit /
control and their sum per image frame (the paper's loop: 32 ms; the goal:
<= 20 ms, i.e. 50 fps, so a sweep simulates at least in real time).

With ``--realism`` the same world also runs through the profile's error
sources (compute time not simulated, so both process every frame), the two
worlds alternately, ``--rounds`` sweeps each; the per-part difference of the
pooled medians is what the realism costs per frame. ``--spin both``
times the model's sweep with onnxruntime's idle worker threads blocking (off,
as ``usseg-eval`` runs) and spinning (on), alternately, twice each, in one
process. Several ``--model`` compare them side by side with the oracle in
one process: the same sweep for each segmenter in turn, ``--rounds`` times,
so that a machine whose speed drifts slows every row alike; the summary gives
each one's per-part medians, its frame rate and its loop time over the
oracle's. Timings are wall-clock on whatever machine runs it: say whether it
was loaded.
"""

from __future__ import annotations

import argparse
import time
from dataclasses import replace

import numpy as np

PARTS = ("render", "segment", "fit", "control", "total")  # per-frame timings of a sweep, as run_sweep reports them


def bench_optimiser(n_runs: int = 300, seed: int = 0) -> np.ndarray:
    from usseg.eval.centerline import CenterlineParams, cylinder_slices, fit_centerline
    from usseg.geometry import normalize

    rng = np.random.default_rng(seed)
    p = CenterlineParams()
    axis = normalize([0.3, 1.0, 0.05])
    ms = []
    for k in range(n_runs):
        clouds = cylinder_slices(
            axis,
            7.5,
            0.2 * np.arange(p.ring_size) + 0.2 * k,
            [0, 1, 0],
            [1, 0, 0],
            n_points=p.points_per_cloud,
            noise_mm=0.15,
            rng=rng,
        )
        prev = normalize(axis + rng.normal(0, 0.02, 3))
        t0 = time.perf_counter()
        fit_centerline(clouds, prev, 7.4, p)
        ms.append((time.perf_counter() - t0) * 1e3)
    return np.array(ms)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument(
        "--model",
        action="append",
        default=[],
        help="ONNX model for the segment step (default: oracle masks); repeat to compare models with the oracle",
    )
    ap.add_argument(
        "--rounds", type=int, default=6, help="with several --model or --realism: interleaved sweeps per row"
    )
    ap.add_argument("--robot", default="mujoco", choices=("mujoco", "kinematic"))
    ap.add_argument("--length-mm", type=float, default=60.0)
    ap.add_argument(
        "--threads",
        type=int,
        default=0,
        help="onnxruntime threads (default: all cores, as one sweep at a time gets in usseg-eval)",
    )
    ap.add_argument("--realism", default="", help="also time a sweep under this profile (paper, invivo)")
    ap.add_argument("--estimator", default="usseg", help="paper or usseg")
    ap.add_argument("--spin", choices=("off", "on", "both"), default="off", help="onnxruntime worker spinning")
    args = ap.parse_args()
    if len(args.model) > 1 and (args.realism or args.spin != "off"):
        ap.error("--realism and --spin time one --model; give one, or leave them out to compare several")
    if args.rounds < 1:
        ap.error(f"--rounds {args.rounds}: must be >= 1")

    opt = bench_optimiser()
    print(
        f"optimiser (N_R=20 clouds x 48 points, 2 tick-tock rounds): median {np.median(opt):.2f} ms, "
        f"p95 {np.percentile(opt, 95):.2f} ms"
    )

    import os

    from usseg.eval.estimators import estimator_params
    from usseg.eval.realism import profile
    from usseg.eval.scan_loop import SweepSpec, run_sweep
    from usseg.eval.segmenters import ModelSegmenter

    threads = args.threads or min(os.cpu_count() or 1, 4)
    centerline, planner = estimator_params(args.estimator)
    spec = SweepSpec(
        robot=args.robot, initial_error_deg=30.0, length_mm=args.length_mm, centerline=centerline, planner=planner
    )
    if len(args.model) > 1:
        compare_segmenters(spec, args.model, threads, args.rounds)
        return
    model = args.model[0] if args.model else None
    seg = ModelSegmenter(model, threads=threads, spin=args.spin == "on") if model else None
    spec = replace(spec, segmenter=model or "oracle")
    run_sweep(SweepSpec(robot=args.robot, length_mm=5.0), segmenter=seg)  # warm-up (numba, onnxruntime)
    if model and args.spin == "both":
        spinning = ModelSegmenter(model, threads=threads, spin=True)
        run_sweep(SweepSpec(robot=args.robot, length_mm=5.0), segmenter=spinning)
        interleaved_timings({"ideal, spin off": (spec, seg), "ideal, spin on": (spec, spinning)}, rounds=2)
        return
    if not args.realism:
        time_sweep(spec, seg, "ideal")
        return
    r = replace(profile(args.realism), compute="none")
    worlds = {"ideal": (spec, seg), args.realism: (replace(spec, realism=r, normal_source="contacts"), seg)}
    timings = interleaved_timings(worlds, args.rounds)
    print(f"realism {args.realism} costs per frame (median over {args.rounds} sweeps each, minus the ideal world's):")
    for part in PARTS:
        d = np.median(timings[args.realism][part]) - np.median(timings["ideal"][part])
        print(f"  {part:8s} {d:+6.2f} ms")


def interleaved_timings(rows: dict, rounds: int) -> dict[str, dict[str, list]]:
    """Per-frame ms of each row's (spec, segmenter) sweep, the rows in turn ``rounds`` times, pooled per part:
    a machine whose speed drifts slows every row alike."""
    timings: dict[str, dict[str, list]] = {name: {part: [] for part in PARTS} for name in rows}
    for k in range(rounds):
        for name, (spec, seg) in rows.items():
            r = time_sweep(spec, seg, f"{name}, round {k + 1}")
            for part in PARTS:
                timings[name][part].extend(r.timing_ms.get(part, []))
    return timings


def compare_segmenters(spec, models: list[str], threads: int, rounds: int) -> None:
    """The same sweep with the oracle and each model in turn, ``rounds`` times; one summary table."""
    from usseg.eval.scan_loop import run_sweep
    from usseg.eval.segmenters import ModelSegmenter

    segmenters = {"oracle": None} | {m: ModelSegmenter(m, threads=threads) for m in models}
    for name, seg in segmenters.items():
        run_sweep(replace(spec, segmenter=name, length_mm=5.0), segmenter=seg)  # warm-up (numba, onnxruntime)
    timings = interleaved_timings({n: (replace(spec, segmenter=n), seg) for n, seg in segmenters.items()}, rounds)
    oracle_ms = float(np.median(timings["oracle"]["total"]))
    print(f"\nmedian ms per frame over {rounds} interleaved sweeps each ({spec.length_mm:.0f} mm, {threads} threads)")
    print(f"{'segmenter':48s} " + " ".join(f"{p:>8s}" for p in PARTS) + " p95 total      fps  loop/oracle")
    for name, t in timings.items():
        med = {p: float(np.median(t[p])) if t[p] else float("nan") for p in PARTS}
        print(
            f"{name[-48:]:48s} "
            + " ".join(f"{med[p]:8.2f}" for p in PARTS)
            + f" {np.percentile(t['total'], 95):9.2f} {1000.0 / med['total']:8.0f} {med['total'] / oracle_ms:12.2f}"
        )


def time_sweep(spec, seg, label: str):
    from usseg.eval.scan_loop import run_sweep

    t0 = time.perf_counter()
    r = run_sweep(spec, segmenter=seg)
    wall = time.perf_counter() - t0
    print(
        f"sweep ({label}): {r.status} {r.stop_reason} | robot {spec.robot} | segment {spec.segmenter} | "
        f"{r.duration_s:.1f} s simulated in {wall:.1f} s wall ({r.duration_s / wall:.2f}x real time)"
    )
    for k in PARTS:
        v = r.timing_ms.get(k, np.zeros(0))
        if len(v):
            print(f"  {k:8s} median {np.median(v):6.2f} ms   p95 {np.percentile(v, 95):6.2f} ms")
    tot = r.timing_ms["total"]
    print(f"  => loop {1000.0 / np.median(tot):.0f} fps at the median (paper: 32 ms, ~31 fps)")
    return r


if __name__ == "__main__":
    main()
