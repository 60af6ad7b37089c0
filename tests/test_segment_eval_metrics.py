"""Dice / IoU / HD95 / ASSD in mm, and the empty-mask conventions."""

import math

import cv2
import numpy as np

from usseg.metrics import batch_dice, dice_iou, hd95_assd, outline_dice, score_frame, summarise


def disc(c, r, shape=(100, 100)):
    m = np.zeros(shape, np.uint8)
    cv2.circle(m, c, r, 1, -1)
    return m


def test_identical_and_disjoint():
    a = disc((50, 50), 20)
    s = score_frame(a, a, (0.2, 0.2))
    assert s.dice == 1 and s.iou == 1 and s.hd95_mm == 0 and s.assd_mm == 0
    d, j = dice_iou(disc((20, 20), 5), disc((80, 80), 5))
    assert d == 0 and j == 0


def test_shift_distance_in_mm_uses_spacing():
    a, b = disc((50, 50), 20), disc((56, 50), 20)  # shifted 6 columns
    hd_px, _ = hd95_assd(a, b, (1.0, 1.0))
    hd_iso, assd_iso = hd95_assd(a, b, (0.5, 0.5))
    assert 5 <= hd_px <= 6.5
    assert math.isclose(hd_iso, hd_px * 0.5, rel_tol=1e-6) and 0 < assd_iso < hd_iso
    hd_mm, _ = hd95_assd(a, b, (0.5, 0.1))  # lateral shift, 0.5 mm per column
    assert hd_mm <= hd_iso + 1e-9
    # an axial shift with the same spacing is much smaller in mm
    hd_ax, _ = hd95_assd(a, disc((50, 56), 20), (0.5, 0.1))
    assert hd_ax < 0.25 * hd_mm


def test_empty_conventions():
    e = np.zeros((30, 30), np.uint8)
    s = score_frame(e, e)
    assert (s.dice, s.iou, s.hd95_mm, s.assd_mm, s.empty_both) == (1.0, 1.0, 0.0, 0.0, True)
    s = score_frame(disc((15, 15), 5, (30, 30)), e)
    assert s.dice == 0 and math.isnan(s.hd95_mm) and not s.empty_both
    summ = summarise([score_frame(disc((15, 15), 5, (30, 30)), disc((15, 15), 5, (30, 30))), s])
    assert summ["n_distance_undefined"] == 1 and summ["hd95_mm_mean"] == 0.0 and summ["dice_mean"] == 0.5


def test_batch_dice_matches_frame_dice():
    a = np.stack([disc((50, 50), 20), np.zeros((100, 100), np.uint8)])
    b = np.stack([disc((55, 50), 20), np.zeros((100, 100), np.uint8)])
    bd = batch_dice(a, b)
    assert math.isclose(bd[0], dice_iou(a[0], b[0])[0]) and bd[1] == 1.0


def test_outline_dice_separates_where_and_how_large_a_mask_is_from_its_shape():
    ref = disc((100, 100), 30, (200, 200))
    moved_larger = disc((110, 92), 36, (200, 200))  # the right shape, off by (10, -8) px and 1.44x the area
    centred, shape = outline_dice(moved_larger, ref)
    assert dice_iou(moved_larger, ref)[0] < 0.8
    assert abs(centred - 2 * 30**2 / (30**2 + 36**2)) < 0.01  # only the size is wrong once it is centred
    assert shape > 0.98
    flat = np.zeros((200, 200), np.uint8)  # the same area as ref but squashed: only its shape is wrong
    cv2.ellipse(flat, (100, 100), (42, 21), 0, 0, 360, 1, -1)
    centred, shape = outline_dice(flat, ref)
    assert abs(shape - dice_iou(flat, ref)[0]) < 0.01 and shape < 0.9
    assert outline_dice(np.zeros_like(ref), ref) == (0.0, 0.0)
    assert outline_dice(np.zeros_like(ref), np.zeros_like(ref)) == (1.0, 1.0)
