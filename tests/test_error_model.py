"""Segmentation error model: the fit recovers injected errors, apply reproduces what was fitted, files and CLI."""

from __future__ import annotations

import json
from dataclasses import replace

import cv2
import numpy as np
import pytest

from usseg.dataset import load_pair, open_dataset
from usseg.errors import UssegError
from usseg.eval.error_model import (
    MARGINAL_P,
    SHAPE_K,
    BoundaryShape,
    Correlated,
    ErrorModelError,
    FalseBlobs,
    Marginal,
    OnOff,
    Provenance,
    SegErrorModel,
    SegErrorProcess,
    default_error_model,
    fit_error_model,
    fit_temporal,
    observe_frame,
    rescale_to_dice,
    simulate_observations,
)

from segfix import make_dark_is_vessel_onnx, make_dataset

SP = (0.1, 0.1)  # mm per pixel of the synthetic frames
FPS = 30.0


def disc(cu: float, cv: float, r_px: float, shape=(128, 128)) -> np.ndarray:
    """Anti-aliased-free disc with sub-pixel centre and radius."""
    m = np.zeros(shape, np.uint8)
    cv2.ellipse(m, (round(cu * 16), round(cv * 16)), (round(r_px * 16), round(r_px * 16)), 0, 0, 360, 1, -1, shift=4)
    return m > 0


def frame_numbers(rng: np.random.Generator, n: int) -> np.ndarray:
    """Irregular gaps, like the labelled slices of a recording (1 to 30 source frames apart)."""
    return np.cumsum(rng.integers(1, 31, n)).astype(float)


def ou_series(rng, t, sd_sweep, sd_slow, tau_frames, sd_white):
    x = sd_slow * rng.standard_normal()
    off = sd_sweep * rng.standard_normal()
    out, prev = [], t[0]
    for ti in t:
        phi = np.exp(-(ti - prev) / tau_frames)
        x = phi * x + np.sqrt(1 - phi**2) * sd_slow * rng.standard_normal()
        out.append(off + x + sd_white * rng.standard_normal())
        prev = ti
    return np.array(out)


def test_temporal_fit_recovers_the_variance_split():
    rng = np.random.default_rng(0)
    series = []
    for _ in range(60):
        t = frame_numbers(rng, 40)
        series.append((t, ou_series(rng, t, 0.10, 0.20, 25.0, 0.08)))
    tf = fit_temporal(series)
    assert np.sqrt(tf.var_sweep) == pytest.approx(0.10, rel=0.3)
    assert np.sqrt(tf.var_slow) == pytest.approx(0.20, rel=0.15)
    assert tf.tau_frames == pytest.approx(25.0, rel=0.35)
    assert np.sqrt(tf.var_white) == pytest.approx(0.08, rel=0.3)


def synthetic_predictions(seed=0, n_rec=20, n_frames=40, miss=0.1, bias_mm=-0.1):
    """Predictions with known errors: lateral OU jitter (+ per recording offset), radius bias, misses."""
    rng = np.random.default_rng(seed)
    obs, refs = [], []
    ref = disc(64, 64, 30)
    for r in range(n_rec):
        t = frame_numbers(rng, n_frames)
        dx = ou_series(rng, t, 0.08, 0.15, 20.0, 0.03)
        for ti, d in zip(t, dx):
            pred = disc(64 + d / SP[0], 64, 30 + bias_mm / SP[0]) if rng.random() > miss else np.zeros_like(ref)
            obs.append(observe_frame(ref, pred, SP, f"r{r}", ti))
            refs.append((f"r{r}", ti, ref, SP))
    return obs, refs


def test_fit_recovers_injected_errors():
    obs, _ = synthetic_predictions()
    m = fit_error_model(obs, FPS).model
    lat = m.centroid_lateral_mm
    assert lat.sd_slow == pytest.approx(0.15, rel=0.25)
    assert lat.tau_slow_s == pytest.approx(20.0 / FPS, rel=0.4)
    assert lat.sd_within == pytest.approx(np.hypot(0.15, 0.03), rel=0.2)
    assert lat.autocorrelation(0.02) > 0.85  # slow jitter stays correlated at 50 fps (true 0.93)
    assert m.centroid_axial_mm.sd_total < 0.02  # nothing injected
    assert m.radius_bias_mm.mean == pytest.approx(-0.1, abs=0.03)
    assert m.missed.rate == pytest.approx(0.1, abs=0.04)
    assert m.missed.tau_s < 1.0 / FPS  # independent misses
    assert m.false_blobs.presence.rate == 0.0
    assert m.provenance.n_recordings == 20 and m.provenance.source_frame_rate_hz == FPS


def reference_model() -> SegErrorModel:
    """Every part of the model switched on, with a one-sided pointwise error (dips 1.6x, bulges 0.6x)."""
    k = np.asarray(SHAPE_K, float)
    spectrum = 1 / k**2
    m = SegErrorModel(
        Correlated(0.05, 0.08, 0.12, 0.5, 0.04),
        Correlated(-0.03, 0.05, 0.10, 0.3, 0.03),
        Correlated(-0.10, 0.05, 0.06, 1.0, 0.03),
        BoundaryShape(
            (0.04,) + (0.0,) * (len(k) - 1),  # a k = 2 flattening
            (0.0,) * len(k),
            tuple(spectrum / spectrum.sum()),
            0.08,
            0.2,
            0.5,
            0.4,
        ),
        Marginal(),
        OnOff(0.05, 0.2),
        FalseBlobs(
            OnOff(0.2, 0.5), (((0.0, 3.0, 2.0, 0.5, 0.3),), ((1.5, 2.5, 1.0, 0.8, 0.0), (3.0, 2.0, 0.5, 1.0, 0.0)))
        ),
        Provenance(source_frame_rate_hz=FPS),
    )
    proc = SegErrorProcess(m, np.random.default_rng(9))
    theta = np.linspace(0, 2 * np.pi, 64, endpoint=False)
    mean = proc.radial_error_mm(proc._mean, theta)
    dev = np.concatenate([proc.radial_error_mm(proc.step(0.5), theta) - mean for _ in range(3000)])
    xp = np.quantile(dev, MARGINAL_P)
    return replace(m, marginal=Marginal(tuple(xp), tuple(np.where(xp < 0, 1.6, 0.6) * xp)))


def test_apply_then_refit_reproduces_the_model():
    m = reference_model()
    rng = np.random.default_rng(1)
    refs = []
    for r in range(40):
        refs += [(f"r{r}", t, disc(64, 64, 30), SP) for t in frame_numbers(rng, 40)]
    fit = fit_error_model(simulate_observations(m, refs, rng), FPS).model
    for key in ("centroid_lateral_mm", "centroid_axial_mm"):
        a, b = getattr(m, key), getattr(fit, key)
        assert b.mean == pytest.approx(a.mean, abs=0.04), key
        assert b.sd_within == pytest.approx(a.sd_within, rel=0.2), key
        assert b.tau_slow_s == pytest.approx(a.tau_slow_s, rel=0.6), key
    # the one-sided map moves the bias's and the shape's statistics: compare where they were measured
    assert fit.radius_bias_mm.tau_slow_s == pytest.approx(m.radius_bias_mm.tau_slow_s, rel=0.6)
    lo, mid, hi = (MARGINAL_P.index(p) for p in (0.01, 0.5, 0.99))

    def spread_and_skew(t):  # the 1-99 % range, and how much further the dips reach than the bulges
        return t[hi] - t[lo], (t[mid] - t[lo]) / (t[hi] - t[mid])

    (s_fit, k_fit), (s_true, _) = spread_and_skew(fit.marginal.to_mm), spread_and_skew(m.marginal.to_mm)
    assert s_fit == pytest.approx(s_true, rel=0.15) and k_fit > 1.3
    assert fit.boundary.mean_cos_mm[0] > 0.02  # the k = 2 flattening
    assert fit.boundary.correlation_length_deg() == pytest.approx(m.boundary.correlation_length_deg(), rel=0.35)
    assert fit.missed.rate == pytest.approx(0.05, abs=0.025)
    assert fit.false_blobs.presence.rate == pytest.approx(0.2, abs=0.06)


def test_applied_masks_score_the_dice_of_the_predictions_they_were_fitted_on():
    """An independent measure: Dice against the reference, real predictions vs the model's masks."""
    obs, refs = synthetic_predictions(seed=3, miss=0.05)
    m = fit_error_model(obs, FPS).model
    synth = simulate_observations(m, refs, np.random.default_rng(4))
    real = np.mean([o.dice_vessel for o in obs])
    assert np.mean([o.dice_vessel for o in synth]) == pytest.approx(real, abs=0.01)
    assert m.provenance.dice_mean == pytest.approx(real)


def test_scaled_zero_is_exact_and_scaling_is_linear():
    m = reference_model()
    ref = disc(60, 70, 25)
    exact = m.scaled(0.0)
    assert exact.is_exact and not m.is_exact
    proc = SegErrorProcess(exact, np.random.default_rng(0), SP)
    assert all(np.array_equal(proc.apply(ref), ref) for _ in range(5))
    half = m.scaled(0.5)
    assert half.centroid_lateral_mm.sd_slow == pytest.approx(0.06)
    assert half.centroid_lateral_mm.tau_slow_s == m.centroid_lateral_mm.tau_slow_s
    assert half.boundary.sd_mm == pytest.approx(0.5 * m.boundary.sd_mm)
    assert half.marginal.to_mm[0] == pytest.approx(0.5 * m.marginal.to_mm[0])
    assert half.missed.rate == pytest.approx(0.025) and half.false_blobs.presence.rate == pytest.approx(0.1)
    with pytest.raises(ErrorModelError):
        m.scaled(-1)


def test_apply_contract_misses_blobs_border_and_empty_frames():
    base = SegErrorModel(provenance=Provenance(source_frame_rate_hz=FPS))
    ref = disc(64, 64, 20)
    rng = np.random.default_rng(0)
    missed = SegErrorProcess(replace_missed(base, 1.0), rng, SP).apply(ref)
    assert missed.dtype == bool and missed.shape == ref.shape and not missed.any()
    blobs = SegErrorModel(false_blobs=FalseBlobs(OnOff(1.0, 0.5), (((0.0, 1.5, 1.0, 1.0, 0.0),),)))
    out = SegErrorProcess(blobs, rng, SP).apply(ref)
    n, _, stats, cents = cv2.connectedComponentsWithStats(out.astype(np.uint8))
    assert n == 3 and cents[2][0] == pytest.approx(64 + (2.0 + 1.5) / SP[0], abs=1.5)  # beside the vessel, lateral
    assert stats[2, cv2.CC_STAT_AREA] * SP[0] * SP[1] == pytest.approx(1.0, rel=0.25)
    assert not SegErrorProcess(reference_model(), rng, SP).apply(np.zeros((64, 64), bool)).any()
    # a lumen cut by the image edge stays on the edge (the border is not a boundary the model gets wrong):
    # 3 px of under-segmentation shorten its chord there as a smaller disc's, not leave a gap
    cut = disc(5, 64, 20)
    shrunk = SegErrorProcess(SegErrorModel(radius_bias_mm=Correlated(mean=-0.3)), rng, SP).apply(cut)
    assert shrunk[:, 0].sum() == pytest.approx(2 * np.sqrt(17**2 - 5**2), abs=4) and shrunk.sum() < cut.sum()


def replace_missed(m: SegErrorModel, rate: float) -> SegErrorModel:
    return replace(m, missed=OnOff(rate, 0.0))


def test_apply_at_256_perturbs_the_mask_and_keeps_the_vessel():
    """The reference model on the loop's 256x256 grid: a mask of the frame's shape, moved off the oracle in
    most frames, still the same vessel (its cost per frame is printed by bench_closed_loop --realism paper;
    timings are not asserted here)."""
    sx, sy = 37.5 / 256, 40 / 256
    ref = np.zeros((256, 256), np.uint8)
    cv2.ellipse(ref, (128, 110), (round(7.5 / sx), round(7.5 / sy)), 0, 0, 360, 1, -1)
    proc = SegErrorProcess(reference_model(), np.random.default_rng(0), (sx, sy), 0.02)
    dice, changed = [], 0
    for _ in range(100):
        out = proc.apply(ref > 0)
        assert out.shape == ref.shape and out.dtype == bool
        changed += int(not np.array_equal(out, ref > 0))
        dice.append(2 * np.logical_and(out, ref > 0).sum() / max(1, out.sum() + ref.sum()))
    assert changed >= 50 and np.median(dice) > 0.8


def test_temporal_correlation_follows_the_frame_interval():
    """The same model stepped at 50 fps and at 5 fps: lag-1 correlation exp(-dt / tau)."""
    m = SegErrorModel(centroid_lateral_mm=Correlated(sd_slow=0.3, tau_slow_s=0.5))
    ref = disc(64, 64, 25)
    for dt in (0.02, 0.2):
        proc = SegErrorProcess(m, np.random.default_rng(2), SP, dt)
        xs = []
        for _ in range(1500):
            out = proc.apply(ref)
            xs.append(cv2.moments(out.astype(np.uint8), True)["m10"] / out.sum() * SP[0])
        x = np.asarray(xs) - np.mean(xs)
        assert np.corrcoef(x[:-1], x[1:])[0, 1] == pytest.approx(np.exp(-dt / 0.5), abs=0.05)


def test_save_load_round_trip(tmp_path):
    m = reference_model()
    p = tmp_path / "em.json"
    m.save(p)
    assert SegErrorModel.load(p) == m
    assert not [f for f in tmp_path.iterdir() if f.name != "em.json"]  # atomic: no temporary left


@pytest.mark.parametrize(
    "content, words",
    [
        (None, "no such"),
        ("truncated", "truncated"),
        ('{"format": "usseg-dataset", "frames": []}', "not a usseg segmentation error model"),
        ("[1, 2]", "not a usseg segmentation error model"),
        ("version", "version"),
        ("negative", "outside"),
        ("missing", "missing section"),
    ],
)
def test_bad_error_model_files(tmp_path, content, words):
    p = tmp_path / "em.json"
    good = reference_model().to_dict()
    if content == "truncated":
        p.write_text(json.dumps(good)[:200])
    elif content == "version":
        p.write_text(json.dumps({**good, "version": 99}))
    elif content == "negative":
        good["centroid_lateral_mm"]["sd_slow"] = -0.1
        p.write_text(json.dumps(good))
    elif content == "missing":
        del good["boundary"]
        p.write_text(json.dumps(good))
    elif content is not None:
        p.write_text(content)
    with pytest.raises(ErrorModelError, match=words) as e:
        SegErrorModel.load(p)
    assert isinstance(e.value, UssegError) and str(p) in str(e.value)


@pytest.mark.parametrize("name", ["invivo", "phantom"])
def test_shipped_defaults_load(name):
    m = default_error_model(name)
    assert not m.is_exact and m.provenance.source_frame_rate_hz > 0
    assert m.provenance.dice_mean is not None and 0.5 < m.provenance.dice_mean < 1.0
    with pytest.raises(ErrorModelError, match="invivo, phantom"):
        default_error_model("nope")


def test_phantom_default_matches_the_papers_phantom_dice():
    """The paper: Dice 0.98 +- 0.02 on its gel phantom (radius 7.5 mm, 256x256 over 37.5 x 40 mm)."""
    m = default_error_model("phantom")
    sx, sy = 37.5 / 256, 40 / 256
    f, _ = rescale_to_dice(m, 0.98, 7.5, (sx, sy), n_frames=200)
    assert f == pytest.approx(1.0, abs=0.1)


def test_shipped_invivo_model_gives_the_carotid_dice(carotid):
    """Applied to the expert masks, the shipped model scores the Dice the held-out predictions had."""
    m = default_error_model("invivo")
    index = open_dataset(carotid)
    sp = m.provenance.spacing_mm or (0.05, 0.05)
    refs = [(n.split("_slice")[0], i, load_pair(index, n)[1] > 0, sp) for i, n in enumerate(index.names)]
    synth = simulate_observations(m, refs, np.random.default_rng(0))
    assert np.mean([o.dice_vessel for o in synth]) == pytest.approx(m.provenance.dice_mean, abs=0.02)


# ----------------------------------------------------------------------------------------------- CLI


def predicted_masks(data, out, shift_px=1):
    index = open_dataset(data)
    out.mkdir()
    for n in index.names:
        _, ref = load_pair(index, n)
        pred = np.roll(cv2.dilate(ref, np.ones((3, 3), np.uint8)), shift_px, axis=1)
        cv2.imwrite(str(out / f"{n}.png"), pred * 255)
    return out


def test_cli_fits_predicted_masks_and_a_model(tmp_path, eval_cli, small_dataset, capsys):
    pred = predicted_masks(small_dataset, tmp_path / "pred")
    out = tmp_path / "em" / "error_model.json"
    assert (
        eval_cli(
            [
                "fit-error-model",
                "--pred-masks",
                pred,
                "--data",
                small_dataset,
                "--out",
                out,
                "--no-progress",
                "--repeats",
                "1",
            ]
        )
        == 0
    )
    text = capsys.readouterr().out
    assert "centroid lateral" in text and "apply() at 256x256" in text
    m = SegErrorModel.load(out)
    assert m.centroid_lateral_mm.mean == pytest.approx(0.15, abs=0.06)  # the one-pixel shift, 0.15 mm
    assert m.radius_bias_mm.mean > 0.05  # the dilation
    assert (tmp_path / "em" / "error_model_plot.png").stat().st_size > 10_000
    assert (tmp_path / "em" / "error_model_frames.csv").read_text().count("\n") == 21
    onnx = tmp_path / "dark.onnx"
    make_dark_is_vessel_onnx(onnx)
    out2 = tmp_path / "pooled.json"
    argv = ["fit-error-model", "--source", onnx, small_dataset, "s0,s1", "--source", pred, small_dataset]
    assert eval_cli([*argv, "--out", out2, "--no-progress", "--repeats", "1"]) == 0
    assert SegErrorModel.load(out2).provenance.n_frames == 30


def test_cli_pools_the_held_out_folds_of_a_cross_validation_run(tmp_path, eval_cli, small_dataset):
    """--cv: each fold's model scores only its own held-out recordings (as benchmarks/carotid_cv.py made them)."""
    cv = tmp_path / "cv"
    for k in range(2):
        (cv / f"fold{k}").mkdir(parents=True)
        make_dark_is_vessel_onnx(cv / f"fold{k}" / "model.onnx")
    (cv / "summary.json").write_text(json.dumps({"folds": [["s0", "s1"], ["s2"]]}))
    out = tmp_path / "cv.json"
    assert (
        eval_cli(
            ["fit-error-model", "--cv", cv, "--data", small_dataset, "--out", out, "--no-progress", "--repeats", "1"]
        )
        == 0
    )
    m = SegErrorModel.load(out)
    assert m.provenance.n_frames == 15 and m.provenance.n_recordings == 3
    assert "fold0" in m.provenance.source and "fold1" in m.provenance.source


@pytest.mark.parametrize(
    "case", ["no_data", "no_model", "truncated_model", "mask_missing", "no_vessel", "unwritable", "groups"]
)
def test_cli_bad_input_is_one_line_and_writes_nothing(tmp_path, eval_cli, small_dataset, capsys, case):
    out = tmp_path / "em.json"
    pred = predicted_masks(small_dataset, tmp_path / "pred")
    argv = ["--pred-masks", pred, "--data", small_dataset]
    if case == "no_data":
        argv = ["--pred-masks", pred, "--data", tmp_path / "nowhere"]
    elif case == "no_model":
        argv = ["--model", tmp_path / "missing.onnx", "--data", small_dataset]
    elif case == "truncated_model":
        onnx = tmp_path / "m.onnx"
        make_dark_is_vessel_onnx(onnx)
        onnx.write_bytes(onnx.read_bytes()[:100])
        argv = ["--model", onnx, "--data", small_dataset]
    elif case == "mask_missing":
        next(pred.iterdir()).unlink()
    elif case == "no_vessel":
        empty = make_dataset(tmp_path / "empty", n=8, empty_every=1)
        argv = ["--pred-masks", predicted_masks(empty, tmp_path / "pred_empty"), "--data", empty]
    elif case == "unwritable":
        (tmp_path / "file").write_text("x")
        out = tmp_path / "file" / "em.json"
    elif case == "groups":
        argv += ["--groups", "nope"]
    assert eval_cli(["fit-error-model", *argv, "--out", out, "--no-progress"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("error:") and len(err.splitlines()) == 1
    assert not out.exists() and not list(tmp_path.glob("em_*"))
