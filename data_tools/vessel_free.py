"""``usseg-data vessel-free``: real frames without a vessel, cut from labelled recordings.

    usseg-data vessel-free --data LABELLED --out DIR [--per-frame 3] [--seed 0] [--recordings REC,...]

A network trained only on frames that each hold a vessel reports one in every frame. Labelled
recordings rarely have a frame without a lumen, so vessel-free views are cut from them:
windows of 30-60 % of the frame's width and height (aspect 0.8-1.25) that keep clear of
the labelled vessel by one lumen diameter sideways and half a diameter up and down (beside
and above the carotid is where the unlabelled jugular vein lies). At least 40 % of a
window's pixels must hold echoes (grey > 10, not only the black far field). Crops keep their
pixels; training and ``usseg-eval segment`` resize each to the network input, so tissue
appears 1.7-3.3x larger than in a whole frame (a harder test than a whole vessel-free
frame). The output is a dataset folder of empty masks whose manifest names each crop's
recording, source frame and box (so ``usseg-train --holdout`` and ``--groups`` treat them by
recording), and ``contact_sheet.png`` to check by eye that no lumen got in. Use it as a
second ``usseg-train --data`` folder with ``--loss dice_bce`` (with the dice loss alone an
empty frame teaches nothing; README, presence), or as a test set.
"""

from __future__ import annotations

import argparse
import os
import shutil
from pathlib import Path

import cv2
import numpy as np
from tqdm import tqdm

from usseg.atomic import atomic_write_png, remove_leftovers, staging_dir
from usseg.cli_util import UsageError
from usseg.dataset import load_pair, open_dataset, write_frame, write_manifest
from usseg.grouping import recording_of
from usseg.outputs import check_folder_writable

MIN_ECHO_SHARE = 0.4  # of a window's pixels brighter than grey 10
WINDOW_FRACTION = (0.3, 0.6)  # of the frame's width (and, clipped, its height)
ASPECT = (0.8, 1.25)


def keep_out_zone(mask: np.ndarray) -> np.ndarray:
    """The vessel's box grown by one diameter sideways and half a diameter up and down."""
    ys, xs = np.nonzero(mask)
    zone = np.zeros(mask.shape, bool)
    if not len(xs):
        return zone
    d = max(xs.max() - xs.min(), ys.max() - ys.min()) + 1
    y0, y1 = max(0, ys.min() - d // 2), min(mask.shape[0], ys.max() + d // 2 + 1)
    x0, x1 = max(0, xs.min() - d), min(mask.shape[1], xs.max() + d + 1)
    zone[y0:y1, x0:x1] = True
    return zone


def crop_boxes(image: np.ndarray, mask: np.ndarray, rng: np.random.Generator, n: int, tries: int = 400) -> list:
    """Up to ``n`` boxes (x, y, w, h) clear of the vessel, with echoes, not the same view twice."""
    h, w = image.shape
    zone = keep_out_zone(mask)
    found: list[tuple[int, int, int, int]] = []
    for _ in range(tries):
        if len(found) == n:
            break
        cw = int(w * rng.uniform(*WINDOW_FRACTION))
        ch = int(np.clip(cw * rng.uniform(*ASPECT), WINDOW_FRACTION[0] * h, WINDOW_FRACTION[1] * h))
        x, y = int(rng.integers(0, w - cw + 1)), int(rng.integers(0, h - ch + 1))
        window = image[y : y + ch, x : x + cw]
        if zone[y : y + ch, x : x + cw].any() or (window > 10).mean() < MIN_ECHO_SHARE:
            continue
        if any(abs(x - a) < cw // 4 and abs(y - b) < ch // 4 for a, b, _, _ in found):
            continue
        found.append((x, y, cw, ch))
    return found


def contact_sheet(path: Path, crops: list[np.ndarray], n: int = 24) -> None:
    """Up to ``n`` crops, evenly picked, as a 6-wide grid of 192 px tiles."""
    tiles = [cv2.resize(c, (192, 192)) for c in crops[:: max(1, len(crops) // n)][:n]]
    while len(tiles) % 6:
        tiles.append(np.zeros((192, 192), np.uint8))
    atomic_write_png(path, np.vstack([np.hstack(tiles[i : i + 6]) for i in range(0, len(tiles), 6)]))


def run(args: argparse.Namespace) -> int:
    out = Path(args.out)
    if out.exists():
        raise UsageError(f"{out}: already exists; vessel-free writes a new dataset (choose another --out)")
    if args.per_frame < 1:
        raise UsageError(f"--per-frame {args.per_frame}: expected a whole number >= 1")
    check_folder_writable(out)
    index = open_dataset(Path(args.data))
    groups = recording_of(index)
    wanted = {r for r in args.recordings.split(",") if r}
    unknown = wanted - set(groups.values())
    if unknown:
        raise UsageError(f"--recordings {','.join(sorted(unknown))}: not recordings of {args.data}")
    order = {n: k for k, n in enumerate(index.names)}  # a crop's draw depends on its frame, not on the filter
    names = [n for n in index.names if not wanted or groups[n] in wanted]
    out.parent.mkdir(parents=True, exist_ok=True)
    remove_leftovers(out.parent)
    stage = staging_dir(out.parent, out.name)
    try:
        rows: list[dict] = []
        crops: list[np.ndarray] = []
        for name in tqdm(names, desc="vessel-free", unit="frame", disable=None):
            image, mask = load_pair(index, name)
            rng = np.random.default_rng([args.seed, order[name]])
            for j, (x, y, cw, ch) in enumerate(crop_boxes(image, mask, rng, args.per_frame)):
                crop = f"{name}_crop{j}"
                crops.append(np.ascontiguousarray(image[y : y + ch, x : x + cw]))
                write_frame(stage, crop, crops[-1], np.zeros((ch, cw), np.uint8))
                rows.append({"name": crop, "recording": groups[name], "source": name, "box_xywh": [x, y, cw, ch],
                             "has_vessel": False})  # fmt: skip
        if not rows:
            raise UsageError(f"{args.data}: no frame has room for a window clear of its vessel")
        write_manifest(stage, {"source": str(args.data), "note": "vessel-free crops of labelled frames"}, rows)
        contact_sheet(stage / "contact_sheet.png", [crops[k] for k in np.argsort([r["name"] for r in rows])])
        os.replace(stage, out)
    finally:
        if stage.exists():
            shutil.rmtree(stage, ignore_errors=True)
    n_src = len({r["source"] for r in rows})
    print(f"{out}: {len(rows)} vessel-free crops from {n_src} frames; check {out / 'contact_sheet.png'} by eye")
    return 0


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "vessel-free",
        help="cut vessel-free views from labelled frames (negatives for training, a test of false positives)",
        description=__doc__.split("\n\n")[0],
    )
    p.add_argument("--data", required=True, help="labelled dataset folder (images/, masks/)")
    p.add_argument("--out", required=True, help="new dataset folder for the crops")
    p.add_argument("--per-frame", type=int, default=3, help="crops per frame at most (default 3)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--recordings", default="", metavar="REC[,REC]", help="only these recordings (default: all)")
    p.set_defaults(func=run)
