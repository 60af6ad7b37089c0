"""Ablation of the closed loop's realism: each error source of ``--realism paper`` alone, and all together,
for both estimators; a table (markdown + CSV) and a bar plot.

    python benchmarks/bench_ablation.py --out outputs/ablation [--robot mujoco] [--repeats 2]
        [--initial-error-deg 0,15,30,45] [--length-mm 80] [--workers 2] [--factors mount,segmentation]
    python benchmarks/bench_ablation.py --parts --out outputs/ablation_parts [--repeats 2]

``--parts`` asks what each part of the usseg estimator buys instead: the whole ``--realism paper``
world (as ``all``), the usseg estimator with one part at a time set back to the paper's method
(``PARTS``), the full usseg estimator and the paper's.

Each factor turns on the fields of the paper profile listed in ``FACTORS`` and
nothing else (``none`` is the exact world, ``all`` the whole profile with the
surface normal from three touched points). Metrics are pooled over the
steady state of every sweep, against the ground truth as the paper measured
it (e_or^rea, e_ce of the segmented centroid, e_ra against the measured radius,
t_or) and against the exact truth. One JSON per (estimator, factor) is kept
under OUT/runs/, so an interrupted run continues where it stopped.
"""

from __future__ import annotations

import argparse
import csv
import json
import re
from dataclasses import asdict, replace
from pathlib import Path

from usseg.atomic import atomic_write_bytes, atomic_write_json
from usseg.eval.estimators import PAPER_LAMBDA1_PER_RAD2, UNLIMITED, estimator_params
from usseg.eval.metrics_closed_loop import MetricParams, aggregate
from usseg.eval.protocols import protocol_specs
from usseg.eval.realism import PAPER, Realism
from usseg.eval.report import clean_json
from usseg.eval.runner import run_sweeps
from usseg.eval.scan_loop import SweepSpec

FACTORS = {  # factor -> Realism fields taken from the paper profile
    "none": (),
    "mount": ("mount_rot_sd_deg", "mount_trans_sd_mm", "eps0_sd_mm"),
    "pose read-out": ("pose_noise_mm", "pose_noise_deg", "pose_bias_sd_mm", "pose_bias_sd_deg"),
    "latency": ("latency_ms",),
    "clock": ("clock_offset_ms", "clock_offset_sd_ms", "clock_jitter_ms"),
    "compute": ("compute", "compute_ms"),
    "segmentation": ("error_model", "error_scale"),
    "vessel": ("inclination_sd_deg", "curve_amplitude_mm", "curve_wavelength_mm"),
    "tissue": ("bulge_ratio", "stiffness_n_per_mm"),
    "ground truth": ("gt_centroid_sd_mm", "gt_radius_sd_mm"),
    "robot": ("robot_model_error", "robot_friction_scale", "robot_max_rot_deg_s"),
    "normal": (),  # the surface normal from three touched points instead of the known one
    "all": tuple(k for k in asdict(PAPER) if k != "profile"),
}
# the lateral integral before 7efbda7: driven by the offset the image shows, gain 3
PREVIOUS_LATERAL_INTEGRAL = {"integral_pos_predict": False, "integral_pos_per_s": 3.0}
# usseg estimator part -> the (CenterlineParams, PlannerParams) fields that set it back to the paper's method
PARTS = {
    "circle-fitted centres": ({"centre_method": "mean"}, {}),
    "compression-compensated radius": ({"lateral_bulge_ratio": 0.0}, {}),
    "direction held (degenerate / taper)": ({"max_taper": 0.0, "min_spread_mm": 0.0}, {}),
    "centreline track + outlier gate": ({"track_window_mm": 0.0, "outlier_gate_mm": 0.0}, {}),
    "lambda1 per rad (paper: per deg)": ({"lambda1": PAPER_LAMBDA1_PER_RAD2}, {}),
    "centring gain 0.5, per-image integral": (
        {},
        {
            "centring_gain": 1.0,
            "integral_pos_source": "tick",
            "max_centring_step_mm": UNLIMITED,
            **PREVIOUS_LATERAL_INTEGRAL,
        },
    ),
    "predicted lateral integral, gain 6": ({}, PREVIOUS_LATERAL_INTEGRAL),
    "turn-rate limit": ({}, {"max_turn_rate_deg_s": UNLIMITED}),
    "integral action on the pose": ({}, {"integral_rot_per_s": 0.0, "integral_pos_per_s": 0.0}),
}
# (column, metrics.json key, statistic)
COLUMNS = (
    ("e_or_rea_deg", "e_or_rea_pgt_deg", "mean"),
    ("e_ce_mm", "e_ce_seg_mm", "mean"),
    ("e_ra_mm", "e_ra_pgt_mm", "mean"),
    ("t_or_s", "t_or_pgt_s", "mean"),
    ("exact e_or_rea_deg", "e_or_rea_deg", "mean"),
    ("exact e_ce_mm", "e_ce_mm", "mean"),
    ("exact e_ra_mm", "e_ra_mm", "mean"),
    ("exact t_or_s", "t_or_s", "mean"),
    ("lost", "n_lost", None),
)
PAPER_TABLE_II = {"e_or_rea_deg": 3.7, "e_ce_mm": 0.24, "e_ra_mm": 0.77, "t_or_s": 2.6}


def factor_realism(factor: str) -> Realism:
    fields = FACTORS[factor]
    return replace(Realism(), profile=f"ablation:{factor}", **{k: getattr(PAPER, k) for k in fields})


def run_factor(args, estimator: str, factor: str, without: str = "") -> dict:
    """One row: ``estimator`` under the realism ``factor``; with ``without``, the usseg estimator with
    that part (``PARTS``) set back to the paper's method."""
    centerline, planner = estimator_params(estimator)
    if without:
        c_back, p_back = PARTS[without]
        centerline, planner = replace(centerline, **c_back), replace(planner, **p_back)
    normal = "contacts" if factor in ("normal", "all") else "given"
    base = SweepSpec(
        robot=args.robot,
        length_mm=args.length_mm,
        centerline=centerline,
        planner=planner,
        estimator=estimator,
        realism=factor_realism(factor),
        normal_source=normal,
        seed=args.seed,
    )
    specs = protocol_specs("phantom", base, args.initial_error_deg, args.repeats, args.seed)
    label = f"usseg without {without}" if without else estimator
    res = run_sweeps(specs, workers=args.workers, desc=f"{label} / {factor}")
    m = aggregate(res, MetricParams())
    return {"estimator": label, "factor": factor, "n_sweeps": len(res), "metrics": m}


def row(rec: dict) -> dict:
    m = rec["metrics"]
    out = {"estimator": rec["estimator"], "factor": rec["factor"], "n_sweeps": rec["n_sweeps"]}
    for name, key, stat in COLUMNS:
        v = m.get(key)
        out[name] = v if stat is None else (v or {}).get(stat)
    return out


def write_tables(rows: list[dict], out: Path) -> None:
    names = ["estimator", "factor", "n_sweeps"] + [c[0] for c in COLUMNS]
    with open(out / "ablation.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=names)
        w.writeheader()
        w.writerows(rows)

    def fmt(v):
        return "-" if v is None else (f"{v:.3g}" if isinstance(v, float) else str(v))

    lines = [
        "| " + " | ".join(names) + " |",
        "|" + "---|" * len(names),
        "| paper (Table II) | | 40 | 3.7 | 0.24 | 0.77 | 2.6 | | | | | |",
    ]
    lines += ["| " + " | ".join(fmt(r[n]) for n in names) + " |" for r in rows]
    (out / "ablation.md").write_text("\n".join(lines) + "\n")


def plot(rows: list[dict], out: Path) -> None:
    import io

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    group, bar = ("factor", "estimator")
    if len({r["factor"] for r in rows}) == 1:  # --parts: one world, one bar group per estimator variant
        group, bar = bar, group
    factors = list(dict.fromkeys(r[group] for r in rows))
    ests = list(dict.fromkeys(r[bar] for r in rows))
    fig, axes = plt.subplots(1, 4, figsize=(17, 5))
    x = np.arange(len(factors))
    width = 0.8 / max(len(ests), 1)
    for ax, (name, _, _) in zip(axes, COLUMNS[:4]):
        for i, est in enumerate(ests):
            vals = [next((r[name] for r in rows if r[group] == f and r[bar] == est), None) for f in factors]
            ax.bar(x + (i - (len(ests) - 1) / 2) * width, [np.nan if v is None else v for v in vals], width, label=est)
        ax.axhline(PAPER_TABLE_II[name], color="k", ls="--", lw=1, label="paper Table II")
        ax.set_xticks(x)
        ax.set_xticklabels(factors, rotation=45, ha="right", fontsize=8)
        ax.set_title(name + " (as the paper measured)")
        ax.grid(alpha=0.3, axis="y")
    axes[0].legend(fontsize=8)
    fig.suptitle("each error source of --realism paper alone, and all together (mean over steady-state frames)")
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=110)
    atomic_write_bytes(out / "ablation.png", buf.getvalue())
    plt.close(fig)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", required=True)
    ap.add_argument("--robot", default="mujoco", choices=("mujoco", "kinematic"))
    ap.add_argument("--repeats", type=int, default=2, help="sweeps per initial error and factor")
    ap.add_argument("--initial-error-deg", default="0,15,30,45")
    ap.add_argument("--length-mm", type=float, default=80.0)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--estimators", default="paper,usseg")
    ap.add_argument("--factors", default=",".join(FACTORS), help="comma list of " + ", ".join(FACTORS))
    ap.add_argument("--parts", action="store_true", help="what each usseg estimator part buys (realism paper)")
    args = ap.parse_args()
    args.initial_error_deg = [float(v) for v in args.initial_error_deg.split(",")]
    factors = [f.strip() for f in args.factors.split(",")]
    unknown = [f for f in factors if f not in FACTORS]
    if unknown:
        raise SystemExit(f"error: unknown factor(s) {unknown}; choose from {', '.join(FACTORS)}")
    out = Path(args.out)
    (out / "runs").mkdir(parents=True, exist_ok=True)
    if args.parts:  # (estimator, factor, part set back) of every row
        jobs = [("usseg", "all", ""), *(("usseg", "all", part) for part in PARTS), ("paper", "all", "")]
    else:
        jobs = [(est, factor, "") for est in args.estimators.split(",") for factor in factors]
    rows = []
    for est, factor, without in jobs:
        tag = f"usseg_without_{without}" if without else est
        path = out / "runs" / (re.sub(r"[^A-Za-z0-9.-]+", "_", f"{tag}_{factor}") + ".json")
        if path.is_file():
            rec = json.loads(path.read_text())
        else:
            rec = run_factor(args, est, factor, without)
            atomic_write_json(path, clean_json(rec))
        rows.append(row(rec))
        r = rows[-1]
        print(
            f"{rec['estimator']:6s} {factor:14s} e_or {r['e_or_rea_deg']:.2f} deg  e_ce {r['e_ce_mm']:.3f} mm  "
            f"e_ra {r['e_ra_mm']:.3f} mm  t_or {r['t_or_s']}  (exact: e_or {r['exact e_or_rea_deg']:.2f}, "
            f"e_ra {r['exact e_ra_mm']:.3f})",
            flush=True,
        )
    write_tables(rows, out)
    plot(rows, out)
    print(f"tables: {out / 'ablation.md'}, {out / 'ablation.csv'}; plot: {out / 'ablation.png'}")


if __name__ == "__main__":
    main()
