"""usseg-train on a tiny fixture dataset: outputs, group split, resume, fine-tuning, bad input."""

import csv
import json

import numpy as np
import pytest
import torch

from segfix import make_dataset

TINY = ["--preset", "tiny", "--input-size", "32x32", "--no-progress"]


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    return make_dataset(tmp_path_factory.mktemp("fx") / "d", n=24, size_hw=(48, 48), n_sweeps=4, empty_every=6)


def test_writes_run_and_splits_by_sweep(train_cli, data, tmp_path):
    run = tmp_path / "run"
    assert train_cli(["--data", data, "--out", run, "--max-steps", 6, "--val-every", 3, *TINY]) == 0
    for f in ("best.pt", "last.pt", "config.json", "split.json", "log.csv", "loss.png", "augment_preview.png"):
        assert (run / f).is_file(), f
    assert any((run / "tb").iterdir())
    split = json.loads((run / "split.json").read_text())
    rows = json.loads((data / "dataset.json").read_text())["frames"]
    sweep = {r["name"]: r["sweep_id"] for r in rows}
    tr = {sweep[n] for _, n in split["train"]}
    va = {sweep[n] for _, n in split["val"]}
    assert va and tr and not (tr & va)  # no sweep on both sides
    with open(run / "log.csv") as f:
        log = list(csv.DictReader(f))
    assert [int(r["step"]) for r in log] == [3, 6]
    ck = torch.load(run / "last.pt", weights_only=True)
    for k in ("model", "optimizer", "scheduler", "epoch", "step", "config", "model_config", "data_manifest_hash"):
        assert k in ck
    assert ck["scheduler"]["patience"] == 10 and ck["scheduler"]["threshold"] == 1e-4
    assert ck["optimizer"]["param_groups"][0]["lr"] <= 1e-3


def test_lr_divided_by_ten_for_the_last_fifth_of_the_budget(train_cli, data, tmp_path):
    def lrs(run, *extra):
        assert train_cli(["--data", data, "--out", run, "--max-steps", 10, "--val-every", 1, *TINY, *extra]) == 0
        with open(run / "log.csv") as f:
            return [float(r["lr"]) for r in csv.DictReader(f)]

    lr = lrs(tmp_path / "a")
    assert lr[:7] == [1e-3] * 7 and lr[7:] == [1e-4] * 3  # decayed after step 8 of 10
    assert lrs(tmp_path / "b", "--final-decay", "0") == [1e-3] * 10  # the paper's plateau rule only


def test_resume_continues_like_uninterrupted_run(train_cli, data, tmp_path):
    common = ["--data", data, "--val-every", 3, "--seed", 3, *TINY]
    assert train_cli([*common, "--out", tmp_path / "full", "--max-steps", 6]) == 0
    assert train_cli([*common, "--out", tmp_path / "part", "--max-steps", 3]) == 0
    assert train_cli([*common, "--out", tmp_path / "part", "--max-steps", 6, "--resume"]) == 0
    a = torch.load(tmp_path / "full" / "last.pt", weights_only=True)
    b = torch.load(tmp_path / "part" / "last.pt", weights_only=True)
    assert a["step"] == b["step"] == 6
    for k in a["model"]:
        assert torch.allclose(a["model"][k], b["model"][k], atol=1e-5), k


def test_refuses_to_clobber_or_resume_with_other_config(train_cli, data, tmp_path, capsys):
    run = tmp_path / "run"
    assert train_cli(["--data", data, "--out", run, "--max-steps", 2, *TINY]) == 0
    before = (run / "last.pt").read_bytes()
    assert train_cli(["--data", data, "--out", run, "--max-steps", 2, *TINY]) == 2
    assert "already holds a run" in capsys.readouterr().err
    assert train_cli(["--data", data, "--out", run, "--max-steps", 4, "--lr", "0.01", "--resume", *TINY]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "different config" in err[0] and "lr" in err[0]
    assert (run / "last.pt").read_bytes() == before


def test_resume_of_a_run_that_predates_new_options(train_cli, data, tmp_path):
    """A config.json / checkpoint without the newer keys resumes as if they had their defaults."""
    run = tmp_path / "run"
    assert train_cli(["--data", data, "--out", run, "--max-steps", 2, *TINY]) == 0
    ckpt = torch.load(run / "last.pt", weights_only=True)
    for k in ("p_affine", "affine_translate", "affine_scale"):
        del ckpt["config"][k]
    torch.save(ckpt, run / "last.pt")
    assert train_cli(["--data", data, "--out", run, "--max-steps", 4, "--resume", *TINY]) == 0
    assert torch.load(run / "last.pt", weights_only=True)["step"] == 4
    assert (
        train_cli(["--data", data, "--out", run, "--max-steps", 6, "--resume", "--affine", "0.8,0.2,0.7:1.3", *TINY])
        == 2
    )


def test_bad_inputs_one_line_errors(train_cli, data, tmp_path, capsys):
    from usseg.dataset import write_frame

    empty = tmp_path / "empty"
    (empty / "images").mkdir(parents=True)
    (empty / "masks").mkdir()
    novessel = tmp_path / "novessel"
    for i in range(4):
        write_frame(novessel, f"n{i}", np.full((32, 32), 90, np.uint8), np.zeros((32, 32), np.uint8))
    mismatch = tmp_path / "mismatch"
    write_frame(mismatch, "a", np.zeros((32, 32), np.uint8), np.ones((32, 32), np.uint8))
    write_frame(mismatch, "b", np.zeros((32, 32), np.uint8), np.ones((32, 32), np.uint8))
    import cv2

    cv2.imwrite(str(mismatch / "masks" / "b.png"), np.zeros((20, 20), np.uint8))
    corrupt = tmp_path / "bad.pt"
    corrupt.write_bytes(b"PK\x03\x04 truncated")
    cases = [
        (["--data", empty, "--max-steps", 1], "no frames"),
        (["--data", novessel, "--max-steps", 1, "--split", "frame", "--batch-size", 1], "no vessel"),
        (["--data", mismatch, "--max-steps", 1, "--split", "frame", "--batch-size", 1], "b.png"),
        (["--data", data, "--max-steps", 1, "--preset", "gigantic"], "unknown preset"),
        (["--data", data, "--max-steps", 1, "--init", corrupt], "bad.pt"),
        (["--data", data], "run length"),
        (["--data", data, "--max-steps", 1, "--affine", "0.5,0.2"], "--affine"),
        (["--data", data, "--max-steps", 1, "--affine", "0.5,0.7,0.9:1.1"], "SHIFT < 0.5"),
    ]
    for extra, msg in cases:
        args = ["--out", tmp_path / "o", "--input-size", "32x32", "--no-progress", *extra]
        if "--preset" not in extra:
            args += ["--preset", "tiny"]
        assert train_cli(args) == 2, extra
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and err[0].startswith("error:") and msg in err[0], (extra, err)
    assert not (tmp_path / "o" / "last.pt").exists()


def test_init_fine_tunes_from_checkpoint(train_cli, data, tmp_path):
    base = tmp_path / "base"
    assert train_cli(["--data", data, "--out", base, "--max-steps", 3, *TINY]) == 0
    ft = tmp_path / "ft"
    args = [
        "--data",
        data,
        "--out",
        ft,
        "--max-steps",
        1,
        "--lr",
        "1e-9",
        "--input-size",
        "32x32",
        "--no-progress",
        "--init",
        base / "best.pt",
    ]
    assert train_cli(args) == 0  # preset taken from the checkpoint
    a = torch.load(base / "best.pt", weights_only=True)["model"]
    b = torch.load(ft / "last.pt", weights_only=True)["model"]
    assert all(torch.allclose(a[k], b[k], atol=1e-4) for k in a)
    assert train_cli([*args[:3], tmp_path / "ft2", *args[4:], "--preset", "realtime"]) == 2  # architecture mismatch


def test_frame_split_option(train_cli, data, tmp_path):
    run = tmp_path / "run"
    assert train_cli(["--data", data, "--out", run, "--max-steps", 1, "--split", "frame", *TINY]) == 0
    split = json.loads((run / "split.json").read_text())
    assert split["mode"] == "frame" and len(split["val"]) == round(0.1 * 24)


def test_keep_every_keeps_the_model_of_those_steps(train_cli, data, tmp_path, capsys):
    """--keep-every N: RUN/snapshots/ holds the delivered model of every N-th step, without the training state,
    and loads as a checkpoint; N must be a multiple of --val-every (snapshots are taken at checkpoints)."""
    from usseg.train.checkpoint import load_checkpoint
    from usseg.train.trainer import snapshots

    common = ["--data", data, "--val-every", 2, "--final-decay", "0", "--seed", 2, *TINY]
    assert train_cli([*common, "--out", tmp_path / "kept", "--max-steps", 6, "--keep-every", 4]) == 0
    assert train_cli([*common, "--out", tmp_path / "short", "--max-steps", 4]) == 0
    kept = snapshots(tmp_path / "kept")
    assert list(kept) == [4] and snapshots(tmp_path / "short") == {}
    snap, short = load_checkpoint(kept[4]), torch.load(tmp_path / "short" / "last.pt", weights_only=True)
    assert snap["step"] == 4 and "optimizer" not in snap and "model_config" in snap
    assert all(torch.equal(snap["model"][k], short["model"][k]) for k in short["model"])
    capsys.readouterr()
    assert train_cli([*common, "--out", tmp_path / "bad", "--max-steps", 6, "--keep-every", 3]) == 2
    err = capsys.readouterr().err.strip()
    assert "multiple of --val-every" in err and len(err.splitlines()) == 1
    assert not (tmp_path / "bad").exists()


def test_weight_ema_delivers_the_average_and_trains_as_without(train_cli, data, tmp_path):
    """--weight-ema: train_model is what the same run without it gives, model is the moving average of
    the optimiser's weights (d ramped as min(D, (1+k)/(10+k))), and --resume continues both."""
    base = tmp_path / "base"
    assert train_cli(["--data", data, "--out", base, "--max-steps", 2, *TINY]) == 0
    common = ["--data", data, "--init", base / "last.pt", "--final-decay", "0", "--seed", 1, *TINY]

    def load(run):
        return torch.load(run / "last.pt", weights_only=True)

    plain = []  # the optimiser's weights after steps 1, 2, 3
    for steps in (1, 2, 3):
        resume = ["--resume"] if steps > 1 else []
        assert train_cli([*common, "--out", tmp_path / "plain", "--max-steps", steps, *resume]) == 0
        plain.append(load(tmp_path / "plain")["model"])
    ema_args = [*common, "--weight-ema", "0.2"]
    assert train_cli([*ema_args, "--out", tmp_path / "ema", "--max-steps", 3]) == 0
    assert train_cli([*ema_args, "--out", tmp_path / "part", "--max-steps", 2]) == 0
    assert train_cli([*ema_args, "--out", tmp_path / "part", "--max-steps", 3, "--resume"]) == 0
    ema, part = load(tmp_path / "ema"), load(tmp_path / "part")
    avg = {k: v.clone() for k, v in load(base)["model"].items()}
    for k_step, w in enumerate(plain, start=1):
        d = min(0.2, (1 + k_step) / (10 + k_step))
        avg = {k: d * avg[k] + (1 - d) * w[k] for k in avg}
    for k in avg:
        assert torch.allclose(ema["train_model"][k], plain[-1][k], atol=1e-5), k
        assert torch.allclose(ema["model"][k], avg[k], atol=1e-5), k
        assert torch.allclose(part["model"][k], ema["model"][k], atol=1e-5), k
        assert torch.allclose(part["train_model"][k], ema["train_model"][k], atol=1e-5), k
    assert any(not torch.allclose(ema["model"][k], plain[-1][k], atol=1e-4) for k in avg)
    assert "train_model" not in load(tmp_path / "plain")
    assert train_cli([*common, "--out", tmp_path / "bad", "--max-steps", 1, "--weight-ema", "1"]) == 2
