"""``usseg-eval segment``: score an exported model on any images/ + masks/ folder.

    usseg-eval segment --model MODEL.onnx --data DIR [--json OUT] [--threads N] [--save-masks FOLDER]

Every frame goes through ``usseg.inference.SegmentationModel`` (the runtime
the robot uses: resize to the network, threshold, blob selection), at the
frame's own size. Frames of one recording are segmented in order (the
manifest's ``frame_index``, else the natural order of the names) and keep the
blob nearest the previous frame's vessel, as the paper does; the first frame
keeps the blob nearest the recording's median largest-blob centroid, and only
blobs at least half as large as the largest compete (frames in a folder are
sparse samples, not a 50 fps stream); ``--track none``: every frame alone,
largest blob. Reports Dice mean ± SD, IoU, HD95 and ASSD in mm (the
conventions of ``usseg.metrics``), per-recording means when the manifest names
recordings (dataset.json rows or a manifest.csv ``sequence`` column), the
median and p95 latency per frame (whole wrapper call, after warm-up), a
per-image CSV, and an overlay sheet of the worst and best frames. The printed
table has the layout of the paper's Table I.
"""

from __future__ import annotations

import argparse
import csv
import io
import time
from dataclasses import asdict
from pathlib import Path

import cv2
import numpy as np
from tqdm import tqdm

from usseg.atomic import atomic_write_bytes, atomic_write_json, atomic_write_png, atomic_write_text
from usseg.cli_util import UsageError
from usseg.dataset import DatasetIndex, load_pair, natural_key, open_dataset
from usseg.grouping import recording_of
from usseg.inference import PresenceRule, SegmentationModel
from usseg.metrics import dice_iou, outline_dice, placed, score_frame, summarise
from usseg.outputs import check_file_writable, check_folder_writable, finite_or_null, writing


def add_parser(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "segment",
        help="Dice/IoU/HD95/ASSD and latency of an ONNX model on a dataset folder",
        description=__doc__.splitlines()[0],
    )
    p.add_argument("--model", required=True, type=Path, help="model exported by usseg-export onnx")
    p.add_argument("--data", required=True, type=Path, help="folder with images/ and masks/ (any size)")
    p.add_argument("--json", type=Path, default=None, help="write the summary JSON here (CSV and sheet go beside it)")
    p.add_argument("--csv", type=Path, default=None, help="per-image CSV (default: beside --json)")
    p.add_argument(
        "--sheet", type=Path, default=None, help="overlay sheet PNG of worst/best frames (default: beside --json)"
    )
    p.add_argument(
        "--save-masks",
        type=Path,
        default=None,
        metavar="FOLDER",
        help="write predicted masks (0/255 PNG, same names, input size)",
    )
    p.add_argument("--threads", type=int, default=2, help="onnxruntime intra-op threads (default 2)")
    p.add_argument("--device", default="auto", choices=["auto", "cpu", "cuda"])
    p.add_argument(
        "--spacing-mm",
        default=None,
        metavar="LAT,AX",
        help="pixel spacing of the input frames when the dataset has none (mm per column,row)",
    )
    p.add_argument("--groups", default="", metavar="REC[,REC]", help="score only these recordings")
    p.add_argument("--name", default=None, help="dataset label in the table (default: folder name)")
    p.add_argument(
        "--track",
        default="auto",
        choices=["auto", "none"],
        help="auto: within a recording keep the blob nearest the previous frame's (the paper's rule); "
        "none: every frame alone, largest blob",
    )
    p.add_argument(
        "--presence",
        default=None,
        metavar="AREA,PEAK|off",
        help="when a blob counts as a vessel: minimum area (fraction of the frame) and peak probability "
        "(default: the model's rule, else usseg.inference.PresenceRule); off: every blob",
    )
    p.add_argument("--no-progress", action="store_true")
    p.set_defaults(func=run)


def _spacing_for(index, name, image_hw, args_spacing, meta):
    sp = index.spacing_of(name)
    if sp:
        return tuple(sp), "dataset"
    if args_spacing:
        return args_spacing, "--spacing-mm"
    msp = meta.get("pixel_spacing_mm")
    if msp:
        h_net, w_net = meta["input_hw"]
        return (
            msp[0] * w_net / image_hw[1],
            msp[1] * h_net / image_hw[0],
        ), "model (scaled; assumes the training field of view)"
    return (1.0, 1.0), "unknown (distances in pixels)"


def overlay(image: np.ndarray, ref: np.ndarray, pred: np.ndarray, label: str) -> tuple[np.ndarray, str]:
    rgb = cv2.cvtColor(image, cv2.COLOR_GRAY2RGB)
    for m, colour in ((ref, (0, 255, 0)), (pred, (255, 40, 40))):
        cnts, _ = cv2.findContours(m.astype(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
        cv2.drawContours(rgb, cnts, -1, colour, max(1, image.shape[0] // 200))
    return rgb, label


def write_sheet(path: Path, tiles: list) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    n = len(tiles)
    cols = min(4, n)
    rows = -(-n // cols)
    fig, axes = plt.subplots(rows, cols, figsize=(3 * cols, 3.1 * rows), squeeze=False)
    for ax in axes.ravel():
        ax.axis("off")
    for ax, (rgb, label) in zip(axes.ravel(), tiles):
        ax.imshow(rgb)
        ax.set_title(label, fontsize=7)
    fig.suptitle("green: reference, red: prediction (top: worst, bottom: best)", fontsize=8)
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=90)
    plt.close(fig)
    atomic_write_bytes(path, buf.getvalue())


def tracking_order(index: DatasetIndex, groups: dict, names: list[str]) -> list[str]:
    """Frames grouped by recording, each recording in acquisition order."""

    def key(n):
        fi = index.rows.get(n, {}).get("frame_index")
        return (natural_key(groups[n]), 0 if fi is not None else 1, fi if fi is not None else 0, natural_key(n))

    return sorted(names, key=key)


def evaluate(
    model: SegmentationModel,
    data: Path,
    spacing_mm: tuple[float, float] | None = None,
    groups_filter: tuple[str, ...] | list[str] = (),
    save_masks: Path | None = None,
    progress: bool = True,
    track: bool = True,
) -> tuple[dict, list[dict], list]:
    """(summary, per-image rows, overlay tiles) of ``model`` on the dataset folder ``data``."""
    index = open_dataset(data)
    groups, names, track = frames_to_score(index, data, groups_filter, track)
    # frames in a folder are sparse samples of a recording, not a 50 fps stream: a small false
    # blob can lie nearer the previous vessel than the vessel itself
    ratio = 0.5 if track else 0.0
    warm = load_pair(index, names[0])[0]
    for _ in range(3):
        model.segment(warm)
    start = tracking_starts(model, index, groups, names) if track else {}
    rows, scores, prev_of, spacing_source = score_frames(
        model, index, groups, names, start, track, ratio, spacing_mm, save_masks, progress
    )
    summary = summarise_run(model, data, rows, scores, spacing_source, track)
    tiles = overlay_tiles(model, index, rows, prev_of, ratio)
    return summary, rows, tiles


def frames_to_score(
    index: DatasetIndex, data: Path, groups_filter: tuple[str, ...] | list[str], track: bool
) -> tuple[dict, list[str], bool]:
    """(recording of each frame, the frames to score in scoring order, whether to track): tracking only
    when some recording holds several frames, and then in acquisition order."""
    if not index.names:
        raise UsageError(f"{data}: dataset has no frames in images/")
    groups = recording_of(index)
    names = [n for n in index.names if not groups_filter or groups[n] in groups_filter]
    if not names:
        raise UsageError(f"{data}: no frame belongs to --groups {','.join(groups_filter)}")
    track = track and len(set(groups[n] for n in names)) < len(names)
    if track:
        names = tracking_order(index, groups, names)
    return groups, names, track


def tracking_starts(
    model: SegmentationModel, index: DatasetIndex, groups: dict, names: list[str]
) -> dict[str, tuple | None]:
    """Where each recording's tracking starts: the median centroid of every frame's largest blob,
    so one frame whose largest blob is another vessel cannot capture the whole recording."""
    cents: dict[str, list] = {}
    for name in names:
        c = model.segment(load_pair(index, name)[0]).centroid_uv
        if c is not None:
            cents.setdefault(groups[name], []).append(c)
    return {g: tuple(float(x) for x in np.median(np.asarray(v), axis=0)) for g, v in cents.items()}


def score_frames(
    model: SegmentationModel,
    index: DatasetIndex,
    groups: dict,
    names: list[str],
    start: dict,
    track: bool,
    ratio: float,
    spacing_mm: tuple[float, float] | None,
    save_masks: Path | None,
    progress: bool,
) -> tuple[list[dict], list, dict[str, tuple | None], set[str]]:
    """Segment and score every frame in order: (rows, scores, the centroid each frame tracked from,
    where the pixel spacings came from); predicted masks saved when asked."""
    rows, scores = [], []
    prev_of: dict[str, tuple | None] = {}
    spacing_source = set()
    crops: dict[str, tuple] = {}  # (mask, label) of frames with both, kept small for the second look at each recording
    prev, prev_group = None, None
    for name in tqdm(names, desc="segment", disable=not progress, mininterval=2):
        image, ref = load_pair(index, name)
        if groups[name] != prev_group:
            prev, prev_group = start.get(groups[name]), groups[name]
        prev_of[name] = prev if track else None
        t0 = time.perf_counter()
        seg = model.segment(image, prev_of[name], ratio)
        if track and seg.centroid_uv is not None:
            prev = seg.centroid_uv
        lat = (time.perf_counter() - t0) * 1e3
        sp, src = _spacing_for(index, name, image.shape, spacing_mm, model.metadata)
        spacing_source.add(src)
        s = score_frame(seg.mask, ref, sp)
        scores.append(s)
        centred, shape = outline_dice(seg.mask, ref)
        if ref.any() and seg.mask.any():
            crops[name] = (crop_of(seg.mask), crop_of(ref))
        rows.append(
            {
                "name": name,
                "recording": groups[name],
                **s.to_dict(),
                "dice_all_blobs": score_frame(seg.all_blobs_mask, ref, sp).dice,
                "dice_centred": centred,
                "dice_shape": shape,
                "n_blobs": seg.n_blobs,
                "ref_vessel": bool(ref.any()),
                "pred_vessel": seg.found,
                "latency_ms": lat,
                "spacing_lat_mm": sp[0],
                "spacing_ax_mm": sp[1],
            }
        )
        if save_masks is not None:
            with writing(Path(save_masks) / f"{name}.png", "the evaluation stopped"):
                atomic_write_png(Path(save_masks) / f"{name}.png", seg.mask * 255)
    add_dice_at_recording_scale(rows, crops)
    return rows, scores, prev_of, spacing_source


def crop_of(mask: np.ndarray) -> tuple:
    """A small copy of a binary mask: (row, column of its box, the box's bits, the box's shape, the frame's shape)."""
    rs, cs = np.nonzero(mask)
    box = np.asarray(mask[rs.min() : rs.max() + 1, cs.min() : cs.max() + 1]) > 0
    return int(rs.min()), int(cs.min()), np.packbits(box), box.shape, np.asarray(mask).shape


def mask_of(crop: tuple) -> np.ndarray:
    r0, c0, bits, box_hw, frame_hw = crop
    out = np.zeros(frame_hw, bool)
    out[r0 : r0 + box_hw[0], c0 : c0 + box_hw[1]] = np.unpackbits(bits, count=box_hw[0] * box_hw[1]).reshape(box_hw)
    return out


def add_dice_at_recording_scale(rows: list[dict], crops: dict[str, tuple]) -> None:
    """``dice_rescaled`` in every row with a labelled vessel: the Dice with each mask scaled about its centroid by
    one factor per recording, the one that brings the recording's median area ratio to 1. That is what the model
    would score had the recording's labels been drawn at the model's outline size: a diagnostic that reads the
    labels (no model could do it), for telling an annotator's outline convention from the model's errors."""
    for rec in sorted({r["recording"] for r in rows}):
        mine = [r for r in rows if r["recording"] == rec and r["ref_px"] > 0]
        if not mine:
            continue
        ratio = area_ratio_median(mine)
        factor = 1.0 / float(np.sqrt(ratio)) if ratio > 0 else 1.0  # most frames missed: nothing to scale
        for r in mine:
            r["dice_rescaled"] = (
                dice_iou(placed(mask_of(crops[r["name"]][0]), factor), mask_of(crops[r["name"]][1]))[0]
                if r["name"] in crops
                else 0.0
            )
    for r in rows:
        r.setdefault("dice_rescaled", float("nan"))


def summarise_run(
    model: SegmentationModel, data: Path, rows: list[dict], scores: list, spacing_source: set[str], track: bool
) -> dict:
    """The summary JSON: metrics, presence rates, latency, what was run, per-recording means."""
    lat = np.array([r["latency_ms"] for r in rows])
    summary = {
        **summarise(scores),
        "dice_all_blobs_mean": float(np.mean([r["dice_all_blobs"] for r in rows])),
        "area_ratio_median": area_ratio_median(rows),
        **outline_means(rows),
        **presence_rates(rows),
        "presence_rule": asdict(model.presence),
        "latency_ms_median": float(np.median(lat)),
        "latency_ms_p95": float(np.percentile(lat, 95)),
        "latency_ms_mean": float(lat.mean()),
        "threads": model.session.get_session_options().intra_op_num_threads,
        "providers": model.providers,
        "spacing_source": sorted(spacing_source),
        "tracking": "previous frame's blob within each recording" if track else "largest blob per frame",
        "model": str(model.path),
        "preset": model.metadata.get("preset"),
        "data": str(data),
    }
    per_rec = {}
    for g in sorted({r["recording"] for r in rows}):
        mine = [k for k, r in enumerate(rows) if r["recording"] == g]
        su = summarise([scores[k] for k in mine])
        per_rec[g] = {
            **{k: su[k] for k in ("n_images", "dice_mean", "dice_sd", "iou_mean", "hd95_mm_mean", "assd_mm_mean")},
            "area_ratio_median": area_ratio_median([rows[k] for k in mine]),
            **outline_means([rows[k] for k in mine]),
        }
    if len(per_rec) < len(rows):  # only meaningful when recordings group several frames
        summary["per_recording"] = per_rec
        summary["dice_mean_of_recordings"] = float(np.mean([v["dice_mean"] for v in per_rec.values()]))
    return summary


def area_ratio_median(rows: list[dict]) -> float:
    """Median, over the frames with a labelled vessel, of the predicted area over the expert's: whether a model
    draws the lumen larger (> 1) or smaller (< 1) than the labels, which Dice alone does not say. NaN without
    labelled vessels."""
    ratios = [r["pred_px"] / r["ref_px"] for r in rows if r["ref_px"] > 0]
    return float(np.median(ratios)) if ratios else float("nan")


def outline_means(rows: list[dict]) -> dict[str, float]:
    """Over the frames with a labelled vessel, the mean Dice with each mask moved onto the expert's centroid
    (``dice_centred_mean``), also scaled to its area (``dice_shape_mean``), and with the recording's masks scaled
    by one factor (``dice_rescaled_mean``, ``add_dice_at_recording_scale``): against ``dice_mean``, how much of the
    shortfall is where and how large the lumen is drawn, which differs between annotators, and how much its shape
    (``usseg.metrics.outline_dice``). NaN without labelled vessels."""
    mine = [r for r in rows if r["ref_px"] > 0]
    return {
        f"{k}_mean": float(np.mean([r[k] for r in mine])) if mine else float("nan")
        for k in ("dice_centred", "dice_shape", "dice_rescaled")
    }


def overlay_tiles(model: SegmentationModel, index: DatasetIndex, rows: list[dict], prev_of: dict, ratio: float) -> list:
    """Overlays of the four worst and four best frames, segmented again as they were scored."""
    order = sorted(range(len(rows)), key=lambda k: rows[k]["dice"])
    picks = order[:4] + [k for k in order[-4:] if k not in order[:4]]
    tiles = []
    for k in picks:
        image, ref = load_pair(index, rows[k]["name"])
        pred = model.segment(image, prev_of[rows[k]["name"]], ratio).mask
        tiles.append(overlay(image, ref, pred, f"{rows[k]['name']}  Dice {rows[k]['dice']:.3f}"))
    return tiles


def presence_rates(rows: list[dict]) -> dict:
    """False positives on vessel-free frames (a vessel reported where the reference has none), misses on
    vessel frames (nothing reported where there is one), and the Dice over vessel frames only."""
    free = [r for r in rows if not r["ref_vessel"]]
    vessel = [r for r in rows if r["ref_vessel"]]

    def share(part: list, of: list) -> float:
        return len(part) / len(of) if of else float("nan")

    return {
        "n_vessel_free": len(free),
        "false_positive_rate": share([r for r in free if r["pred_vessel"]], free),
        "n_vessel_frames": len(vessel),
        "miss_rate": share([r for r in vessel if not r["pred_vessel"]], vessel),
        "dice_mean_vessel_frames": float(np.mean([r["dice"] for r in vessel])) if vessel else float("nan"),
    }


def presence_line(summary: dict) -> str:
    """One line for the printed table: false-positive rate, miss rate, Dice on vessel frames."""
    fp, miss = summary["false_positive_rate"], summary["miss_rate"]
    return (
        f"vessel-free frames {summary['n_vessel_free']}: predicted a vessel in "
        f"{'-' if np.isnan(fp) else f'{fp:.1%}'}; vessel frames {summary['n_vessel_frames']}: missed "
        f"{'-' if np.isnan(miss) else f'{miss:.1%}'}, Dice {summary['dice_mean_vessel_frames']:.3f}"
    )


def table_i(summary: dict, label: str) -> str:
    """The layout of the paper's Table I, plus IoU and the distances."""
    unit = "px" if any(s.startswith("unknown") for s in summary.get("spacing_source", [])) else "mm"
    lines = [
        "Performance of Segmentation Algorithm",
        f"{'Dataset':<24} {'Dice Coefficient':>18} {'Time (ms)':>10} {'IoU':>7} {f'HD95 ({unit})':>10} {f'ASSD ({unit})':>10} {'n':>5}",
        f"{label:<24} {summary['dice_mean']:>10.2f}±{summary['dice_sd']:<7.2f} {summary['latency_ms_median']:>10.1f} "
        f"{summary['iou_mean']:>7.3f} {summary['hd95_mm_mean']:>10.2f} {summary['assd_mm_mean']:>10.2f} {summary['n_images']:>5}",
    ]
    for g, v in summary.get("per_recording", {}).items():
        lines.append(
            f"  {g[:22]:<22} {v['dice_mean']:>10.2f}±{v['dice_sd']:<7.2f} {'':>10} {v['iou_mean']:>7.3f} "
            f"{v['hd95_mm_mean']:>10.2f} {v['assd_mm_mean']:>10.2f} {v['n_images']:>5}"
        )
    if "n_vessel_free" in summary:
        lines.append(presence_line(summary))
    return "\n".join(lines)


def run(args: argparse.Namespace) -> int:
    spacing = None
    if args.spacing_mm:
        try:
            spacing = tuple(float(v) for v in args.spacing_mm.split(","))
            assert len(spacing) == 2 and min(spacing) > 0
        except (ValueError, AssertionError):
            raise UsageError(f"--spacing-mm {args.spacing_mm!r}: expected two positive numbers LAT,AX") from None
    presence = PresenceRule.parse(args.presence) if args.presence else None
    base = args.json.with_suffix("") if args.json else None
    csv_path = args.csv or (Path(f"{base}_per_image.csv") if base else None)
    sheet = args.sheet or (Path(f"{base}_overlays.png") if base else None)
    for out in (args.json, csv_path, sheet):  # before the work: a late failure would lose the results
        if out:
            check_file_writable(out)
    if args.save_masks:
        check_folder_writable(args.save_masks)
    model = SegmentationModel(args.model, threads=args.threads, device=args.device, presence=presence)
    groups = tuple(g for g in args.groups.split(",") if g)
    summary, rows, tiles = evaluate(
        model, args.data, spacing, groups, args.save_masks, not args.no_progress, track=args.track == "auto"
    )
    label = args.name or Path(args.data).name
    print(table_i(summary, label))
    print(
        f"latency per frame: median {summary['latency_ms_median']:.2f} ms, p95 {summary['latency_ms_p95']:.2f} ms "
        f"({summary['threads']} threads, {summary['providers'][0]}); spacing from {', '.join(summary['spacing_source'])}"
    )
    kept = "the table above holds the results"
    if args.json:  # first: the summary is what a failure later must not lose
        with writing(args.json, kept):
            atomic_write_json(args.json, finite_or_null({**summary, "table": table_i(summary, label).splitlines()}))
        print(f"summary JSON: {args.json}")
    if csv_path:
        buf = io.StringIO()
        w = csv.DictWriter(buf, fieldnames=list(rows[0].keys()))
        w.writeheader()
        w.writerows(rows)
        with writing(csv_path, kept):
            atomic_write_text(csv_path, buf.getvalue())
        print(f"per-image CSV: {csv_path}")
    if sheet:
        with writing(sheet, kept):
            write_sheet(sheet, tiles)
        print(f"overlay sheet: {sheet}")
    return 0
