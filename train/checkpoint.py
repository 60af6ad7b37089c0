"""Checkpoints: one dict of tensors and plain values, written atomically, read with weights_only=True.

Layout (``format = "usseg-checkpoint"``)::

    model        state dict (DDP "module." / compile "_orig_mod." prefixes stripped): the network
                 that validation, export and --init use (with --weight-ema, the moving average)
    train_model  only with --weight-ema: the optimiser's own weights, which --resume continues
    optimizer    Adam state       scheduler   ReduceLROnPlateau state
    epoch, step, wall_s, best_dice, loss_ema
    config       the resolved training config (dict)
    model_config UNetConfig as dict      preset   its name
    input_hw, pixel_spacing_mm, data_manifest_hash, normalisation, threshold
    torch_rng    CPU RNG state (uint8 tensor)
"""

from __future__ import annotations

import io
import os
import pickle
import zipfile
from pathlib import Path

import torch

from usseg.atomic import atomic_write_bytes
from usseg.cli_util import UsageError
from usseg.model import ModelConfigError, UNetConfig

CHECKPOINT_FORMAT = "usseg-checkpoint"


class CheckpointError(UsageError):
    """A checkpoint that cannot be read or does not belong to this run."""


def clean_state_dict(sd: dict) -> dict:
    """Strip the DDP ``module.`` and torch.compile ``_orig_mod.`` key prefixes."""
    out = {}
    for k, v in sd.items():
        for prefix in ("module.", "_orig_mod."):
            while k.startswith(prefix):
                k = k[len(prefix) :]
        out[k] = v
    return out


def save_checkpoint(path: str | os.PathLike, ckpt: dict) -> None:
    """Serialise in memory first, then temp file + rename: a kill never leaves half a file."""
    buf = io.BytesIO()
    torch.save({"format": CHECKPOINT_FORMAT, **ckpt}, buf)
    atomic_write_bytes(path, buf.getvalue())


def load_checkpoint(path: str | os.PathLike) -> dict:
    """Load with ``weights_only=True``; any problem becomes a one-line CheckpointError."""
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"{path}: no such checkpoint")
    if not zipfile.is_zipfile(path):  # torch.save writes a zip; torch.load of a text file raises KeyError
        with open(path, "rb") as f:
            truncated = f.read(4) == b"PK\x03\x04"
        raise CheckpointError(
            f"{path}: corrupt or truncated checkpoint; use another one (e.g. last.pt / best.pt)"
            if truncated
            else f"{path}: not a checkpoint (not a PyTorch zip file); give a usseg-train best.pt / last.pt"
        )
    try:
        ckpt = torch.load(path, map_location="cpu", weights_only=True)
    except (
        RuntimeError,
        EOFError,
        pickle.UnpicklingError,
        zipfile.BadZipFile,
        ValueError,
        OSError,
        AttributeError,
    ) as e:
        msg = str(e).strip().splitlines()[0][:160] if str(e).strip() else type(e).__name__
        raise CheckpointError(
            f"{path}: corrupt or truncated checkpoint ({msg}); use another one (e.g. last.pt / best.pt)"
        ) from e
    if not isinstance(ckpt, dict) or ckpt.get("format") != CHECKPOINT_FORMAT:
        raise CheckpointError(
            f"{path}: not a usseg checkpoint (no format={CHECKPOINT_FORMAT!r}); train one with usseg-train"
        )
    for key in ("model", "model_config", "input_hw"):
        if key not in ckpt:
            raise CheckpointError(f"{path}: checkpoint lacks {key!r}; it is incomplete")
    try:
        UNetConfig.from_dict(dict(ckpt["model_config"]))
    except (ModelConfigError, TypeError, ValueError) as e:
        raise CheckpointError(f"{path}: its model config cannot be built ({e})") from e
    return ckpt


def nonfinite_tensors(state_dict: dict) -> list[str]:
    """Names of the floating-point tensors that hold NaN or inf (a diverged training)."""
    return [
        k
        for k, v in state_dict.items()
        if torch.is_tensor(v) and v.is_floating_point() and not bool(v.isfinite().all())
    ]


def load_weights(model: torch.nn.Module, ckpt: dict, path: str | os.PathLike) -> None:
    """The checkpoint's weights into ``model``: weights of another network or shape, or non-finite
    ones, are a one-line CheckpointError, not a traceback or a silently broken model."""
    state = ckpt["model"]
    if not isinstance(state, dict):
        raise CheckpointError(f"{path}: its 'model' entry is not a state dict")
    try:
        model.load_state_dict(clean_state_dict(state))
    except (RuntimeError, TypeError, AttributeError) as e:
        lines = [ln.strip() for ln in str(e).splitlines() if ln.strip()]
        detail = (lines[1] if len(lines) > 1 else lines[0] if lines else type(e).__name__)[:200]
        raise CheckpointError(f"{path}: its weights do not fit the network ({detail})") from e
    bad = nonfinite_tensors(state)
    if bad:
        raise CheckpointError(
            f"{path}: {len(bad)} weight tensors hold NaN or inf (first {bad[0]}), a diverged training; use another checkpoint"
        )
