"""Checkpoint -> ``model.onnx`` that verifies itself before it is written.

* Legacy TorchScript exporter (``dynamo=False``) at opset 17, whose ops every
  onnxruntime runs natively (GroupNormalization only exists from opset 18/21).
* GroupNorm is exported as :class:`ExportGroupNorm`: the same function, with
  the group mean and variance taken in two passes and two levels (ReduceMean
  over W, then over C/G x H). The default export (InstanceNormalization)
  accumulates each group's 65k-element sums in fp32 in one go: measured on a
  trained realtime model, onnxruntime then differed from PyTorch by up to
  2.5e-4 on real carotid frames (1.2e-4 on B-mode-like ones) and failed the
  1e-4 check; with ExportGroupNorm the difference is ~8e-6 (vs float64),
  at about the same latency.
* The example input has batch 2 (a batch-1 example may freeze the batch axis);
  the batch axis is named ``batch`` and left dynamic.
* onnxruntime is compared with PyTorch at batch 1, 2 and 10 on B-mode-like
  synthetic frames (or real ones with ``--verify-data``) including near-constant
  dark frames, where normalisation errors are largest. Two numbers must pass,
  or nothing is written: the largest logit difference relative to the logits'
  scale (``max |dlogit| / max(1, max |logit|)`` <= ``tolerance``, 1e-4: fp32
  rounding grows with the values, and a good net whose logits reach tens
  differed by 1.2e-4 in absolute terms), and the share of pixels whose
  thresholded masks differ (<= ``mask_tolerance``, 1e-4: what the robot
  consumes). A checkpoint whose weights or PyTorch logits are not finite is
  refused as a broken checkpoint, not blamed on onnxruntime.
* Several checkpoints (``MeanProbability``) export as one model whose logit is
  that of the members' mean probability: simulation-only trainings that differ
  only in their seed disagree on real frames (zero-shot Dice 0.26-0.88 over nine
  seeds, issue 12), and three-member ensembles of them vary less (SD 0.067
  against 0.118). The members must share input size, normalisation and
  threshold, and their pixel spacing to 1 %.
* The usseg metadata (input size, spacing, normalisation, threshold, preset,
  data manifest hash, verification result) goes into ``metadata_props``; the
  file is written to a temporary name and renamed, so a good model is never
  replaced by a broken one.
"""

from __future__ import annotations

import io
import json
import os
import time
import warnings
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from usseg.atomic import atomic_write_bytes
from usseg.cli_util import UsageError
from usseg.inference import INPUT_NAME, METADATA_KEY, MODEL_FORMAT, OUTPUT_NAME
from usseg.model import UNet, UNetConfig
from usseg.outputs import check_file_writable, writing

from .checkpoint import CheckpointError, load_checkpoint, load_weights

OPSET = 17
VERIFY_BATCHES = (1, 2, 10)
TOLERANCE = 1e-4  # max |dlogit| relative to max(1, max |logit|)
MASK_TOLERANCE = 1e-4  # share of pixels whose thresholded masks may differ


class ExportError(UsageError):
    """Export failed verification or could not run; no file was written."""


class ExportGroupNorm(torch.nn.Module):
    """GroupNorm with numerically careful statistics for ONNX (same math as nn.GroupNorm)."""

    def __init__(self, gn: torch.nn.GroupNorm):
        super().__init__()
        self.groups, self.eps = gn.num_groups, gn.eps
        self.weight, self.bias = gn.weight, gn.bias

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        b, c, h, w = x.shape
        y = x.reshape(b, self.groups, (c // self.groups) * h, w)
        mu = y.mean(-1, keepdim=True).mean(-2, keepdim=True)
        d = y - mu
        var = (d * d).mean(-1, keepdim=True).mean(-2, keepdim=True)
        y = (d * torch.rsqrt(var + self.eps)).reshape(b, c, h, w)
        return y * self.weight[None, :, None, None] + self.bias[None, :, None, None]


def _log_sigmoid(z: torch.Tensor) -> torch.Tensor:
    """log(sigmoid(z)) that stays finite for any finite z, in ops onnxruntime has at opset 17."""
    return torch.clamp(z, max=0.0) - torch.log(1.0 + torch.exp(-z.abs()))


def _log_sum_exp0(v: torch.Tensor) -> torch.Tensor:
    top = v.max(0).values
    return top + torch.log(torch.exp(v - top).sum(0))


class MeanProbability(torch.nn.Module):
    """Several U-Nets as one: logit(mean_i sigmoid(z_i)), computed in log space so that it stays finite.

    With ``mirror`` each member also sees the frame flipped left-right (its output flipped back), as nnU-Net
    predicts by default: the nets are trained with random horizontal flips, and which side of the screen the
    jugular or the patient's midline is on depends only on how the probe is held."""

    def __init__(self, members: list[UNet], mirror: bool = False):
        super().__init__()
        self.members = torch.nn.ModuleList(members)
        self.mirror = mirror

    @property
    def size_divisor(self) -> int:
        return max(m.size_divisor for m in self.members)  # powers of two: the largest is their lcm

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        zs = [m(x) for m in self.members]
        if self.mirror:
            flipped = torch.flip(x, dims=[-1])
            zs += [torch.flip(m(flipped), dims=[-1]) for m in self.members]
        z = torch.stack(zs)
        return _log_sum_exp0(_log_sigmoid(z)) - _log_sum_exp0(_log_sigmoid(-z))


def for_export(model: torch.nn.Module) -> torch.nn.Module:
    """A deep copy of ``model`` with every GroupNorm replaced by ExportGroupNorm."""
    import copy

    m = copy.deepcopy(model).eval()

    def swap(mod):
        for name, child in mod.named_children():
            if isinstance(child, torch.nn.GroupNorm):
                setattr(mod, name, ExportGroupNorm(child))
            else:
                swap(child)

    swap(m)
    return m


def model_from_checkpoint(ckpt: dict, path: str = "checkpoint") -> UNet:
    """The checkpoint's network in eval mode; weights that do not fit or are not finite are a CheckpointError."""
    model = UNet(UNetConfig.from_dict(dict(ckpt["model_config"])))
    load_weights(model, ckpt, path)
    return model.eval()


def build_metadata(ckpt: dict) -> dict:
    return {
        "format": MODEL_FORMAT,
        "version": 1,
        "input_hw": [int(v) for v in ckpt["input_hw"]],
        "pixel_spacing_mm": ckpt.get("pixel_spacing_mm"),
        "normalisation": ckpt.get("normalisation", {"scale": 1.0 / 255.0, "offset": 0.0}),
        "threshold": float(ckpt.get("threshold", 0.5)),
        "preset": ckpt.get("preset"),
        "model_config": ckpt["model_config"],
        "data_manifest_hash": ckpt.get("data_manifest_hash"),
        "trained_steps": ckpt.get("step"),
        "best_val_dice": ckpt.get("best_dice"),
        "opset": OPSET,
        "torch_version": torch.__version__,
        "exported_at": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
    }


def _ort_session(data: bytes, threads: int = 2):
    import onnxruntime as ort

    so = ort.SessionOptions()
    so.intra_op_num_threads = threads
    so.inter_op_num_threads = 1
    return ort.InferenceSession(data, so, providers=["CPUExecutionProvider"])


def bmode_like_frames(n: int, input_hw, seed: int = 0) -> np.ndarray:
    """(n, 1, H, W) float32 frames in [0, 1] that look like B-mode: Rayleigh speckle, dark
    elliptical lumens, a bright skin line, depth attenuation; every third one near-constant
    and dark (low variance magnifies normalisation error)."""
    import cv2

    rng = np.random.default_rng(seed)
    h, w = input_hw
    out = np.zeros((n, 1, h, w), np.float32)
    for i in range(n):
        if i % 3 == 2:
            out[i, 0] = 0.02 + 1e-3 * rng.random((h, w))
            continue
        amp = cv2.GaussianBlur(rng.rayleigh(1.0, (h, w)).astype(np.float32), (0, 0), 1.0)
        depth = np.linspace(1.0, rng.uniform(0.4, 0.9), h, dtype=np.float32)[:, None]
        img = np.clip((0.25 + 0.2 * amp) * depth, 0, 1)
        img[: max(2, h // 40)] = rng.uniform(0.7, 1.0)
        mask = np.zeros((h, w), np.uint8)
        for _ in range(int(rng.integers(1, 3))):
            c = (int(rng.uniform(0.2, 0.8) * w), int(rng.uniform(0.3, 0.8) * h))
            ax = (int(rng.uniform(0.05, 0.2) * w), int(rng.uniform(0.05, 0.15) * h))
            cv2.ellipse(mask, c, ax, float(rng.uniform(0, 180)), 0, 360, 1, -1)
        img = np.where(mask > 0, 0.04 * amp, img)
        out[i, 0] = np.clip(img, 0, 1)
    return out


class NonFiniteNetwork(CheckpointError):
    """The checkpoint's own network output is NaN/inf: a broken checkpoint, not an export fault."""


@dataclass(frozen=True)
class BatchCheck:
    """onnxruntime against PyTorch on one batch: the logits and the thresholded masks."""

    batch: int
    max_abs_diff: float  # max |logit(onnxruntime) - logit(torch)|, inf for a shape or finiteness mismatch
    logit_scale: float  # max(1, max |logit(torch)|)
    mask_pixels_differ: int
    mask_pixels: int

    @property
    def rel_diff(self) -> float:
        return self.max_abs_diff / self.logit_scale

    @property
    def mask_share_differ(self) -> float:
        return self.mask_pixels_differ / max(1, self.mask_pixels)

    def describe(self, threshold: float) -> str:
        return (
            f"verify batch {self.batch:2d}: max |logit(onnxruntime) - logit(torch)| = {self.max_abs_diff:.2e} "
            f"({self.rel_diff:.1e} of the logit scale {self.logit_scale:.3g}); masks at {threshold:g}: "
            f"{self.mask_pixels_differ} of {self.mask_pixels} pixels differ"
        )


def verify(
    model: torch.nn.Module,
    onnx_bytes: bytes,
    input_hw,
    batches=VERIFY_BATCHES,
    seed: int = 0,
    frames: np.ndarray | None = None,
    threshold: float = 0.5,
) -> list[BatchCheck]:
    """onnxruntime vs PyTorch for each batch size.

    Inputs are B-mode-like frames (``bmode_like_frames``) or, when given, real
    frames (``frames``, (N, 1, H, W) in [0, 1]). Uniform white noise is not
    used: it drives a trained net to |logits| > 30, far outside what it sees,
    where fp32 accumulation-order differences between MLAS and PyTorch
    convolutions alone reach ~2e-4 (measured; onnxruntime vs float64 PyTorch).
    PyTorch logits that are not finite raise NonFiniteNetwork: the checkpoint,
    not the export, is broken.
    """
    sess = _ort_session(onnx_bytes)
    cut = float(np.log(threshold / (1.0 - threshold)))  # sigmoid(z) > threshold  <=>  z > cut
    checks = []
    for b in batches:
        if frames is not None and len(frames):
            x = frames[np.arange(b) % len(frames)]
        else:
            x = bmode_like_frames(b, input_hw, seed + b)
        with torch.no_grad():
            ref = model(torch.from_numpy(np.ascontiguousarray(x))).numpy()
        if not np.isfinite(ref).all():
            raise NonFiniteNetwork(f"PyTorch itself gives non-finite logits at batch {b}")
        out = sess.run(None, {INPUT_NAME: np.ascontiguousarray(x)})[0]
        same = out.shape == ref.shape and bool(np.isfinite(out).all())
        checks.append(
            BatchCheck(
                batch=b,
                max_abs_diff=float(np.abs(out - ref).max()) if same else float("inf"),
                logit_scale=max(1.0, float(np.abs(ref).max())),
                mask_pixels_differ=int(((out > cut) != (ref > cut)).sum()) if same else ref.size,
                mask_pixels=int(ref.size),
            )
        )
    return checks


def to_onnx_bytes(model: torch.nn.Module, input_hw, metadata: dict) -> bytes:
    import onnx

    x = torch.rand(2, 1, *input_hw)
    buf = io.BytesIO()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        torch.onnx.export(
            for_export(model),
            (x,),
            buf,
            input_names=[INPUT_NAME],
            output_names=[OUTPUT_NAME],
            opset_version=OPSET,
            dynamic_axes={INPUT_NAME: {0: "batch"}, OUTPUT_NAME: {0: "batch"}},
            dynamo=False,
        )
    proto = onnx.load_from_string(buf.getvalue())
    onnx.checker.check_model(proto)
    del proto.metadata_props[:]
    entry = proto.metadata_props.add()
    entry.key, entry.value = METADATA_KEY, json.dumps(metadata)
    proto.producer_name = "usseg"
    return proto.SerializeToString()


def load_verify_frames(data, input_hw, n: int = 10) -> np.ndarray:
    from usseg.dataset import load_pair, open_dataset

    idx = open_dataset(data)
    if not idx.names:
        raise UsageError(f"{data}: dataset has no frames to verify the export with")
    names = idx.names[:: max(1, len(idx.names) // n)][:n]
    return np.stack([load_pair(idx, nm, tuple(input_hw))[0] for nm in names]).astype(np.float32)[:, None] / 255.0


def export_checkpoint(
    checkpoint: str | os.PathLike | Sequence[str | os.PathLike],
    out: str | os.PathLike,
    tolerance: float = TOLERANCE,
    log=print,
    verify_data: str | os.PathLike | None = None,
    mask_tolerance: float = MASK_TOLERANCE,
    mirror: bool = False,
) -> dict:
    """Export, verify and atomically write; returns the embedded metadata. Several checkpoints, or ``mirror``
    (each frame also seen flipped left-right), are one ``MeanProbability`` model."""
    paths = [Path(checkpoint)] if isinstance(checkpoint, (str, os.PathLike)) else [Path(c) for c in checkpoint]
    out = Path(out)
    if out.suffix.lower() != ".onnx":
        raise UsageError(f"--out {out}: the model file name must end in .onnx")
    if not paths or len(set(paths)) != len(paths):
        raise UsageError("--checkpoint: give at least one checkpoint, each once")
    check_file_writable(out)
    ckpts = [load_checkpoint(p) for p in paths]
    members = [model_from_checkpoint(ck, str(p)) for ck, p in zip(ckpts, paths)]
    ckpt = ckpts[0]
    if len(paths) == 1:
        source = str(paths[0])
        model: UNet | MeanProbability = MeanProbability(members, mirror=True) if mirror else members[0]
    else:
        check_members_agree(ckpts, paths)
        source, model = f"the ensemble of {', '.join(map(str, paths))}", MeanProbability(members, mirror=mirror)
    input_hw = tuple(int(v) for v in ckpt["input_hw"])
    if input_hw[0] % model.size_divisor or input_hw[1] % model.size_divisor:
        raise ExportError(f"{source}: input size {input_hw} is not divisible by {model.size_divisor}")
    meta = build_metadata(ckpt)
    if len(paths) > 1:
        meta.update(ensemble_metadata(ckpts, paths))
    meta["test_time_mirror"] = bool(mirror)
    frames = load_verify_frames(verify_data, input_hw) if verify_data else None
    data = to_onnx_bytes(model, input_hw, meta)
    try:
        checks = verify(model, data, input_hw, frames=frames, threshold=meta["threshold"])
    except NonFiniteNetwork as e:
        raise NonFiniteNetwork(
            f"{source}: {e} on the verification frames: the checkpoint is broken, not the export; "
            f"export another checkpoint"
        ) from None
    for c in checks:
        log(c.describe(meta["threshold"]))
    check_agreement(checks, out, tolerance, mask_tolerance)
    meta["verification"] = {
        "max_abs_logit_diff": {str(c.batch): c.max_abs_diff for c in checks},
        "max_rel_logit_diff": {str(c.batch): c.rel_diff for c in checks},
        "mask_pixels_differ": {str(c.batch): c.mask_pixels_differ for c in checks},
        "tolerance": tolerance,
        "tolerance_is": "max |dlogit| / max(1, max |logit|)",
        "mask_tolerance": mask_tolerance,
        "inputs": str(verify_data) if verify_data else "bmode_like_frames",
    }
    data = _restamp(data, meta)
    with writing(out, "nothing was written"):
        atomic_write_bytes(out, data)
    log(f"wrote {out} ({len(data) / 1e6:.1f} MB, opset {OPSET}, dynamic batch, preset {meta['preset']})")
    return meta


ENSEMBLE_SHARED = ("input_hw", "normalisation", "threshold")
SPACING_AGREEMENT = 0.01  # members' pixel spacings (the mean over their own training split) may differ by 1 %


def check_members_agree(ckpts: list[dict], paths: list[Path]) -> None:
    """Members of one model must see the same input and mean the same by a probability."""
    for key in ENSEMBLE_SHARED:
        values = [ck.get(key) for ck in ckpts]
        for value, path in zip(values[1:], paths[1:]):
            if value != values[0]:
                raise UsageError(
                    f"{path}: {key} {value!r} differs from {paths[0]}'s {values[0]!r}; an ensemble's checkpoints "
                    f"must share {', '.join(ENSEMBLE_SHARED)} (train them with the same data and preset)"
                )
    spacings = [ck.get("pixel_spacing_mm") for ck in ckpts]
    if any(v is None for v in spacings) and any(v is not None for v in spacings):
        raise UsageError(f"{paths[spacings.index(None)]}: has no pixel spacing where the other members have one")
    if spacings[0] is not None:
        arr = np.asarray(spacings, float)
        off = np.abs(arr / arr.mean(0) - 1).max(1)  # each member's largest relative deviation
        if off.max() > SPACING_AGREEMENT:
            worst = int(off.argmax())
            raise UsageError(
                f"{paths[worst]}: pixel spacing {spacings[worst]} mm is more than {SPACING_AGREEMENT:.0%} off the "
                f"members' mean {arr.mean(0).round(5).tolist()}; an ensemble's members must be trained on the same data"
            )


def ensemble_metadata(ckpts: list[dict], paths: list[Path]) -> dict:
    """What differs between members (the shared fields are the model's own); replaces the single-net fields."""
    hashes = {ck.get("data_manifest_hash") for ck in ckpts}
    return {
        "preset": "ensemble of " + " + ".join(str(ck.get("preset")) for ck in ckpts),
        "pixel_spacing_mm": None
        if ckpts[0].get("pixel_spacing_mm") is None
        else np.mean([ck["pixel_spacing_mm"] for ck in ckpts], axis=0).tolist(),
        "trained_steps": [ck.get("step") for ck in ckpts],
        "best_val_dice": [ck.get("best_dice") for ck in ckpts],
        "data_manifest_hash": hashes.pop() if len(hashes) == 1 else None,
        "ensemble": {
            "combine": "logit of the members' mean probability",
            "members": [
                {"checkpoint": p.name, "folder": p.parent.name, "model_config": ck["model_config"],
                 "data_manifest_hash": ck.get("data_manifest_hash"), "seed": (ck.get("config") or {}).get("seed")}
                for ck, p in zip(ckpts, paths)
            ],
        },
    }  # fmt: skip


def check_agreement(checks: list[BatchCheck], out: Path, tolerance: float, mask_tolerance: float) -> None:
    worst = max(checks, key=lambda c: c.rel_diff)
    if not worst.rel_diff <= tolerance:
        raise ExportError(
            f"{out}: not written: onnxruntime differs from PyTorch by {worst.max_abs_diff:.2e} at batch "
            f"{worst.batch}, {worst.rel_diff:.1e} of the logit scale {worst.logit_scale:.3g} > {tolerance:.0e}"
        )
    worst = max(checks, key=lambda c: c.mask_share_differ)
    if not worst.mask_share_differ <= mask_tolerance:
        raise ExportError(
            f"{out}: not written: the thresholded masks of onnxruntime and PyTorch differ in "
            f"{worst.mask_pixels_differ} of {worst.mask_pixels} pixels at batch {worst.batch} "
            f"({worst.mask_share_differ:.1e} > {mask_tolerance:.0e})"
        )


def _restamp(data: bytes, meta: dict) -> bytes:
    import onnx

    proto = onnx.load_from_string(data)
    for p in proto.metadata_props:
        if p.key == METADATA_KEY:
            p.value = json.dumps(meta)
    return proto.SerializeToString()
