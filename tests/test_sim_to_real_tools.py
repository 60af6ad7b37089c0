"""The sim-to-real benchmarks (label efficiency, vessel-free crops, presence calibration) and the carotid
recipe: bad input is one line that says what to change, before any work; the calibration picks its rule on
the training recordings only."""

import json
import os
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

from usseg.data_tools.cli import run as data_cli
from usseg.dataset import write_frame, write_manifest

from segfix import make_dark_is_vessel_onnx, make_dataset

ROOT = Path(__file__).resolve().parents[1]


def run_script(*argv) -> tuple[int, list[str]]:
    """(exit code, stderr lines) of a benchmark script or the recipe."""
    cmd = ["bash", str(ROOT / argv[0])] if argv[0].endswith(".sh") else [sys.executable, str(ROOT / argv[0])]
    p = subprocess.run([*cmd, *map(str, argv[1:])], capture_output=True, text=True, cwd=ROOT, timeout=120)
    return p.returncode, p.stderr.strip().splitlines()


@pytest.fixture(scope="module")
def folders(tmp_path_factory) -> dict[str, Path]:
    """Four recordings of five frames, one recording of six frames, a checkpoint-like file."""
    root = tmp_path_factory.mktemp("sim2real")
    pre = root / "pre.pt"
    pre.write_bytes(b"not read: the plan is refused first")
    return {
        "four": make_dataset(root / "four", n=20, n_sweeps=4),
        "one": make_dataset(root / "one", n=6, n_sweeps=1),
        "pre": pre,
        "out": root / "out",
    }


@pytest.mark.parametrize(
    ("data", "args", "says"),
    [
        ("four", ["--recordings", "4", "--frames", ""], "ask for at most 3"),  # more recordings than exist
        ("four", ["--recordings", "1", "--frames", "50"], "ask for at most 5"),  # more frames than a recording
        ("one", ["--recordings", "1", "--frames", ""], "at least two"),  # one recording, a split by recording
        ("four", ["--recordings", "2", "--frames", "", "--", "--batch-size", "x"], "--batch-size 'x'"),
        ("four", ["--recordings", "1", "--frames", "", "--negatives-steps", "50"], "need --train-negatives"),
        ("four", ["--recordings", "1", "--frames", "", "--cotrain-ratio", "2"], "goes with --cotrain"),
        ("four", ["--recordings", "1", "--frames", "", "--cotrain", "/no/such/sim"], "no images/ folder"),
    ],
)
def test_label_efficiency_refuses_in_one_line(folders, data, args, says):
    out = folders["out"] / f"le_{data}_{len(args)}"
    rc, err = run_script(
        "benchmarks/label_efficiency.py", "--pretrain", folders["pre"], "--data", folders[data], "--out", out, *args
    )
    assert rc == 2 and len(err) == 1 and err[0].startswith("error: ") and says in err[0], err
    assert not out.exists()


def test_label_efficiency_runs_with_fewer_frames_than_a_batch_train_on_all_of_them():
    sys.path.insert(0, str(ROOT / "benchmarks"))
    import label_efficiency as le

    five = {"x": ["a"] * 5}
    assert le.run_batch(five, {}, 10) == 5 and le.run_batch(five, {}, 4) == 4
    assert le.run_batch(five, {"x": 3, "y": 50}, 10) == 8  # the held-out recording's negatives do not train
    assert le.batch_size_of(["--lr", "1e-4", "--batch-size=4"]) == 4 and le.batch_size_of([]) == 10


def test_label_efficiency_cotrain_links_training_frames_but_not_the_monitors(tmp_path):
    sys.path.insert(0, str(ROOT / "benchmarks"))
    import label_efficiency as le

    from usseg.dataset import open_dataset
    from usseg.errors import UsageError

    sim = make_dataset(tmp_path / "sim", n=12, n_sweeps=3)
    manifest = json.loads((sim / "dataset.json").read_text())
    for row in manifest["frames"]:
        row["split"] = "val" if row["name"] in ("f0000", "f0001") else "train"
    (sim / "dataset.json").write_text(json.dumps(manifest))
    sub = le.cotrain_subset(sim, tmp_path / "co", 5, exclude=frozenset({"f0002"}))
    index = open_dataset(sub)
    assert len(index.names) == 5 and not {"f0000", "f0001", "f0002"} & set(index.names)
    assert all(index.rows[x]["split"] == "train" for x in index.names)
    assert all((sub / "images" / f"{x}.png").resolve() == (sim / "images" / f"{x}.png").resolve() for x in index.names)
    with pytest.raises(UsageError, match="9 training frames, 10 wanted"):
        le.cotrain_subset(sim, tmp_path / "co2", 10, exclude=frozenset({"f0002"}))


def test_label_efficiency_table_counts_the_runs_of_one_init_alone():
    """--inits pretrained: the table's runs column counts its runs (it read 0 from the missing scratch row)."""
    sys.path.insert(0, str(ROOT / "benchmarks"))
    import label_efficiency as le

    results = [{"init": "pretrained", "experiment": "recordings", "count": 1, "id": f"rec1_{k}",
                "dice": {"a": 0.9, "b": v}} for k, v in enumerate((0.8, 0.7))]  # fmt: skip
    table = le.table_md(le.aggregate(results))
    assert "| 1 recording | 2 | 0.825 ± 0.035 (0.700) | - |" in table, table


def test_label_efficiency_finds_each_recordings_outline_scale(tmp_path):
    """Three recordings whose experts drew the lumen at 1.2x, 1.0x and 0.8x (by area) of some common outline: a net
    fine-tuned on recording L and scored on H draws s_L / s_H of H's labelled area. From the held-out per-image CSVs
    of the one-recording runs the report recovers the scales (up to their geometric mean), fits them exactly, and
    names the pair with the largest mismatch ('A' and 'C': ratio 1.5 or 1 / 1.5, Dice at most 0.8)."""
    sys.path.insert(0, str(ROOT / "benchmarks"))
    import label_efficiency as le

    scale = {"rec0001A": 1.2, "rec0002B": 1.0, "rec0003C": 0.8}
    results = []
    for lab in scale:
        run = tmp_path / "runs" / f"pretrained_rec1_{lab}"
        run.mkdir(parents=True)
        lines = ["name,recording,dice,pred_px,ref_px"]
        for held in scale:
            if held != lab:
                lines += [f"{held}_{k},{held},0.9,{1000 * scale[lab] / scale[held] * (1 + d):.0f},1000"
                          for k, d in enumerate((-0.01, 0.0, 0.01))]  # fmt: skip
        lines.append(f"{held}_empty,{held},1.0,0,0")  # a frame without a labelled vessel does not count
        (run / "heldout_per_image.csv").write_text("\n".join(lines) + "\n")
        results.append({"init": "pretrained", "experiment": "recordings", "count": 1, "id": f"rec1_{lab}",
                        "train": [lab], "dice": {}})  # fmt: skip
    report, md = le.label_scale_report(results, tmp_path, "heldout")
    got = report["pretrained"]
    geo = np.prod(list(scale.values())) ** (1 / 3)
    for rec, s in scale.items():
        assert got["scale"][le.short(rec)] == pytest.approx(s / geo, rel=1e-3)
    assert got["r2"] == pytest.approx(1.0, abs=1e-6)
    assert set(got["worst_pair"]) == {"0001", "0003"}  # 1.5x one way, 1/1.5 the other: the same bound
    assert got["worst_pair_dice_bound"] == pytest.approx(0.8, abs=1e-3)
    assert got["dice_bound"]["0001>0002"] == pytest.approx(2 / 2.2, abs=1e-3)
    assert "| 0001 | - | 1.20 | 1.50 |" in md, md


def test_label_efficiency_splits_the_shortfall_into_placement_size_and_shape(tmp_path):
    """Per row of the table, the mean over choices of the held-out recordings' mean Dice as drawn, centred, also
    scaled, and at one size per recording (usseg-eval's per-image columns), and of the area bound, with the worst
    recording as drawn and rescaled; each recording counts once however many frames it has, frames without a
    labelled vessel not at all, and a run scored before the columns existed is left out."""
    sys.path.insert(0, str(ROOT / "benchmarks"))
    import label_efficiency as le

    head = "name,recording,dice,pred_px,ref_px,dice_centred,dice_shape,dice_rescaled"
    csvs = {
        "rec1_a": [head, "x1,B,0.80,1250,1000,0.85,0.95,0.90", "x2,B,0.90,1000,1000,0.90,0.90,0.92",
                   "y1,C,0.70,800,1000,0.80,0.90,0.86", "y2,C,1.0,0,0,1.0,1.0,nan"],
        "rec1_b": [head, "z1,A,0.90,1000,1000,0.92,0.96,0.93"],
        "rec1_old": ["name,recording,dice,pred_px,ref_px,dice_centred,dice_shape", "w1,A,0.1,1000,1000,0.2,0.3"],
    }  # fmt: skip
    results = []
    for rid, lines in csvs.items():
        run = tmp_path / "runs" / f"pretrained_{rid}"
        run.mkdir(parents=True)
        (run / "heldout_per_image.csv").write_text("\n".join(lines) + "\n")
        results.append({"init": "pretrained", "experiment": "recordings", "count": 1, "id": rid, "dice": {}})
    report, md = le.outline_report(results, tmp_path, "heldout")
    (row,) = report
    assert row["runs"] == 2
    assert row["dice"] == pytest.approx(((0.85 + 0.70) / 2 + 0.90) / 2)
    assert row["dice_centred"] == pytest.approx(((0.875 + 0.80) / 2 + 0.92) / 2)
    assert row["dice_shape"] == pytest.approx(((0.925 + 0.90) / 2 + 0.96) / 2)
    bound_a = ((2 / 2.25 + 1.0) / 2 + 1.6 / 1.8) / 2  # run a: B's two frames (1.25x, 1x), C's one (0.8x)
    assert row["area_bound"] == pytest.approx((bound_a + 1.0) / 2)
    assert row["dice_rescaled"] == pytest.approx(((0.91 + 0.86) / 2 + 0.93) / 2)
    assert (row["dice_worst"], row["dice_rescaled_worst"]) == (pytest.approx(0.70), pytest.approx(0.86))
    assert f"| 1 recording | pretrained | 2 | {row['dice']:.3f} (0.700) |" in md, md


def test_recipe_refuses_fewer_frames_than_a_batch_before_simulating(tmp_path):
    if not (ROOT / ".venv" / "bin" / "usseg-train").exists():
        pytest.skip("the recipe needs .venv (bash scripts/setup.sh)")
    few = make_dataset(tmp_path / "few", n=8, n_sweeps=1)
    rc, err = run_script("scripts/train_carotid.sh", few, tmp_path / "out")
    assert rc == 2 and err == [f"error: {few}: 8 frames leave 7 to fine-tune on, fewer than one batch (10); "
                               "label more frames or set FT_BATCH=7"]  # fmt: skip
    assert not (tmp_path / "out").exists()


def test_recipe_refuses_a_bad_negatives_budget_before_simulating(tmp_path):
    if not (ROOT / ".venv" / "bin" / "usseg-train").exists():
        pytest.skip("the recipe needs .venv (bash scripts/setup.sh)")
    data = make_dataset(tmp_path / "d", n=8, n_sweeps=1)
    p = subprocess.run(["bash", str(ROOT / "scripts/train_carotid.sh"), str(data), str(tmp_path / "out")],
                       capture_output=True, text=True, cwd=ROOT, timeout=60, env={**os.environ, "NEG_STEPS": "-5"})  # fmt: skip
    assert p.returncode == 2 and p.stderr.strip().splitlines() == [
        "error: NEG_STEPS=-5: expected a whole number (0: no vessel-free stage)"
    ]
    assert not (tmp_path / "out").exists()


def test_vessel_free_refuses_unknown_recordings_and_an_existing_folder(folders, tmp_path, capsys):
    assert (
        data_cli(["vessel-free", "--data", str(folders["four"]), "--out", str(tmp_path / "vf"), "--recordings", "s9"])
        == 2
    )
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--recordings s9: not recordings of" in err[0]
    assert not (tmp_path / "vf").exists() and not list(tmp_path.iterdir())
    (tmp_path / "taken").mkdir()
    assert data_cli(["vessel-free", "--data", str(folders["four"]), "--out", str(tmp_path / "taken")]) == 2
    assert "already exists" in capsys.readouterr().err


def test_vessel_free_crops_keep_clear_of_the_vessel_and_keep_their_pixels(tmp_path):
    rng = np.random.default_rng(3)
    src = tmp_path / "src"
    rows = []
    for k in range(4):
        img = rng.integers(40, 200, (120, 160)).astype(np.uint8)
        mask = np.zeros((120, 160), np.uint8)
        cv2.circle(mask, (40 + 25 * k, 60), 10, 1, -1)
        img[mask > 0] = 5
        write_frame(src, f"f{k}", img, mask)
        rows.append({"name": f"f{k}", "recording": "r0" if k < 2 else "r1"})
    write_manifest(src, {}, rows)
    assert data_cli(["vessel-free", "--data", str(src), "--out", str(tmp_path / "vf"), "--recordings", "r1"]) == 0
    info = json.loads((tmp_path / "vf" / "dataset.json").read_text())
    crops = info["frames"]
    assert crops and {c["recording"] for c in crops} == {"r1"}
    for c in crops:
        x, y, w, h = c["box_xywh"]
        source = cv2.imread(str(src / "images" / f"{c['source']}.png"), cv2.IMREAD_GRAYSCALE)
        lumen = cv2.imread(str(src / "masks" / f"{c['source']}.png"), cv2.IMREAD_GRAYSCALE)
        crop = cv2.imread(str(tmp_path / "vf" / "images" / f"{c['name']}.png"), cv2.IMREAD_GRAYSCALE)
        empty = cv2.imread(str(tmp_path / "vf" / "masks" / f"{c['name']}.png"), cv2.IMREAD_GRAYSCALE)
        assert np.array_equal(crop, source[y : y + h, x : x + w]) and not empty.any()
        ys, xs = np.nonzero(lumen)
        d = xs.max() - xs.min() + 1  # one diameter sideways, half of one up and down
        assert (
            x + w <= xs.min() - d or x >= xs.max() + d + 1 or y + h <= ys.min() - d // 2 or y >= ys.max() + d // 2 + 1
        )


def frame(disc_r: int, speck: bool) -> tuple[np.ndarray, np.ndarray]:
    """A grey frame with a dark lumen of radius ``disc_r`` (0: none) and, if asked, a tiny dark speck."""
    img = np.full((120, 160), 150, np.uint8)
    mask = np.zeros((120, 160), np.uint8)
    if disc_r:
        cv2.circle(img, (50, 60), disc_r, 5, -1)
        cv2.circle(mask, (50, 60), disc_r, 1, -1)
    if speck:
        cv2.circle(img, (130, 30), 3, 5, -1)  # 0.15 % of the frame, as sure as the lumen
    return img, mask


@pytest.fixture(scope="module")
def specks(tmp_path_factory) -> tuple[Path, Path, Path]:
    """(model, vessel frames of recordings A and B, vessel-free frames with a speck in A and B)."""
    root = tmp_path_factory.mktemp("presence")
    model = make_dark_is_vessel_onnx(root / "m.onnx", (64, 64))
    rows: dict[str, list] = {"data": [], "free": []}
    for rec in ("A", "B"):
        for k in range(3):
            write_frame(root / "data", f"{rec}{k}", *frame(20, False))
            rows["data"].append({"name": f"{rec}{k}", "recording": rec})
            write_frame(root / "free", f"{rec}{k}_free", *frame(0, True))
            rows["free"].append({"name": f"{rec}{k}_free", "recording": rec})
    for part in rows:
        write_manifest(root / part, {"note": "test"}, rows[part])
    return model, root / "data", root / "free"


def test_presence_calibration_chooses_on_training_recordings(specks, tmp_path):
    model, data, free = specks
    out = tmp_path / "cal.json"
    args = ["--model", model, "--data", data, "--free", free, "--holdout", "B", "--out", out, "--no-progress"]
    rc, err = run_script("benchmarks/presence_calibration.py", *args)
    assert rc == 0, err
    r = json.loads(out.read_text())
    # the least strict grid area above the speck's 0.15 % of the frame; the peak cannot tell them apart
    assert r["rule"] == {"min_area_fraction": 0.002, "min_peak_probability": 0.0}
    held = r["held_out_rates"]
    assert held["false_positive_rate_off"] == 1.0 and held["false_positive_rate"] == 0.0
    assert held["miss_rate"] == 0.0 and held["dice_drop"] == 0.0 and held["n_vessel_frames"] == 3


@pytest.mark.parametrize(("holdout", "says"), [("A,B", "every recording is held out"), ("C", "['C']")])
def test_presence_calibration_refuses_bad_holdout(specks, holdout, says):
    model, data, free = specks
    rc, err = run_script(
        "benchmarks/presence_calibration.py", "--model", model, "--data", data, "--free", free, "--holdout", holdout
    )
    assert rc == 2 and len(err) == 1 and says in err[0], err


@pytest.mark.parametrize(
    ("args", "says"),
    [
        (["--train-negatives"], "--train-negatives needs --vessel-free DIR"),
        (["--sim-free", "nowhere"], "nowhere: no images/ folder"),
        (["--negatives-extra", "x"], "--negatives-extra needs --train-negatives"),
    ],
)
def test_carotid_cv_refuses_negatives_without_a_folder(folders, args, says, tmp_path):
    rc, err = run_script("benchmarks/carotid_cv.py", "--name", "x", "--data", folders["four"], "--out", tmp_path, *args)
    assert rc == 2 and len(err) == 1 and says in err[0]
    assert not list(tmp_path.iterdir())


def test_carotid_cv_refuses_one_recording(folders, tmp_path):
    """A split by recording of a dataset with one recording: one line, nothing written."""
    rc, err = run_script("benchmarks/carotid_cv.py", "--name", "x", "--data", folders["one"], "--out", tmp_path)
    assert rc == 2 and len(err) == 1 and "names at least two" in err[0], err
    assert not list(tmp_path.iterdir())


def test_carotid_cv_refuses_a_folder_that_is_not_a_dataset(tmp_path):
    """images/ without masks/: the dataset reader's one line, exit 2, nothing written."""
    (tmp_path / "d" / "images").mkdir(parents=True)
    rc, err = run_script("benchmarks/carotid_cv.py", "--name", "x", "--data", tmp_path / "d", "--out", tmp_path / "o")
    assert rc == 2 and len(err) == 1 and "missing masks/ folder" in err[0], err
    assert not (tmp_path / "o").exists()


@pytest.mark.parametrize(
    ("data", "args", "says"),
    [
        ("four", ["--seeds", "0,0"], "each >= 0 and once"),
        ("four", ["--seeds", "a"], "expected whole numbers"),
        ("one", [], "at least two"),  # scored by recording: one recording is refused before simulating
        ("four", ["--frames", "4"], "at least --frames-per-sweep"),
        ("four", ["--frames-per-sweep", "0"], "--frames-per-sweep and --steps at least 1"),
        ("four", ["--weight-ema", "1"], "--weight-ema 1.0: must be within [0, 1)"),
        ("four", ["--checkpoint", "last.pt:optimiser"], "needs runs trained with --weight-ema"),
        ("four", ["--seeds", "0,1,2,3", "--ensemble", "3"], "must split into groups of 3"),
        ("four", ["--ensemble", "0"], "must split into groups of 0"),
    ],
)
def test_zero_shot_refuses_in_one_line_before_simulating(folders, data, args, says):
    out = folders["out"] / f"zs_{data}_{len(args)}"
    rc, err = run_script("benchmarks/zero_shot.py", "--data", folders[data], "--out", out, *args)
    assert rc == 2 and len(err) == 1 and err[0].startswith("error: ") and says in err[0], err
    assert not out.exists()


def test_zero_shot_simulates_what_the_recipe_pretrains_on():
    """The benchmark's NECK options are the recipe's (read by bash from scripts/train_carotid.sh)."""
    sys.path.insert(0, str(ROOT / "benchmarks"))
    import zero_shot as zs

    script = 'eval "$(sed -n "/^NECK=(/,/)$/p" scripts/train_carotid.sh)"; printf "%s\\n" "${NECK[@]}"'
    neck = subprocess.run(["bash", "-c", script], capture_output=True, text=True, cwd=ROOT, check=True).stdout
    assert neck.splitlines() == zs.NECK


def test_zero_shot_goal_needs_the_mean_and_the_worst_recording():
    sys.path.insert(0, str(ROOT / "benchmarks"))
    import zero_shot as zs

    good = zs.seed_row(0, {"a": 0.9, "b": 0.8}, None, 1.0)
    bad_worst = zs.seed_row(1, {"a": 0.99, "b": 0.74}, {"with_vessel": 3, "frames": 10, "rate": 0.3}, 1.0)
    assert good["meets_goal"] and not bad_worst["meets_goal"]
    assert bad_worst["mean_of_recordings"] == pytest.approx(0.865)
    ensemble = zs.seed_row([0, 1], {"a": 0.95, "b": 0.8}, None, 2.0)
    table = zs.table_md([good, bad_worst, ensemble])
    assert "| seed 1 | 0.990 / 0.740 | 0.865 | 0.740 | 3/10 |" in table and "met by 1 of 2 single seeds" in table
    assert "| ensemble 0+1 | 0.950 / 0.800 | 0.875 | 0.800 |  |" in table and "met by 1 of 1 ensembles" in table


def test_zero_shot_ensembles_are_consecutive_groups_of_seeds():
    sys.path.insert(0, str(ROOT / "benchmarks"))
    import zero_shot as zs

    assert zs.ensembles_of([4, 5, 6, 7, 8, 9], 3) == [[4, 5, 6], [7, 8, 9]]
    assert zs.ensembles_of([0, 1, 2], 1) == []


def test_zero_shot_scores_the_optimisers_weights_of_a_weight_ema_run(train_cli, tmp_path):
    """--checkpoint last.pt:optimiser: last.pt's train_model as a checkpoint of its own; refused for a run
    trained without --weight-ema (its model already is the optimiser's)."""
    import torch

    sys.path.insert(0, str(ROOT / "benchmarks"))
    import zero_shot as zs

    from usseg.errors import UsageError

    data = make_dataset(tmp_path / "d", n=24, size_hw=(32, 32), n_sweeps=4)
    tiny = ["--data", data, "--max-steps", 2, "--preset", "tiny", "--input-size", "32x32", "--no-progress"]
    assert train_cli([*tiny, "--out", tmp_path / "ema", "--weight-ema", "0.5"]) == 0
    assert train_cli([*tiny, "--out", tmp_path / "plain"]) == 0
    assert zs.checkpoint_file(tmp_path / "ema", zs.OPTIMISER) == "last_optimiser.pt"
    last = torch.load(tmp_path / "ema" / "last.pt", weights_only=True)
    opt = torch.load(tmp_path / "ema" / "last_optimiser.pt", weights_only=True)
    assert "train_model" not in opt and opt["step"] == last["step"] == 2
    assert all(torch.equal(opt["model"][k], last["train_model"][k]) for k in last["model"])
    assert not all(torch.equal(opt["model"][k], last["model"][k]) for k in last["model"])
    assert zs.checkpoint_file(tmp_path / "plain", "last.pt") == "last.pt"
    with pytest.raises(UsageError, match="trained without --weight-ema"):
        zs.checkpoint_file(tmp_path / "plain", zs.OPTIMISER)


def test_zero_shot_pretrains_the_preset_it_is_given(tmp_path, monkeypatch):
    """--preset: the pre-training builds that network (what label_efficiency then fine-tunes), not the default."""
    import torch

    sys.path.insert(0, str(ROOT / "benchmarks"))
    import zero_shot as zs

    monkeypatch.setattr(zs, "CURVE_EVERY", 2)
    data = make_dataset(tmp_path / "d", n=24, size_hw=(32, 32), n_sweeps=4)
    zs.pretrain(tmp_path / "pre_s0", data, 2, 0, 1, preset="tiny")
    ckpt = torch.load(tmp_path / "pre_s0" / "last.pt", weights_only=True)
    assert ckpt["step"] == 2 and ckpt["model_config"]["base_channels"] == 4, ckpt.get("model_config")


def test_zero_shot_curve_scores_every_snapshot_once(train_cli, tmp_path):
    """--curve: every snapshot a pre-training kept is scored on the real recordings once (a rerun reads the kept
    scores back), tabled per seed and step and plotted; a training that kept none is refused in one line."""
    import argparse

    sys.path.insert(0, str(ROOT / "benchmarks"))
    import zero_shot as zs

    from usseg.errors import UsageError

    data = make_dataset(tmp_path / "d", n=16, size_hw=(32, 32), n_sweeps=2)
    tiny = ["--data", data, "--preset", "tiny", "--input-size", "32x32", "--batch-size", 4, "--no-progress"]
    assert train_cli([*tiny, "--out", tmp_path / "pre_s0", "--max-steps", 4, "--val-every", 2, "--keep-every", 2]) == 0
    assert train_cli([*tiny, "--out", tmp_path / "plain", "--max-steps", 2]) == 0
    a = argparse.Namespace(data=data, mirror=False)
    curve = zs.curve_of(tmp_path / "pre_s0", a)
    assert list(curve) == [2, 4] and all(set(d) == {"s0", "s1"} for d in curve.values())
    kept = tmp_path / "pre_s0" / "curve" / "step000004" / "dice.json"
    kept.write_text(json.dumps({"s0": 0.25, "s1": 0.75}))  # a rerun reads the kept score, it does not rescore
    assert zs.curve_of(tmp_path / "pre_s0", a)[4] == {"s0": 0.25, "s1": 0.75}
    table = zs.curve_md({0: zs.curve_of(tmp_path / "pre_s0", a)})
    assert "| 0 | 4 | 0.250 / 0.750 | 0.500 | 0.250 |" in table
    zs.plot_curve({0: curve}, tmp_path / "curve.png")
    assert (tmp_path / "curve.png").stat().st_size > 0
    with pytest.raises(UsageError, match="kept no snapshots"):
        zs.curve_of(tmp_path / "plain", a)


def test_benchmark_mirror_scores_a_mirrored_export_and_keeps_the_plain_scores(train_cli, tmp_path):
    """label_efficiency / zero_shot --mirror: the same training, exported with --mirror, scored into its own file."""
    sys.path.insert(0, str(ROOT / "benchmarks"))
    import label_efficiency as le

    from usseg.inference import read_metadata

    data = make_dataset(tmp_path / "d", n=16, size_hw=(32, 32), n_sweeps=2)
    run = tmp_path / "run"
    tiny = ["--data", data, "--max-steps", 2, "--preset", "tiny", "--input-size", "32x32", "--batch-size", 4]
    assert train_cli([*tiny, "--out", run, "--no-progress"]) == 0
    plain = le.score(run, data, data, None)
    assert read_metadata(run / "model.onnx")["test_time_mirror"] is False
    mirrored = le.score(run, data, data, None, name="heldout_mirror", mirror=True)
    assert read_metadata(run / "model.onnx")["test_time_mirror"] is True
    kept = {r: v["dice_mean"] for r, v in json.loads((run / "heldout.json").read_text())["per_recording"].items()}
    assert kept == plain and set(mirrored) == set(plain)  # the plain scores are not overwritten
    free = make_dataset(tmp_path / "free", n=6, size_hw=(32, 32), n_sweeps=2, empty_every=1)
    rate = le.false_positive_rate(run, free, ["s0"], name="vessel_free_mirror")  # the mirrored model, its own file
    assert json.loads((run / "vessel_free_mirror.json").read_text())["n_vessel_free"] == 3 and 0 <= rate <= 1


def test_carotid_cv_mirror_rescores_the_same_folds_into_its_own_files(tmp_path):
    """carotid_cv --mirror: the folds already trained are exported with --mirror and scored into *_mirror files;
    the plain summary, the plain exports and the fold checkpoints stay as they were."""
    from usseg.inference import read_metadata

    data = make_dataset(tmp_path / "d", n=12, size_hw=(32, 32), n_sweeps=2)
    tiny = ["--", "--preset", "tiny", "--input-size", "32x32", "--batch-size", "4"]
    cv = [sys.executable, str(ROOT / "benchmarks/carotid_cv.py"), "--name", "t", "--data", str(data)]
    cv += ["--out", str(tmp_path / "cv"), "--folds", "loro", "--steps", "2"]
    free = make_dataset(tmp_path / "free", n=6, size_hw=(32, 32), n_sweeps=2, empty_every=1)
    cv += ["--vessel-free", str(free), "--sim-free", str(free)]
    subprocess.run([*cv, *tiny], check=True, cwd=ROOT, capture_output=True, timeout=600)
    root = tmp_path / "cv" / "t"
    plain = (root / "summary.json").read_text()
    trained = {p: p.stat().st_mtime_ns for p in [*root.glob("fold*/last.pt"), *root.glob("fold*/model.onnx")]}
    subprocess.run([*cv, "--mirror", *tiny], check=True, cwd=ROOT, capture_output=True, timeout=600)
    mirrored = json.loads((root / "summary_mirror.json").read_text())
    assert (root / "summary.json").read_text() == plain and json.loads(plain)["mirror"] is False
    assert mirrored["mirror"] is True and set(mirrored["dice_per_recording"]) == set(
        json.loads(plain)["dice_per_recording"]
    )
    assert {p: p.stat().st_mtime_ns for p in trained} == trained and len(trained) == 4
    folds = sorted(p for p in root.glob("fold*") if p.is_dir())
    assert [read_metadata(f / "model_mirror.onnx")["test_time_mirror"] for f in folds] == [True, True]
    assert [read_metadata(f / "model.onnx")["test_time_mirror"] for f in folds] == [False, False]
    assert (root / "per_recording_mirror.png").is_file()
    assert mirrored["vessel_free_real"]["frames"] == 6 and mirrored["vessel_free_sim"]["frames"] == 12  # sim: per fold
    assert all((f / "vessel_free_heldout_mirror.json").is_file() for f in folds)


def test_sim_vs_real_measures_enhancement_walls_and_the_edge_profile():
    """The statistics of a drawn frame: a dark disc in grey tissue with a bright box under it."""
    sys.path.insert(0, str(ROOT / "benchmarks"))
    import sim_vs_real as svr

    image = np.full((256, 256), 40, np.uint8)
    blob = np.zeros((256, 256), np.uint8)
    cv2.circle(blob, (128, 100), 20, 1, -1)
    ys, xs = np.nonzero(blob)
    h = ys.max() + 1 - ys.min()
    image[ys.max() + 1 : ys.max() + 1 + h, xs.min() : xs.max() + 1] = 120  # posterior enhancement
    image[blob > 0] = 10
    s = svr.frame_stats(image, blob)
    assert s["lumen_grey"] == 10 and s["beside_grey"] == 40 and s["bottom_wall_grey"] == 120
    assert s["below_grey"] == 120 and s["below_beside_grey"] == 40 and s["enhancement"] == pytest.approx(120 / 41)
    prof = dict(zip(svr.PROFILE_PX.tolist(), svr.edge_profile(image, blob)))
    assert prof[-3] == prof[0] == 10 and prof[1] == prof[5] == 40  # sideways: no box there
    assert svr.largest_blob(np.zeros((8, 8), np.uint8)) is None


def test_sim_vs_real_writes_its_table_and_refuses_unlabelled_folders(tmp_path):
    a = make_dataset(tmp_path / "a", n=6, size_hw=(64, 64), n_sweeps=2)
    empty = make_dataset(tmp_path / "e", n=4, size_hw=(64, 64), n_sweeps=2, empty_every=1)
    out = tmp_path / "out"
    rc, err = run_script("benchmarks/sim_vs_real.py", "--sim", a, "--real", a, "--out", out)
    assert rc == 0, err
    stats = json.loads((out / "stats.json").read_text())
    assert stats["real"] == stats["sim"] and stats["sim"]["frames"] == 6
    assert (out / "edge_profile.png").stat().st_size > 0 and "enhancement" in (out / "table.md").read_text()
    for args, says in (([empty, a], "holds a labelled vessel"), ([tmp_path / "none", a], "no images/ folder")):
        rc, err = run_script("benchmarks/sim_vs_real.py", "--sim", args[0], "--real", args[1], "--out", tmp_path / "o2")
        assert rc == 2 and len(err) == 1 and says in err[0], err
