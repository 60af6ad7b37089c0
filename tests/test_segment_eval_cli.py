"""usseg-eval segment: JSON keys, per-image CSV, per-recording means, saved masks, overlay sheet, errors."""

import csv
import json

import cv2
import numpy as np
from segfix import make_dark_is_vessel_onnx, make_dataset

from eval.cli import _main as eval_main
from usseg.cli_util import run_cli
from usseg.dataset import read_mask


def test_segment_report(tmp_path, capsys):
    data = make_dataset(tmp_path / "d", n=12, size_hw=(80, 96), n_sweeps=3, empty_every=4)
    model = make_dark_is_vessel_onnx(tmp_path / "m.onnx", (64, 64))
    out = tmp_path / "res" / "seg.json"
    rc = run_cli(eval_main, ["segment", "--model", str(model), "--data", str(data), "--json", str(out),
                             "--threads", "1", "--save-masks", str(tmp_path / "pred"), "--no-progress"])
    assert rc == 0
    text = capsys.readouterr().out
    assert "Dice Coefficient" in text and "Time (ms)" in text
    res = json.loads(out.read_text())
    for k in ("dice_mean", "dice_sd", "iou_mean", "hd95_mm_mean", "latency_ms_median", "latency_ms_p95", "n_images"):
        assert k in res, k
    assert res["n_images"] == 12 and res["n_empty_both"] >= 1
    assert res["dice_mean"] > 0.8  # dark lumen in bright speckle: the hand-made model finds it
    assert set(res["per_recording"]) == {"s0", "s1", "s2"}
    assert res["spacing_source"] == ["dataset"]
    with open(tmp_path / "res" / "seg_per_image.csv") as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == 12 and {"dice", "hd95_mm", "latency_ms", "recording"} <= set(rows[0])
    assert (tmp_path / "res" / "seg_overlays.png").stat().st_size > 5000
    pred = read_mask(tmp_path / "pred" / "f0000.png")
    assert pred.shape == (80, 96)


def test_segment_errors(tmp_path, capsys):
    data = make_dataset(tmp_path / "d", n=3, size_hw=(32, 32))
    bad = tmp_path / "bad.onnx"
    bad.write_bytes(b"\x08\x07garbage")
    assert run_cli(eval_main, ["segment", "--model", str(bad), "--data", str(data)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "bad.onnx" in err[0]
    model = make_dark_is_vessel_onnx(tmp_path / "m.onnx", (32, 32))
    assert run_cli(eval_main, ["segment", "--model", str(model), "--data", str(tmp_path / "nope")]) == 2
    cv2.imwrite(str(data / "masks" / "f0001.png"), np.zeros((10, 10), np.uint8))
    assert run_cli(eval_main, ["segment", "--model", str(model), "--data", str(data), "--no-progress"]) == 2
    assert "f0001.png" in capsys.readouterr().err
