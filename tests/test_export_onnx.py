"""usseg-export onnx: verified export, dynamic batch, metadata, refusal to write bad models."""

import copy

import numpy as np
import pytest
import torch

from usseg.inference import SegmentationModel, read_metadata
from usseg.model import UNet, preset_config
from usseg.train.checkpoint import CheckpointError, save_checkpoint
from usseg.train.export import ExportError, export_checkpoint


def tiny_checkpoint(path, hw=(64, 64), seed=0, spacing=(0.15, 0.16)):
    torch.manual_seed(seed)
    cfg = preset_config("tiny")
    save_checkpoint(
        path,
        {
            "model": UNet(cfg).state_dict(),
            "model_config": cfg.to_dict(),
            "input_hw": list(hw),
            "preset": "tiny",
            "pixel_spacing_mm": list(spacing),
            "data_manifest_hash": "abc123",
            "threshold": 0.5,
            "normalisation": {"scale": 1 / 255, "offset": 0.0},
        },
    )
    return path


def test_export_verifies_and_embeds_metadata(tmp_path):
    ck = tiny_checkpoint(tmp_path / "best.pt")
    lines = []
    meta = export_checkpoint(ck, tmp_path / "m.onnx", log=lines.append)
    assert any("batch 10" in s for s in lines)
    diffs = meta["verification"]["max_abs_logit_diff"]
    assert set(diffs) == {"1", "2", "10"} and max(diffs.values()) <= 1e-4
    m = read_metadata(tmp_path / "m.onnx")
    assert m["input_hw"] == [64, 64] and m["preset"] == "tiny" and m["data_manifest_hash"] == "abc123"
    assert m["pixel_spacing_mm"] == [0.15, 0.16] and m["opset"] == 17


def test_dynamic_batch_matches_torch(tmp_path):
    import onnxruntime as ort

    ck = tiny_checkpoint(tmp_path / "best.pt")
    export_checkpoint(ck, tmp_path / "m.onnx", log=lambda s: None)
    sess = ort.InferenceSession(str(tmp_path / "m.onnx"), providers=["CPUExecutionProvider"])
    model = UNet(preset_config("tiny"))
    model.load_state_dict(torch.load(ck, weights_only=True)["model"])
    model.eval()
    for b in (1, 3, 7):
        x = torch.rand(b, 1, 64, 64)
        out = sess.run(None, {"image": x.numpy()})[0]
        with torch.no_grad():
            assert np.abs(out - model(x).numpy()).max() < 1e-4
    assert not isinstance(sess.get_inputs()[0].shape[0], int)
    assert SegmentationModel(tmp_path / "m.onnx").dynamic_batch


def test_refuses_to_write_when_verification_fails(tmp_path):
    ck = tiny_checkpoint(tmp_path / "best.pt")
    good = tmp_path / "m.onnx"
    export_checkpoint(ck, good, log=lambda s: None)
    before = good.read_bytes()
    tiny_checkpoint(ck, seed=1)  # different weights, would produce a different file
    with pytest.raises(ExportError, match="not written"):
        export_checkpoint(ck, good, tolerance=0.0 - 1.0, log=lambda s: None)
    assert good.read_bytes() == before
    assert [p.name for p in tmp_path.iterdir() if p.name.startswith(".")] == []


def test_corrupt_checkpoint_one_line_error(export_cli, tmp_path, capsys):
    ck = tiny_checkpoint(tmp_path / "best.pt")
    data = ck.read_bytes()
    bad = tmp_path / "trunc.pt"
    bad.write_bytes(data[: len(data) // 2])
    with pytest.raises(CheckpointError, match="corrupt or truncated"):
        export_checkpoint(bad, tmp_path / "x.onnx")

    assert export_cli(["onnx", "--checkpoint", str(bad), "--out", str(tmp_path / "x.onnx")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error:") and "trunc.pt" in err[0]
    assert not (tmp_path / "x.onnx").exists()
    notckpt = tmp_path / "weights.pt"
    torch.save({"a": torch.zeros(1)}, notckpt)
    with pytest.raises(CheckpointError, match="not a usseg checkpoint"):
        export_checkpoint(notckpt, tmp_path / "x.onnx")


def test_truncated_onnx_is_rejected(tmp_path):
    from usseg.inference import ModelFileError

    export_checkpoint(tiny_checkpoint(tmp_path / "best.pt"), tmp_path / "m.onnx", log=lambda s: None)
    data = (tmp_path / "m.onnx").read_bytes()
    (tmp_path / "t.onnx").write_bytes(data[: len(data) // 3])
    with pytest.raises(ModelFileError):
        SegmentationModel(tmp_path / "t.onnx")


def test_fp16_int8_variants_keep_metadata(tmp_path):
    from usseg.train.variants import export_variants

    from segfix import make_dataset

    data = make_dataset(tmp_path / "d", n=6, size_hw=(64, 64))
    export_checkpoint(tiny_checkpoint(tmp_path / "best.pt"), tmp_path / "m.onnx", log=lambda s: None)
    rep = export_variants(tmp_path / "m.onnx", fp16=True, int8=True, data=data, threads=1, log=lambda s: None)
    for v in ("fp16", "int8"):
        assert {"dice", "dice_change", "latency_ms_median"} <= set(rep[v])
        sm = SegmentationModel(rep[v]["path"], threads=1)
        assert sm.metadata["variant"].startswith(v) and sm.segment(np.zeros((40, 40), np.uint8)).mask.shape == (40, 40)


def test_train_export_segment_end_to_end(eval_cli, train_cli, export_cli, tmp_path):
    import json

    from segfix import make_dataset, tiny_train_args

    data = make_dataset(tmp_path / "d", n=12, size_hw=(48, 48), n_sweeps=3)
    run = tmp_path / "run"
    assert train_cli(tiny_train_args(data, run, 2)) == 0
    assert export_cli(["onnx", "--checkpoint", str(run / "best.pt"), "--out", str(tmp_path / "m.onnx")]) == 0
    meta = read_metadata(tmp_path / "m.onnx")
    ck = torch.load(run / "best.pt", weights_only=True)
    assert meta["data_manifest_hash"] == ck["data_manifest_hash"] and meta["input_hw"] == [32, 32]
    assert meta["pixel_spacing_mm"] is not None  # from the manifest, per network pixel
    out = tmp_path / "e.json"
    assert (
        eval_cli(
            [
                "segment",
                "--model",
                str(tmp_path / "m.onnx"),
                "--data",
                str(data),
                "--json",
                str(out),
                "--no-progress",
                "--threads",
                "1",
            ]
        )
        == 0
    )
    assert json.loads(out.read_text())["n_images"] == 12


def scaled_head_checkpoint(path, factor: float):
    """A tiny net whose logits are ``factor`` times larger (a confident trained net reaches tens)."""
    tiny_checkpoint(path)
    ck = torch.load(path, weights_only=True)
    for k in ("head.weight", "head.bias"):
        ck["model"][k] = ck["model"][k] * factor
    torch.save(ck, path)
    return path


def test_tolerance_is_relative_to_the_logit_scale(tmp_path):
    lines = []
    meta = export_checkpoint(scaled_head_checkpoint(tmp_path / "big.pt", 1e4), tmp_path / "m.onnx", log=lines.append)
    v = meta["verification"]
    assert max(v["max_abs_logit_diff"].values()) > 1e-4  # the old absolute rule refused such a net
    assert max(v["max_rel_logit_diff"].values()) <= 1e-4
    assert sum(v["mask_pixels_differ"].values()) == 0
    checks = [s for s in lines if s.startswith("verify")]
    assert len(checks) == 3 and all("of the logit scale" in s and "0 of" in s for s in checks)


def test_masks_that_disagree_are_refused(tmp_path, monkeypatch):
    import usseg.train.export as export

    real = export.for_export

    def shifted(model):
        m = real(model)
        with torch.no_grad():
            m.head.bias += 0.5  # small against a loose logit tolerance, but it moves the threshold
        return m

    monkeypatch.setattr(export, "for_export", shifted)
    with pytest.raises(ExportError, match="thresholded masks"):
        export_checkpoint(tiny_checkpoint(tmp_path / "best.pt"), tmp_path / "m.onnx", tolerance=1.0, log=print)
    assert not (tmp_path / "m.onnx").exists()


def test_non_finite_checkpoint_is_not_blamed_on_onnxruntime(export_cli, tmp_path, capsys):
    ck = tiny_checkpoint(tmp_path / "best.pt")
    state = torch.load(ck, weights_only=True)
    state["model"]["head.weight"] = torch.full_like(state["model"]["head.weight"], float("nan"))
    torch.save(state, tmp_path / "nan.pt")
    assert export_cli(["onnx", "--checkpoint", tmp_path / "nan.pt", "--out", tmp_path / "m.onnx"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "NaN" in err[0] and "onnxruntime" not in err[0] and "diverged" in err[0]
    huge = torch.load(ck, weights_only=True)
    huge["model"]["head.weight"] = huge["model"]["head.weight"] * 1e38  # finite weights, inf logits
    torch.save(huge, tmp_path / "inf.pt")
    assert export_cli(["onnx", "--checkpoint", tmp_path / "inf.pt", "--out", tmp_path / "m.onnx"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "non-finite logits" in err[0] and "checkpoint is broken" in err[0]
    assert not (tmp_path / "m.onnx").exists()


def test_unwritable_out_and_full_disk_are_one_line_and_leave_nothing(export_cli, tmp_path, capsys, monkeypatch):
    import errno

    import usseg.train.export as export

    ck = tiny_checkpoint(tmp_path / "best.pt")
    (tmp_path / "file").write_text("x")
    assert export_cli(["onnx", "--checkpoint", ck, "--out", tmp_path / "file" / "m.onnx"]) == 2
    assert "which is a file" in capsys.readouterr().err
    (tmp_path / "dir.onnx").mkdir()
    assert export_cli(["onnx", "--checkpoint", ck, "--out", tmp_path / "dir.onnx"]) == 2
    assert "is a folder" in capsys.readouterr().err
    assert export_cli(["onnx", "--checkpoint", ck, "--out", tmp_path / "m.onnx", "--tolerance", "nan"]) == 2
    assert "--tolerance nan" in capsys.readouterr().err
    args = ["onnx", "--checkpoint", ck, "--out", tmp_path / "m.onnx", "--int8", "--calibration", tmp_path / "nope"]
    assert export_cli(args) == 2  # a missing calibration folder is found before model.onnx is written
    assert "nope" in capsys.readouterr().err and not (tmp_path / "m.onnx").exists()

    def disk_full(path, data, fsync=True):
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(export, "atomic_write_bytes", disk_full)
    assert export_cli(["onnx", "--checkpoint", ck, "--out", tmp_path / "m.onnx"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "m.onnx" in err[0] and "disk full" in err[0]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["best.pt", "dir.onnx", "file"]


def mean_probability_logit(nets, x: torch.Tensor) -> np.ndarray:
    """The reference: each member alone in float64, then logit of the mean of their sigmoids."""
    with torch.no_grad():
        p = np.mean([torch.sigmoid(copy.deepcopy(n).double()(x.double())).numpy() for n in nets], axis=0)
    return np.log(p) - np.log1p(-p)


def test_several_checkpoints_export_as_one_mean_probability_model(export_cli, tmp_path):
    import onnxruntime as ort

    for k in range(3):
        (tmp_path / f"s{k}").mkdir()
    paths = [tiny_checkpoint(tmp_path / f"s{k}" / "best.pt", seed=k) for k in range(3)]
    args = ["onnx", *[a for p in paths for a in ("--checkpoint", str(p))], "--out", str(tmp_path / "ens.onnx")]
    assert export_cli(args) == 0
    nets = []
    for p in paths:
        net = UNet(preset_config("tiny"))
        net.load_state_dict(torch.load(p, weights_only=True)["model"])
        nets.append(net.eval())
    x = torch.rand(4, 1, 64, 64)
    sess = ort.InferenceSession(str(tmp_path / "ens.onnx"), providers=["CPUExecutionProvider"])
    out = sess.run(None, {"image": x.numpy()})[0]
    assert out.shape == (4, 1, 64, 64)
    assert np.abs(out - mean_probability_logit(nets, x)).max() < 1e-4
    with torch.no_grad():
        assert np.abs(out - nets[0](x).numpy()).max() > 1e-3  # not just the first member
    meta = read_metadata(tmp_path / "ens.onnx")
    assert [m["folder"] for m in meta["ensemble"]["members"]] == ["s0", "s1", "s2"]
    assert meta["input_hw"] == [64, 64] and meta["data_manifest_hash"] == "abc123"
    assert SegmentationModel(tmp_path / "ens.onnx").segment(np.zeros((50, 70), np.uint8)).mask.shape == (50, 70)


def test_ensemble_of_confident_nets_stays_finite(tmp_path):
    import onnxruntime as ort

    (tmp_path / "a").mkdir()
    (tmp_path / "b").mkdir()
    big = scaled_head_checkpoint(tmp_path / "a" / "best.pt", 100.0)  # logits past +-104: fp32 sigmoid is 0 or 1
    small = tiny_checkpoint(tmp_path / "b" / "best.pt", seed=1)
    export_checkpoint([big, small], tmp_path / "m.onnx", log=lambda s: None)
    sess = ort.InferenceSession(str(tmp_path / "m.onnx"), providers=["CPUExecutionProvider"])
    out = sess.run(None, {"image": np.random.default_rng(0).random((2, 1, 64, 64), dtype=np.float32)})[0]
    # one member certain either way and the other not: the mean probability is about 1/2 +- 1/2, its logit finite
    assert np.isfinite(out).all() and np.abs(out).max() < 60


def test_ensemble_members_must_share_their_input(export_cli, tmp_path, capsys):
    (tmp_path / "a").mkdir()
    (tmp_path / "b").mkdir()
    a = tiny_checkpoint(tmp_path / "a" / "best.pt")
    b = tiny_checkpoint(tmp_path / "b" / "best.pt", hw=(32, 32))
    out = tmp_path / "m.onnx"
    assert export_cli(["onnx", "--checkpoint", str(a), "--checkpoint", str(b), "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "input_hw" in err[0] and str(b) in err[0] and not out.exists()
    assert export_cli(["onnx", "--checkpoint", str(a), "--checkpoint", str(a), "--out", str(out)]) == 2
    assert "each once" in capsys.readouterr().err and not out.exists()
    far = tiny_checkpoint(tmp_path / "b" / "best.pt", spacing=(0.15, 0.18))  # another data set's spacing
    assert export_cli(["onnx", "--checkpoint", str(a), "--checkpoint", str(far), "--out", str(out)]) == 2
    assert "pixel spacing" in capsys.readouterr().err and not out.exists()
    near = tiny_checkpoint(tmp_path / "b" / "best.pt", spacing=(0.1502, 0.1598))  # another split of the same data
    assert export_cli(["onnx", "--checkpoint", str(a), "--checkpoint", str(near), "--out", str(out)]) == 0
    assert read_metadata(out)["pixel_spacing_mm"] == pytest.approx([0.1501, 0.1599])


def test_mirror_averages_the_frame_and_its_left_right_flip(export_cli, tmp_path):
    """--mirror: the probability is the mean of the net on the frame and, flipped back, on its mirror image."""
    import onnxruntime as ort

    path = tiny_checkpoint(tmp_path / "best.pt", seed=3)
    assert export_cli(["onnx", "--checkpoint", str(path), "--mirror", "--out", str(tmp_path / "m.onnx")]) == 0
    net = UNet(preset_config("tiny"))
    net.load_state_dict(torch.load(path, weights_only=True)["model"])
    net = net.eval().double()
    x = torch.rand(3, 1, 64, 64)
    with torch.no_grad():
        p_plain = torch.sigmoid(net(x.double())).numpy()
        p_mirror = torch.sigmoid(net(x.double().flip(-1))).numpy()[..., ::-1]  # numpy flip, not the model's
    p = (p_plain + p_mirror) / 2
    sess = ort.InferenceSession(str(tmp_path / "m.onnx"), providers=["CPUExecutionProvider"])
    out = sess.run(None, {"image": x.numpy()})[0]
    assert np.abs(out - (np.log(p) - np.log1p(-p))).max() < 1e-4
    assert np.abs(out - (np.log(p_plain) - np.log1p(-p_plain))).max() > 1e-3  # the mirror view counts
    # a mirrored frame gets the mirrored answer: the model is left-right symmetric by construction
    out_flipped = sess.run(None, {"image": np.ascontiguousarray(x.numpy()[..., ::-1])})[0]
    assert np.abs(out_flipped[..., ::-1] - out).max() < 1e-4
    assert read_metadata(tmp_path / "m.onnx")["test_time_mirror"] is True
    assert export_cli(["onnx", "--checkpoint", str(path), "--out", str(tmp_path / "p.onnx")]) == 0
    assert read_metadata(tmp_path / "p.onnx")["test_time_mirror"] is False
