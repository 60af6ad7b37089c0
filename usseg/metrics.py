"""Segmentation metrics: Dice, IoU, HD95 and ASSD in millimetres.

Conventions (also in the README):

* Both prediction and reference empty (a frame without vessel, correctly left
  empty): Dice = IoU = 1, HD95 = ASSD = 0 mm. In the closed loop "no vessel
  here" is a correct answer, so it counts as a success; ``empty_both`` flags
  these frames so reports can exclude them.
* Exactly one of them empty: Dice = IoU = 0, HD95 = ASSD = NaN (a distance to
  nothing is undefined); means over frames skip NaN (``nanmean``) and the
  number of such frames is reported separately.
* Distances are between boundary pixels (the mask minus its 4-connected
  erosion), using the pixel spacing (lateral mm per column, axial mm per row).
  HD95 is the larger of the two directed 95th percentiles (as MONAI's
  ``HausdorffDistanceMetric(percentile=95)``); ASSD is the mean of all
  boundary-to-boundary distances in both directions.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import cv2
import numpy as np
from scipy import ndimage


@dataclass(frozen=True)
class FrameScores:
    dice: float
    iou: float
    hd95_mm: float
    assd_mm: float
    empty_both: bool
    pred_px: int
    ref_px: int

    def to_dict(self) -> dict:
        return asdict(self)


def dice_iou(pred: np.ndarray, ref: np.ndarray) -> tuple[float, float]:
    """Dice and IoU of two binary masks; both empty -> (1, 1)."""
    p, r = np.asarray(pred) > 0, np.asarray(ref) > 0
    inter = np.logical_and(p, r).sum()
    sp, sr = p.sum(), r.sum()
    if sp + sr == 0:
        return 1.0, 1.0
    return float(2 * inter / (sp + sr)), float(inter / (sp + sr - inter))


def boundary(mask: np.ndarray) -> np.ndarray:
    m = np.asarray(mask) > 0
    return m & ~ndimage.binary_erosion(m, structure=ndimage.generate_binary_structure(2, 1), border_value=0)


def surface_distances(
    pred: np.ndarray, ref: np.ndarray, spacing_mm: tuple[float, float]
) -> tuple[np.ndarray, np.ndarray]:
    """Directed boundary distances (pred -> ref, ref -> pred) in mm; spacing = (lateral/column, axial/row)."""
    bp, br = boundary(pred), boundary(ref)
    sampling = (float(spacing_mm[1]), float(spacing_mm[0]))  # (row, column)
    dt_r = ndimage.distance_transform_edt(~br, sampling=sampling)
    dt_p = ndimage.distance_transform_edt(~bp, sampling=sampling)
    return dt_r[bp], dt_p[br]


def hd95_assd(pred: np.ndarray, ref: np.ndarray, spacing_mm: tuple[float, float]) -> tuple[float, float]:
    p, r = np.asarray(pred) > 0, np.asarray(ref) > 0
    if not p.any() and not r.any():
        return 0.0, 0.0
    if not p.any() or not r.any():
        return float("nan"), float("nan")
    d_pr, d_rp = surface_distances(p, r, spacing_mm)
    hd95 = max(float(np.percentile(d_pr, 95)), float(np.percentile(d_rp, 95)))
    assd = float(np.concatenate([d_pr, d_rp]).mean())
    return hd95, assd


def score_frame(pred: np.ndarray, ref: np.ndarray, spacing_mm: tuple[float, float] = (1.0, 1.0)) -> FrameScores:
    """All metrics for one frame (see the module docstring for the empty-mask conventions)."""
    if np.asarray(pred).shape != np.asarray(ref).shape:
        raise ValueError(f"prediction shape {np.asarray(pred).shape} differs from reference {np.asarray(ref).shape}")
    d, j = dice_iou(pred, ref)
    hd, asd = hd95_assd(pred, ref, spacing_mm)
    p_px, r_px = int((np.asarray(pred) > 0).sum()), int((np.asarray(ref) > 0).sum())
    return FrameScores(d, j, hd, asd, p_px == 0 and r_px == 0, p_px, r_px)


def placed(mask: np.ndarray, scale: float = 1.0, centre_uv: tuple[float, float] | None = None) -> np.ndarray:
    """``mask`` scaled by ``scale`` (linear) about its centroid, and that centroid moved to ``centre_uv`` if given."""
    m = np.asarray(mask) > 0
    v, u = (float(x) for x in np.argwhere(m).mean(0))
    cu, cv = (u, v) if centre_uv is None else centre_uv
    warp = np.array([[scale, 0.0, cu - scale * u], [0.0, scale, cv - scale * v]], np.float32)
    return cv2.warpAffine(m.astype(np.float32), warp, m.shape[::-1], flags=cv2.INTER_LINEAR) > 0.5


def outline_dice(pred: np.ndarray, ref: np.ndarray) -> tuple[float, float]:
    """(Dice with ``pred`` moved so that its centroid is ``ref``'s, the same and also scaled about that centroid to
    ``ref``'s area): what a mask would score if only its outline's shape were wrong, so a shortfall can be split into
    where the mask lies, how large it is drawn (annotators differ in both) and its shape. Both empty: (1, 1); one
    empty: (0, 0)."""
    p, r = np.asarray(pred) > 0, np.asarray(ref) > 0
    if not p.any() or not r.any():
        return (1.0, 1.0) if not p.any() and not r.any() else (0.0, 0.0)
    rv, ru = (float(x) for x in np.argwhere(r).mean(0))
    scale = float(np.sqrt(r.sum() / p.sum()))
    return dice_iou(placed(p, 1.0, (ru, rv)), r)[0], dice_iou(placed(p, scale, (ru, rv)), r)[0]


def summarise(scores: list[FrameScores]) -> dict:
    """Mean ± SD over frames (NaN distances skipped and counted)."""
    if not scores:
        return {"n_images": 0}
    arr = {k: np.array([getattr(s, k) for s in scores], dtype=float) for k in ("dice", "iou", "hd95_mm", "assd_mm")}

    def nanstat(a, f):
        return float(f(a[~np.isnan(a)])) if np.any(~np.isnan(a)) else float("nan")

    return {
        "n_images": len(scores),
        "dice_mean": float(arr["dice"].mean()),
        "dice_sd": float(arr["dice"].std()),
        "iou_mean": float(arr["iou"].mean()),
        "iou_sd": float(arr["iou"].std()),
        "hd95_mm_mean": nanstat(arr["hd95_mm"], np.mean),
        "hd95_mm_sd": nanstat(arr["hd95_mm"], np.std),
        "assd_mm_mean": nanstat(arr["assd_mm"], np.mean),
        "assd_mm_sd": nanstat(arr["assd_mm"], np.std),
        "n_distance_undefined": int(np.isnan(arr["hd95_mm"]).sum()),
        "n_empty_both": int(sum(s.empty_both for s in scores)),
    }


def batch_dice(pred: np.ndarray, ref: np.ndarray) -> np.ndarray:
    """Per-frame Dice for (B, H, W) binary stacks (both empty -> 1), for fast validation."""
    p, r = np.asarray(pred) > 0, np.asarray(ref) > 0
    inter = np.logical_and(p, r).reshape(len(p), -1).sum(1)
    tot = p.reshape(len(p), -1).sum(1) + r.reshape(len(r), -1).sum(1)
    with np.errstate(invalid="ignore", divide="ignore"):
        d = np.where(tot == 0, 1.0, 2 * inter / np.maximum(tot, 1))
    return d.astype(float)
