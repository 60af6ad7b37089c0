"""How simulated views differ from real ones around the vessel, in numbers a person can check by eye.

    python benchmarks/sim_vs_real.py --sim DIR [--real DIR] [--frames 150] [--seed 0] [--out outputs/sim_vs_real]

Both folders are labelled datasets (``usseg-data simulate`` output, a real recording folder). Every frame is
resized to the network grid (256x256, as for training) and measured around its largest labelled blob; the
table gives the median over up to ``--frames`` frames of each folder (frames without a blob are skipped):

- ``frame_grey``, ``near_black``: mean grey of the frame and its share of pixels below 15;
- ``lumen_grey``; ``ring_grey``: the band up to 7 px outside the lumen;
- ``top_wall_grey`` / ``bottom_wall_grey``: the 4 rows just above / below the lumen, within its width;
- ``beside_grey``: the rows of the lumen, one lumen width either side of it;
- ``below_grey`` / ``below_beside_grey``: mean grey of a box one lumen height deep under the lumen, and of the
  same rows one lumen width either side;
- ``enhancement``: mean grey of a box one lumen height deep under the lumen over that of the same rows one
  lumen width either side (posterior enhancement, as a reader sees it: fluid attenuates less than tissue);
- the lateral edge profile: mean grey against the signed distance to the lumen edge (px; 0 is the lumen's
  outermost pixel, 1 the first outside) where the edge faces sideways (within 45 degrees of horizontal: no specular wall there).

A statistic far apart between the two columns is a cue the simulator teaches differently from the scanner.
Writes ``OUT/stats.json``, ``OUT/table.md`` and ``OUT/edge_profile.png``.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import cv2
import numpy as np
from carotid_cv import DEFAULT_DATA  # benchmarks/ is the script's folder

from usseg.atomic import atomic_write_json, atomic_write_text
from usseg.cli_util import run_cli
from usseg.dataset import load_pair, open_dataset
from usseg.errors import UsageError
from usseg.inference import select_blob

GRID_HW = (256, 256)
SIDEWAYS_FROM_VERTICAL_DEG = 45.0  # the edge profile: where the lumen edge faces at least this far from the beam
PROFILE_PX = np.arange(-8, 11)  # signed distance to the lumen edge, network pixels
STATS = ("frame_grey", "near_black", "lumen_grey", "ring_grey", "top_wall_grey", "bottom_wall_grey",
         "beside_grey", "below_grey", "below_beside_grey", "enhancement")  # fmt: skip


def largest_blob(mask: np.ndarray) -> np.ndarray | None:
    """The largest labelled blob (``usseg.inference.select_blob``'s rule without tracking), None without one."""
    blob, centroid, _ = select_blob(mask)
    return blob if centroid is not None else None


def _mean(a: np.ndarray) -> float:
    return float(a.mean()) if a.size else float("nan")


def frame_stats(image: np.ndarray, blob: np.ndarray) -> dict[str, float]:
    """The statistics of one frame around the lumen ``blob`` (uint8 {0,1}, same shape as ``image``)."""
    img = image.astype(np.float32)
    inside = blob > 0
    ys, xs = np.nonzero(inside)
    y0, y1, x0, x1 = ys.min(), ys.max() + 1, xs.min(), xs.max() + 1
    h, w = y1 - y0, x1 - x0
    ring = (cv2.dilate(blob, np.ones((15, 15), np.uint8)) > 0) & ~inside

    def beside(r0: int, r1: int) -> np.ndarray:
        return np.concatenate([img[r0:r1, max(0, x0 - w) : x0].ravel(), img[r0:r1, x1 : x1 + w].ravel()])

    below = img[y1 : y1 + h, x0:x1]
    below_beside = beside(y1, y1 + h)
    return {
        "frame_grey": float(img.mean()),
        "near_black": float((img < 15).mean()),
        "lumen_grey": _mean(img[inside]),
        "ring_grey": _mean(img[ring]),
        "top_wall_grey": _mean(img[max(0, y0 - 4) : y0, x0:x1]),
        "bottom_wall_grey": _mean(img[y1 : y1 + 4, x0:x1]),
        "beside_grey": _mean(beside(y0, y1)),
        "below_grey": _mean(below),
        "below_beside_grey": _mean(below_beside),
        "enhancement": _mean(below) / (_mean(below_beside) + 1.0) if below.size and below_beside.size else np.nan,
    }


def edge_profile(image: np.ndarray, blob: np.ndarray) -> np.ndarray:
    """Mean grey at each of PROFILE_PX signed distances to the lumen edge, on its sideways-facing part."""
    inside = (blob > 0).astype(np.uint8)
    # 0: the lumen's outermost pixels, 1: the first pixels outside, -1: one pixel further in
    outside = cv2.distanceTransform(1 - inside, cv2.DIST_L2, 5)
    depth = cv2.distanceTransform(inside, cv2.DIST_L2, 5)
    signed = np.where(inside > 0, 1.0 - depth, outside)
    ys, xs = np.nonzero(inside)
    yy, xx = np.mgrid[: blob.shape[0], : blob.shape[1]]
    angle = np.abs(np.arctan2(yy - ys.mean(), xx - xs.mean()))  # 0 right, pi/2 straight down or up, pi left
    sideways = np.abs(angle - np.pi / 2) > np.radians(SIDEWAYS_FROM_VERTICAL_DEG)
    img = image.astype(np.float32)
    out = np.full(len(PROFILE_PX), np.nan)
    for k, d in enumerate(PROFILE_PX):
        sel = sideways & (np.abs(signed - d) < 0.5)
        if sel.any():
            out[k] = img[sel].mean()
    return out


def summarise(folder: Path, frames: int, seed: int) -> dict:
    """Median of every statistic and the mean edge profile over up to ``frames`` frames of ``folder``."""
    index = open_dataset(folder)
    names = list(index.names)
    chosen = [names[i] for i in sorted(np.random.default_rng(seed).permutation(len(names))[:frames])]
    rows, profiles = [], []
    for name in chosen:
        image, mask = load_pair(index, name, GRID_HW)
        blob = largest_blob(mask)
        if blob is None:
            continue
        rows.append(frame_stats(image, blob))
        profiles.append(edge_profile(image, blob))
    if not rows:
        raise UsageError(f"{folder}: none of its {len(chosen)} frames holds a labelled vessel; give a labelled folder")
    return {
        "folder": str(folder),
        "frames": len(rows),
        "median": {k: float(np.nanmedian([r[k] for r in rows])) for k in STATS},
        "edge_profile": {int(d): float(v) for d, v in zip(PROFILE_PX, np.nanmean(np.array(profiles), axis=0))},
    }


def table_md(real: dict, sim: dict) -> str:
    lines = [f"| statistic (median over frames) | real ({real['frames']} frames) | simulated ({sim['frames']}) |",
             "|---|---|---|"]  # fmt: skip
    for k in STATS:
        lines.append(f"| {k} | {real['median'][k]:.3g} | {sim['median'][k]:.3g} |")
    lines += ["", "| distance to the lumen edge (px) | " + " | ".join(map(str, PROFILE_PX)) + " |",
              "|---|" + "---|" * len(PROFILE_PX)]  # fmt: skip
    for name, s in (("real", real), ("simulated", sim)):
        lines.append(f"| {name} | " + " | ".join(f"{v:.0f}" for v in s["edge_profile"].values()) + " |")
    return "\n".join(lines) + "\n"


def plot(real: dict, sim: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5.2, 3.2))
    for name, s in (("real", real), ("simulated", sim)):
        ax.plot(list(s["edge_profile"]), list(s["edge_profile"].values()), marker="o", ms=3, label=name)
    ax.axvline(0, color="grey", lw=0.8, ls=":")
    ax.set_xlabel("distance to the labelled lumen edge (px; 0: its outermost pixels)")
    ax.set_ylabel("mean grey, sideways edges")
    ax.set_title(
        f"enhancement below the lumen: real {real['median']['enhancement']:.2f}x, "
        f"simulated {sim['median']['enhancement']:.2f}x",
        fontsize=9,
    )
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv: list[str]) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sim", type=Path, required=True, help="simulated dataset folder")
    ap.add_argument("--real", type=Path, default=DEFAULT_DATA, help="real labelled folder (default: shared carotid)")
    ap.add_argument("--frames", type=int, default=150, help="frames measured per folder (default 150)")
    ap.add_argument("--seed", type=int, default=0, help="which frames, when a folder has more")
    ap.add_argument("--out", type=Path, default=Path("outputs/sim_vs_real"))
    a = ap.parse_args(argv)
    if a.frames < 1:
        raise UsageError(f"--frames {a.frames}: must be at least 1")
    for flag, folder in (("--sim", a.sim), ("--real", a.real)):
        if not (folder / "images").is_dir():
            raise UsageError(f"{flag} {folder}: no images/ folder; give a labelled dataset folder")
    a.out.mkdir(parents=True, exist_ok=True)  # before the work: an unwritable --out is one line, not a lost run
    real, sim = summarise(a.real, a.frames, a.seed), summarise(a.sim, a.frames, a.seed)
    atomic_write_json(a.out / "stats.json", {"real": real, "sim": sim})
    atomic_write_text(a.out / "table.md", table_md(real, sim))
    plot(real, sim, a.out / "edge_profile.png")
    print(table_md(real, sim) + f"-> {a.out / 'stats.json'}, {a.out / 'table.md'}, {a.out / 'edge_profile.png'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(run_cli(main, sys.argv[1:]))
