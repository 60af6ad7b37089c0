"""Calibrate the "no vessel" rule (usseg.inference.PresenceRule) of one model without leakage.

    python benchmarks/presence_calibration.py --model FOLD/model.onnx --free DIR [--split FOLD/split.json]
        [--data DIR] [--sim-free DIR] [--max-fp 0.025] [--max-dice-drop 0.005] [--out OUT.json]

The model runs once over the labelled recordings (``--data``) and the real vessel-free
views (``--free``, ``usseg-data vessel-free``), every blob above the threshold
is measured (area as a fraction of the frame, peak probability, overlap with the
reference), and every rule of a grid is applied to those blobs. The rule is CHOSEN on the
model's training recordings only (``split.json``'s ``holdout`` names the others): the
least strict rule (smallest area, then smallest peak) whose false-positive rate on the
training recordings' vessel-free views is at most ``--max-fp`` and whose Dice drop on
their vessel frames is at most ``--max-dice-drop``. ``--max-fp`` defaults to half the
goal of 1 in 20: frames of the training recordings are optimistic (the network has seen
them, and their vessel-free views too when it was fine-tuned with negatives). It is then REPORTED on the held-out
recordings (and on ``--sim-free``, simulated frames without a vessel): false-positive
rate on vessel-free frames, miss rate and Dice on vessel frames with and without the
rule. Dice here is every frame alone, largest passing blob (``--track none``); the
command printed at the end re-scores the held-out recordings with ``usseg-eval segment``
and its tracking.
"""

from __future__ import annotations

import argparse
import json
import sys
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
from scipy import ndimage
from tqdm import tqdm

from usseg.atomic import atomic_write_json
from usseg.dataset import load_pair, open_dataset
from usseg.errors import UsageError, UssegError
from usseg.grouping import recording_of
from usseg.inference import PresenceRule, SegmentationModel
from usseg.outputs import check_file_writable

DEFAULT_DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "carotid_momot_dev"
AREAS = (0.0, 0.0005, 0.001, 0.002, 0.003, 0.004, 0.005, 0.0075, 0.01, 0.015, 0.02, 0.03)
PEAKS = (0.0, 0.6, 0.7, 0.8, 0.9, 0.95, 0.97, 0.98, 0.99, 0.995, 0.999)


@dataclass(frozen=True)
class Blobs:
    """The thresholded blobs of one frame: area fraction, peak probability, pixels shared with the reference."""

    set_name: str  # "data", "free" or "sim_free"
    recording: str
    ref_px: int
    area: np.ndarray
    area_px: np.ndarray
    peak: np.ndarray
    overlap_px: np.ndarray

    def dice(self, rule: PresenceRule) -> float:
        """Dice of the largest blob that passes ``rule`` (1 when neither it nor the reference exist)."""
        ok = (self.area >= rule.min_area_fraction) & (self.peak >= rule.min_peak_probability)
        if not ok.any():
            return 0.0 if self.ref_px else 1.0
        k = int(np.argmax(np.where(ok, self.area_px, -1)))
        return 2.0 * float(self.overlap_px[k]) / float(self.area_px[k] + self.ref_px)

    def found(self, rule: PresenceRule) -> bool:
        return bool(((self.area >= rule.min_area_fraction) & (self.peak >= rule.min_peak_probability)).any())


def measure(model: SegmentationModel, data: Path, set_name: str, progress: bool) -> list[Blobs]:
    """Every frame of ``data`` through the model (presence rule off), its blobs measured."""
    index = open_dataset(data)
    groups = recording_of(index)
    out = []
    for name in tqdm(index.names, desc=set_name, disable=not progress, mininterval=2):
        image, ref = load_pair(index, name)
        seg = model.segment(image)
        n, labels, stats, _ = cv2.connectedComponentsWithStats(seg.all_blobs_mask, connectivity=8)
        idx = np.arange(1, n)
        area_px = stats[1:, cv2.CC_STAT_AREA].astype(np.int64)
        peak = np.asarray(ndimage.maximum(seg.probability, labels, idx)) if n > 1 else np.zeros(0)
        overlap = np.asarray(ndimage.sum(ref > 0, labels, idx)) if n > 1 else np.zeros(0)
        out.append(
            Blobs(set_name, groups[name], int((ref > 0).sum()), area_px / ref.size, area_px, peak, overlap.astype(int))
        )
    return out


def rates(frames: list[Blobs], rule: PresenceRule, off: PresenceRule) -> dict:
    """False-positive rate (frames without a reference vessel), miss rate and Dice (frames with one)."""
    free = [f for f in frames if not f.ref_px]
    vessel = [f for f in frames if f.ref_px]
    out: dict = {"n_vessel_free": len(free), "n_vessel_frames": len(vessel)}
    if free:
        out["false_positive_rate"] = float(np.mean([f.found(rule) for f in free]))
        out["false_positive_rate_off"] = float(np.mean([f.found(off) for f in free]))
    if vessel:
        out["miss_rate"] = float(np.mean([not f.found(rule) for f in vessel]))
        out["miss_rate_off"] = float(np.mean([not f.found(off) for f in vessel]))
        out["dice"] = float(np.mean([f.dice(rule) for f in vessel]))
        out["dice_off"] = float(np.mean([f.dice(off) for f in vessel]))
        out["dice_drop"] = out["dice_off"] - out["dice"]
    return out


def choose(train: list[Blobs], max_fp: float, max_drop: float) -> tuple[PresenceRule | None, list[dict]]:
    """The least strict rule of the grid that meets both goals on the training recordings, and the grid."""
    off = PresenceRule()
    grid, best = [], None
    for area in AREAS:
        for peak in PEAKS:
            rule = PresenceRule(area, peak)
            r = rates(train, rule, off)
            grid.append({"min_area_fraction": area, "min_peak_probability": peak, **r})
            if best is None and r["false_positive_rate"] <= max_fp and r["dice_drop"] <= max_drop:
                best = rule
    return best, grid


def held_out_of(split: Path | None, recordings: set[str], holdout: str) -> list[str]:
    if holdout:
        held = [h for h in holdout.split(",") if h]
    elif split is not None:
        held = list(json.loads(split.read_text()).get("holdout") or [])
    else:
        raise UsageError("name the held-out recordings: --split FOLD/split.json or --holdout REC[,REC]")
    unknown = sorted(set(held) - recordings)
    if not held or unknown:
        raise UsageError(f"held-out recordings {unknown or held}: not recordings of the data")
    if set(held) == recordings:
        raise UsageError("every recording is held out: nothing is left to calibrate on")
    return held


def main(argv: list[str]) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--model", type=Path, required=True)
    ap.add_argument("--data", type=Path, default=DEFAULT_DATA, help="labelled recordings (vessel frames)")
    ap.add_argument("--free", type=Path, required=True, help="real vessel-free views (usseg-data vessel-free)")
    ap.add_argument("--sim-free", type=Path, default=None, help="simulated frames, those without a vessel scored")
    ap.add_argument("--split", type=Path, default=None, help="split.json of the model's training (its holdout)")
    ap.add_argument("--holdout", default="", metavar="REC[,REC]", help="held-out recordings (instead of --split)")
    ap.add_argument("--max-fp", type=float, default=0.025, help="on the training recordings (default 0.025)")
    ap.add_argument("--max-dice-drop", type=float, default=0.005)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--out", type=Path, default=None, help="JSON with the grid, the rule and the held-out rates")
    ap.add_argument("--no-progress", action="store_true")
    a = ap.parse_args(argv)
    if a.out:
        check_file_writable(a.out)
    recordings = set(recording_of(open_dataset(a.data)).values())
    held = held_out_of(a.split, recordings, a.holdout)
    model = SegmentationModel(a.model, threads=a.threads, presence=PresenceRule())
    frames = measure(model, a.data, "data", not a.no_progress) + measure(model, a.free, "free", not a.no_progress)
    sim = measure(model, a.sim_free, "sim_free", not a.no_progress) if a.sim_free else []
    train = [f for f in frames if f.recording not in held]
    test = [f for f in frames if f.recording in held]
    rule, grid = choose(train, a.max_fp, a.max_dice_drop)
    if rule is None:
        print(f"no rule of the grid meets false positives <= {a.max_fp} and a Dice drop <= {a.max_dice_drop}")
        rule = PresenceRule()
    off = PresenceRule()
    result = {
        "model": str(a.model),
        "held_out": held,
        "rule": {"min_area_fraction": rule.min_area_fraction, "min_peak_probability": rule.min_peak_probability},
        "criterion": {"max_fp": a.max_fp, "max_dice_drop": a.max_dice_drop, "chosen_on": "training recordings"},
        "training": rates(train, rule, off),
        "held_out_rates": rates(test, rule, off),
        "simulated_vessel_free": rates([f for f in sim if not f.ref_px], rule, off) if sim else None,
        "grid_training": grid,
        "grid_held_out": [
            {**g, **rates(test, PresenceRule(g["min_area_fraction"], g["min_peak_probability"]), off)} for g in grid
        ],
    }
    for part in ("training", "held_out_rates", "simulated_vessel_free"):
        r = result[part]
        if r:
            print(
                f"{part:<22} " + ", ".join(f"{k} {v:.3f}" if isinstance(v, float) else f"{k} {v}" for k, v in r.items())
            )
    print(f"rule: --presence {rule.min_area_fraction},{rule.min_peak_probability} (chosen on the training recordings)")
    if a.out:
        atomic_write_json(a.out, result)
        print(f"JSON: {a.out}")
    return 0


if __name__ == "__main__":
    try:
        raise SystemExit(main(sys.argv[1:]))
    except (UssegError, OSError) as e:
        print(f"error: {e}", file=sys.stderr)
        raise SystemExit(2) from None
