"""usseg-eval segment: JSON keys, per-image CSV, per-recording means, saved masks, overlay sheet, errors."""

import csv
import json

import cv2
import numpy as np

from usseg.dataset import read_mask

from segfix import make_dark_is_vessel_onnx, make_dataset


def test_segment_report(eval_cli, tmp_path, capsys):
    data = make_dataset(tmp_path / "d", n=12, size_hw=(80, 96), n_sweeps=3, empty_every=4)
    model = make_dark_is_vessel_onnx(tmp_path / "m.onnx", (64, 64))
    out = tmp_path / "res" / "seg.json"
    rc = eval_cli(
        [
            "segment",
            "--model",
            str(model),
            "--data",
            str(data),
            "--json",
            str(out),
            "--threads",
            "1",
            "--save-masks",
            str(tmp_path / "pred"),
            "--no-progress",
        ]
    )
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


def test_segment_errors(eval_cli, tmp_path, capsys):
    data = make_dataset(tmp_path / "d", n=3, size_hw=(32, 32))
    bad = tmp_path / "bad.onnx"
    bad.write_bytes(b"\x08\x07garbage")
    assert eval_cli(["segment", "--model", str(bad), "--data", str(data)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "bad.onnx" in err[0]
    model = make_dark_is_vessel_onnx(tmp_path / "m.onnx", (32, 32))
    assert eval_cli(["segment", "--model", str(model), "--data", str(tmp_path / "nope")]) == 2
    cv2.imwrite(str(data / "masks" / "f0001.png"), np.zeros((10, 10), np.uint8))
    assert eval_cli(["segment", "--model", str(model), "--data", str(data), "--no-progress"]) == 2
    assert "f0001.png" in capsys.readouterr().err


def test_segment_tracks_the_vessel_within_a_recording(eval_cli, tmp_path):
    """Two dark blobs per frame: the target (in the mask) on the left, a vein on the right
    that is larger in the later frames. Alone, every frame keeps its largest blob (the
    vein: Dice 0); tracked in acquisition order (names sort naturally: slice_9 before
    slice_10), the blob nearest the previous frame's vessel stays the target."""
    import csv as _csv

    from usseg.dataset import write_frame

    rng = np.random.default_rng(0)
    root = tmp_path / "rec"
    rows = []
    for k, i in enumerate((8, 9, 10, 11, 12)):
        h, w = 64, 96
        amp = rng.rayleigh(1.0, (h, w)).astype(np.float32)
        img = np.clip(70 + 45 * amp, 0, 255).astype(np.uint8)
        mask = np.zeros((h, w), np.uint8)
        cv2.circle(mask, (24 + k, 32), 9, 1, -1)
        vein = np.zeros_like(mask)
        cv2.circle(vein, (72, 32), 6 if k == 0 else 12, 1, -1)
        img[(mask > 0) | (vein > 0)] = 12
        name = f"rec_slice_{i}"
        write_frame(root, name, img, mask)
        rows.append({"file": f"{name}.png", "sequence": "rec"})
    with open(root / "manifest.csv", "w", newline="") as f:
        wr = _csv.DictWriter(f, fieldnames=["file", "sequence"])
        wr.writeheader()
        wr.writerows(rows)
    model = make_dark_is_vessel_onnx(tmp_path / "m.onnx", (64, 96))
    res = {}
    for track in ("auto", "none"):
        out = tmp_path / f"{track}.json"
        assert (
            eval_cli(
                [
                    "segment",
                    "--model",
                    str(model),
                    "--data",
                    str(root),
                    "--json",
                    str(out),
                    "--threads",
                    "1",
                    "--track",
                    track,
                    "--spacing-mm",
                    "0.15,0.15",
                    "--no-progress",
                ]
            )
            == 0
        )
        res[track] = json.loads(out.read_text())
    assert res["auto"]["dice_mean"] > 0.9
    assert res["none"]["dice_mean"] < 0.3  # 4 of 5 frames take the vein


def test_segment_reports_how_much_larger_than_the_labels_the_model_draws(eval_cli, tmp_path):
    """Every frame holds one dark disc of radius 12 px, which the hand-made model marks exactly. In recording
    'tight' the expert drew a radius-8 disc inside it, in 'exact' the whole disc: the model draws (12/8)^2 = 2.25
    times the labelled area in the first and the labelled area in the second, per recording and as a median. In
    'shifted' the expert drew the whole disc 5 px to the right: the shortfall is where the mask lies, and the
    outline's shape is right in all three; scaled by one factor per recording, 'tight' scores as if labelled to size.
    """
    import csv as _csv

    from usseg.dataset import write_frame

    rng = np.random.default_rng(1)
    root, rows = tmp_path / "rec", []
    for rec, label_r, shift in (("tight", 8, 0), ("exact", 12, 0), ("shifted", 12, 5)):
        for i in range(3):
            h, w = 64, 96
            img = np.clip(70 + 45 * rng.rayleigh(1.0, (h, w)), 0, 255).astype(np.uint8)
            centre = (30 + 10 * i, 32)
            dark = np.zeros((h, w), np.uint8)
            cv2.circle(dark, centre, 12, 1, -1)
            img[dark > 0] = 12
            mask = np.zeros((h, w), np.uint8)
            cv2.circle(mask, (centre[0] + shift, centre[1]), label_r, 1, -1)
            write_frame(root, f"{rec}_slice_{i}", img, mask)
            rows.append({"file": f"{rec}_slice_{i}.png", "sequence": rec})
    with open(root / "manifest.csv", "w", newline="") as f:
        wr = _csv.DictWriter(f, fieldnames=["file", "sequence"])
        wr.writeheader()
        wr.writerows(rows)
    model = make_dark_is_vessel_onnx(tmp_path / "m.onnx", (64, 96))
    out = tmp_path / "seg.json"
    assert eval_cli(["segment", "--model", str(model), "--data", str(root), "--json", str(out), "--no-progress"]) == 0
    res = json.loads(out.read_text())
    assert abs(res["per_recording"]["tight"]["area_ratio_median"] - 2.25) < 0.1
    assert abs(res["per_recording"]["exact"]["area_ratio_median"] - 1.0) < 0.03
    assert abs(res["area_ratio_median"] - 1.0) < 0.03  # a median: six of the nine frames are drawn to size
    tight, exact, shifted = (res["per_recording"][k] for k in ("tight", "exact", "shifted"))
    assert abs(tight["dice_centred_mean"] - tight["dice_mean"]) < 0.03 and tight["dice_mean"] < 0.7
    assert shifted["dice_mean"] < 0.8 and shifted["dice_centred_mean"] > 0.95
    assert min(v["dice_shape_mean"] for v in (tight, exact, shifted)) > 0.95
    # one factor per recording mends a recording whose labels are drawn smaller, not one whose labels are moved
    assert tight["dice_rescaled_mean"] > 0.95 and abs(shifted["dice_rescaled_mean"] - shifted["dice_mean"]) < 0.02
    with open(tmp_path / "seg_per_image.csv", newline="") as f:
        assert {"dice_centred", "dice_shape", "dice_rescaled"} <= set(next(_csv.DictReader(f)))
