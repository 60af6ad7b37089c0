"""The training loop of the paper (Section V-B), resumable and DDP-ready.

* Adam, lr 1e-3, batch 10, dice loss (Eq. 1) or dice + BCE.
* The paper's learning-rate rule: divide by ten when the loss changes by less
  than 1e-4 for ten steps. Implemented as ``ReduceLROnPlateau(mode="min",
  threshold=1e-4, threshold_mode="abs", patience=10, factor=0.1)`` stepped on
  the mean training loss of each window of ``plateau_window`` iterations
  (default 25, all-reduced over DDP ranks): a "step" of the rule is one such
  window. Stepped per iteration the rule fires almost at once: the loss of a
  batch of ten fluctuates by ~1e-2, so a new minimum by 1e-4 is rare and the
  lr fell to 1e-5 within 150 iterations in a measured run. ``plateau_window=1``
  gives the literal per-iteration rule. Its state is in every checkpoint.
* Validation (loss and Dice at threshold 0.5 on the held-out group split)
  every ``val_every`` steps or at the end of every epoch; ``last.pt`` after
  each validation, ``best.pt`` when the validation Dice improves.
* ``--resume`` restores model, optimizer, scheduler, AMP scaler, epoch and the
  position inside the epoch (the sample order is a seeded function of
  (seed, epoch)), so a killed run continues where its last checkpoint stopped;
  ``log.csv`` is cut back to that checkpoint, so a replayed step never gets a
  second row.
* ``--weight-ema D``: an exponential moving average of the weights is the delivered
  model (validated, saved as ``model``); the optimiser's weights ride along as
  ``train_model`` for --resume and are trained exactly as without the option.
* A non-finite training loss, validation loss or weight stops the run with one
  line naming the step; the last good checkpoint stays, NaN is never saved.
* DDP through torchrun: NCCL on GPU, gloo on CPU.

:class:`Trainer` is the run as hook methods over a :class:`TrainState` (the
loop's counters, checkpointed with the weights), after nnU-Net's
``nnUNetTrainer`` without its size: ``build`` (data, model, optimisation, run
files: every input is checked before the first file is written),
``train_step``, ``validate``, ``checkpoint`` (log row, best.pt, last.pt) and
``budget_progress``; ``fit`` is the loop.
"""

from __future__ import annotations

import copy
import csv
import io
import math
import os
import sys
import time
from dataclasses import asdict, dataclass, fields
from datetime import timedelta
from pathlib import Path

import numpy as np
import torch
from torch.utils.data import DataLoader
from tqdm import tqdm

from usseg.atomic import atomic_write_bytes, atomic_write_json, atomic_write_text
from usseg.cli_util import UsageError
from usseg.errors import UssegError
from usseg.losses import LOSSES, get_loss
from usseg.metrics import batch_dice
from usseg.model import PRESETS, ModelConfigError, UNet, UNetConfig, preset_config
from usseg.outputs import check_folder_writable, writing

from .augment import AugmentConfig, UltrasoundAugment, preview_sheet
from .checkpoint import clean_state_dict, load_checkpoint, load_weights, nonfinite_tensors, save_checkpoint
from .data import (
    AugmentedFrames,
    EpochSampler,
    FrameStore,
    load_frames,
    load_split,
    make_split,
    manifest_hash,
    open_all,
    save_split,
    seed_everything,
    spacing_at_network,
)

# Fields that may change between a run and its --resume (run length, logistics).
RESUMABLE_CHANGES = {
    "out",
    "epochs",
    "max_steps",
    "max_minutes",
    "workers",
    "val_every",
    "keep_every",
    "device",
    "progress",
}
# What a stored config that predates an option stands for, where that is not the option's
# default: runs before --final-decay (default 0.2) had no final decay.
LEGACY_VALUES = {"final_decay": 0.0}
SPLITS = ("group", "frame", "dataset")
DEVICES = ("auto", "cpu", "cuda")
LOG_COLUMNS = ["step", "epoch", "wall_s", "lr", "train_loss", "train_loss_ema", "val_loss", "val_dice"]
SNAPSHOTS = "snapshots"  # --keep-every's folder in a run
TRAINING_STATE = ("train_model", "optimizer", "scheduler", "scaler", "torch_rng")  # what a snapshot leaves out
RUN_FILES = ("last.pt", "best.pt", "config.json", "split.json", "log.csv", "loss.png", "augment_preview.png")


class ConfigError(UsageError):
    """A training option out of range; ``fields`` names the TrainConfig field(s) at fault."""

    def __init__(self, names: tuple[str, ...], value: object, rule: str):
        super().__init__(f"{'/'.join(names)} {value!r}: {rule}")
        self.fields, self.value, self.rule = names, value, rule


class TrainingDiverged(UssegError):
    """The loss or the weights stopped being finite; nothing non-finite was saved."""


@dataclass(frozen=True)
class TrainConfig:
    data: tuple[str, ...]
    out: str
    preset: str = "realtime"  # or "from-init": the --init checkpoint's network
    base_channels: int | None = None
    input_hw: tuple[int, int] = (256, 256)
    batch_size: int = 10
    lr: float = 1e-3
    plateau_threshold: float = 1e-4
    plateau_patience: int = 10
    lr_factor: float = 0.1
    min_lr: float = 1e-6
    loss_ema_beta: float = 0.9  # smoothing of the displayed / logged training loss
    plateau_window: int = 25  # iterations per step of the lr plateau rule
    # lr / 10 for the last fraction of a step / time / epoch budget (0: never);
    # the plateau rule rarely fires within a short budget, and a constant 1e-3
    # leaves the validation Dice bouncing by +-0.02 at the end.
    final_decay: float = 0.2
    # decay of an exponential moving average of the weights (0: off). With it on, the checkpoints'
    # ``model`` (what validation, export and --init use) is the average and ``train_model`` the
    # optimiser's weights (what --resume continues). On the same simulation-only trainings the average
    # scored -0.002 to +0.113 mean Dice on the real recordings (README, zero-shot).
    weight_ema: float = 0.0
    loss: str = "dice"
    dice_smooth: float = 1.0
    epochs: int = 0  # 0: no epoch limit
    max_steps: int = 0  # 0: no step limit
    max_minutes: float = 0.0  # 0: no time limit
    val_every: int = 0  # 0: validate at the end of every epoch
    # also keep the delivered model of each checkpoint whose step is a multiple of this, as
    # snapshots/stepNNNNNN.pt (model only): on simulation-only runs one real recording's Dice moves by up to
    # 0.47 between checkpoints 100 steps apart (README, zero-shot), which only such snapshots show. 0: off
    keep_every: int = 0
    val_fraction: float = 0.1
    split: str = "group"
    holdout: tuple[str, ...] = ()
    seed: int = 0
    augment: bool = True
    # geometric augmentation: with few recordings the vessel sits at a few places and sizes,
    # and a net trained on them learns that position as a cue (see README, carotid)
    p_affine: float = 0.4
    affine_translate: float = 0.06
    affine_scale: tuple[float, float] = (0.9, 1.1)
    workers: int = 0
    amp: bool = True  # only used on CUDA
    device: str = "auto"
    init: str | None = None
    threshold: float = 0.5
    progress: bool = True

    def to_dict(self) -> dict:
        d = asdict(self)
        d["data"], d["input_hw"], d["holdout"] = list(self.data), list(self.input_hw), list(self.holdout)
        d["affine_scale"] = list(self.affine_scale)
        return d

    @classmethod
    def from_dict(cls, d: dict) -> TrainConfig:
        d = {k: v for k, v in d.items() if k in {f.name for f in fields(cls)}}
        d["data"], d["input_hw"], d["holdout"] = tuple(d["data"]), tuple(d["input_hw"]), tuple(d.get("holdout", ()))
        if "affine_scale" in d:
            d["affine_scale"] = tuple(d["affine_scale"])
        return cls(**d)

    def validate(self) -> TrainConfig:
        """Every value in range (before anything is read or written); raises ConfigError."""
        for name, ok, rule in self._rules():
            if not ok:
                raise ConfigError((name,), getattr(self, name), rule)
        if not (self.epochs or self.max_steps or self.max_minutes):
            raise ConfigError(("epochs", "max_steps", "max_minutes"), 0, "give a run length (0 means no limit)")
        return self

    def _rules(self) -> list[tuple[str, bool, str]]:
        finite, (lo, hi) = math.isfinite, self.affine_scale
        return [
            ("preset", self.preset in PRESETS or (self.preset == "from-init" and bool(self.init)), "unknown preset"),
            ("base_channels", self.base_channels is None or self.base_channels >= 2, "must be >= 2"),
            ("input_hw", len(self.input_hw) == 2 and min(self.input_hw) >= 1, "must be two sizes >= 1"),
            ("batch_size", self.batch_size >= 1, "must be >= 1"),
            ("lr", finite(self.lr) and self.lr > 0, "must be a finite number > 0"),
            ("plateau_threshold", finite(self.plateau_threshold) and self.plateau_threshold >= 0, "must be >= 0"),
            ("plateau_patience", self.plateau_patience >= 0, "must be >= 0"),
            ("lr_factor", 0 < self.lr_factor < 1, "must be within (0, 1)"),
            ("min_lr", finite(self.min_lr) and self.min_lr >= 0, "must be a finite number >= 0"),
            ("loss_ema_beta", 0 <= self.loss_ema_beta < 1, "must be within [0, 1)"),
            ("plateau_window", self.plateau_window >= 1, "must be >= 1"),
            ("final_decay", 0 <= self.final_decay < 1, "must be within [0, 1)"),
            ("weight_ema", 0 <= self.weight_ema < 1, "must be within [0, 1) (0: off), e.g. 0.995"),
            ("loss", self.loss in LOSSES, f"must be one of {', '.join(LOSSES)}"),
            ("dice_smooth", finite(self.dice_smooth) and self.dice_smooth > 0, "must be a finite number > 0"),
            ("epochs", self.epochs >= 0, "must be >= 0 (0: no limit)"),
            ("max_steps", self.max_steps >= 0, "must be >= 0 (0: no limit)"),
            (
                "max_minutes",
                finite(self.max_minutes) and self.max_minutes >= 0,
                "must be finite and >= 0 (0: no limit)",
            ),
            ("val_every", self.val_every >= 0, "must be >= 0 (0: at the end of every epoch)"),
            (
                "keep_every",
                self.keep_every == 0
                or (self.keep_every >= 1 and self.val_every and self.keep_every % self.val_every == 0),
                "must be 0 (off) or a multiple of --val-every (snapshots are taken at checkpoints)",
            ),
            ("val_fraction", 0 < self.val_fraction < 1, "must be within (0, 1)"),
            ("split", self.split in SPLITS, f"must be one of {', '.join(SPLITS)}"),
            ("seed", self.seed >= 0, "must be >= 0"),
            ("p_affine", 0 <= self.p_affine <= 1, "must be within [0, 1]"),
            ("affine_translate", 0 <= self.affine_translate < 0.5, "must be within [0, 0.5)"),
            ("affine_scale", 0 < lo <= hi and finite(hi), "must be 0 < LO <= HI"),
            ("workers", self.workers >= 0, "must be >= 0"),
            ("device", self.device in DEVICES, f"must be one of {', '.join(DEVICES)}"),
            ("threshold", 0 < self.threshold < 1, "must be within (0, 1)"),
        ]


DEFAULTS = TrainConfig(data=(), out="")


def with_defaults(config: dict) -> dict:
    """A stored config with the keys its run predates at the values that run had (older runs still resume)."""
    return {**DEFAULTS.to_dict(), **LEGACY_VALUES, **config}


def config_differences(a: dict, b: dict) -> list[str]:
    a, b = with_defaults(a), with_defaults(b)
    keys = (set(a) | set(b)) - RESUMABLE_CHANGES
    return sorted(k for k in keys if a.get(k) != b.get(k))


@dataclass
class TrainState:
    """The loop's counters: stored flat in every checkpoint, restored by --resume."""

    epoch: int = 0
    step: int = 0
    batch_in_epoch: int = 0
    wall_s: float = 0.0
    best_dice: float = -1.0
    loss_ema: float | None = None
    window_sum: float = 0.0  # the plateau rule's current window: loss sum and count
    window_n: int = 0
    final_decayed: bool = False
    final_decay_factor: float | None = None  # lr factor the final decay applied (None: lr_factor)

    @classmethod
    def from_checkpoint(cls, ckpt: dict) -> TrainState:
        return cls(**{f.name: ckpt[f.name] for f in fields(cls) if f.name in ckpt})


@dataclass
class DistInfo:
    rank: int = 0
    world: int = 1
    local_rank: int = 0

    @property
    def main(self) -> bool:
        return self.rank == 0


@dataclass
class RunParts:
    """What ``build`` makes for a run; rebuilt, not stored, on --resume."""

    device: torch.device
    model: UNet
    net: torch.nn.Module  # the model, or its DDP wrapper
    ema: UNet | None  # the moving average of the model's weights (TrainConfig.weight_ema), or None
    opt: torch.optim.Optimizer
    sched: torch.optim.lr_scheduler.ReduceLROnPlateau
    scaler: torch.amp.GradScaler
    use_amp: bool
    train_ds: AugmentedFrames
    val_store: FrameStore | None
    per_epoch: int  # batches per epoch and rank
    meta: dict  # what every checkpoint carries besides weights and counters

    @property
    def delivered(self) -> UNet:
        """The network that is validated and saved as ``model``: the weight average when there is one."""
        return self.ema if self.ema is not None else self.model


def init_distributed(device_type: str) -> DistInfo:
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world <= 1:
        return DistInfo()
    import torch.distributed as dist

    backend = "nccl" if device_type == "cuda" else "gloo"
    dist.init_process_group(backend=backend, timeout=timedelta(minutes=10))
    return DistInfo(dist.get_rank(), dist.get_world_size(), int(os.environ.get("LOCAL_RANK", "0")))


def device_type_for(name: str) -> str:
    """'cuda' or 'cpu' for --device auto|cpu|cuda: the one place that asks for CUDA."""
    cuda = name in ("auto", "cuda") and torch.cuda.is_available()
    if name == "cuda" and not cuda:
        raise UsageError("--device cuda but no CUDA device is available")
    return "cuda" if cuda else "cpu"


def resolve_model_config(
    cfg: TrainConfig, init_ckpt: dict | None, resume_ckpt: dict | None = None
) -> tuple[str, UNetConfig]:
    """The run's network: the one it resumes, else the preset, which an --init checkpoint must fit."""
    if resume_ckpt is not None:
        return resume_ckpt.get("preset") or "custom", UNetConfig.from_dict(dict(resume_ckpt["model_config"]))
    try:
        mcfg = None if cfg.preset == "from-init" else preset_config(cfg.preset, base_channels=cfg.base_channels)
    except ModelConfigError as e:
        raise UsageError(f"--preset {cfg.preset} / --base-channels {cfg.base_channels}: {e}") from e
    if init_ckpt is None:
        assert mcfg is not None
        return cfg.preset, mcfg
    init_cfg = UNetConfig.from_dict(dict(init_ckpt["model_config"]))
    init_name = init_ckpt.get("preset") or "custom"
    if mcfg is None and cfg.base_channels not in (None, init_cfg.base_channels):
        raise UsageError(
            f"{cfg.init}: --base-channels {cfg.base_channels} cannot change the network of the --init checkpoint "
            f"({init_name}, base {init_cfg.base_channels}); drop --base-channels to fine-tune it"
        )
    if mcfg is not None and mcfg != init_cfg:
        raise UsageError(
            f"{cfg.init}: its model ({init_name}, base {init_cfg.base_channels}) differs from --preset {cfg.preset}"
            f"{f' --base-channels {cfg.base_channels}' if cfg.base_channels else ''}; "
            f"use --preset from-init (the default with --init) to fine-tune it"
        )
    return (init_name, init_cfg) if mcfg is None else (cfg.preset, mcfg)


def check_input_size(input_hw: tuple[int, int], mcfg: UNetConfig, preset: str) -> None:
    divisor = 2**mcfg.depth * mcfg.input_stride
    if input_hw[0] % divisor or input_hw[1] % divisor:
        raise UsageError(
            f"--input-size {input_hw[0]}x{input_hw[1]}: must be divisible by {divisor} for preset {preset}"
        )


class Trainer:
    """One training run; subclass and override a hook to change one part of it."""

    def __init__(self, cfg: TrainConfig, resume: bool = False, log=print):
        self.cfg, self.resume, self.log = cfg.validate(), resume, log
        self.out = Path(cfg.out)
        self.state = TrainState()
        self.di = DistInfo()
        self._parts: RunParts | None = None
        self._losses_since_log: list[float] = []
        self._last_val_step = -1
        self._saved_step: int | None = None  # step of the newest last.pt
        self._log_rows: list[list[str]] = []
        self._t_start = 0.0
        self._pbar: tqdm | None = None
        self._writer = None
        self._ema_pairs: list[tuple[torch.Tensor, torch.Tensor]] = []

    @property
    def parts(self) -> RunParts:
        assert self._parts is not None, "build() first"
        return self._parts

    def run(self) -> dict:
        device_type = device_type_for(self.cfg.device)
        resume_ckpt = self._prepare_run_dir()
        init_ckpt = load_checkpoint(self.cfg.init) if self.cfg.init and resume_ckpt is None else None
        self.di = init_distributed(device_type)
        try:
            self._parts = self.build(device_type, resume_ckpt, init_ckpt)
            return self.fit()
        finally:
            if self.di.world > 1:
                import torch.distributed as dist

                dist.destroy_process_group()

    # ---------------------------------------------------------------- build
    def _prepare_run_dir(self) -> dict | None:
        """Checks before anything is written; returns the checkpoint to resume from."""
        check_folder_writable(self.out)
        last = self.out / "last.pt"
        if self.resume:
            if not last.is_file():
                raise UsageError(f"{last}: nothing to resume (no last.pt); drop --resume to start a new run")
            ckpt = load_checkpoint(last)
            old, new = with_defaults(ckpt.get("config", {})), self.cfg.to_dict()
            diffs = config_differences(old, new)
            if diffs:
                shown = ", ".join(f"{k}: {old.get(k)!r} -> {new.get(k)!r}" for k in diffs[:4])
                raise UsageError(
                    f"{last}: --resume with a different config ({shown}); use the original options or a new --out"
                )
            return ckpt
        if last.exists() or (self.out / "best.pt").exists():
            raise UsageError(
                f"{self.out}: already holds a run (last.pt/best.pt); use --resume to continue or a new --out"
            )
        return None

    def build(self, device_type: str, resume_ckpt: dict | None, init_ckpt: dict | None) -> RunParts:
        """Data, network and optimisation; every input is checked before the run folder gets a file."""
        cfg, di = self.cfg, self.di
        device = self._device(device_type)
        seed_everything(cfg.seed, di.rank)
        preset, mcfg = resolve_model_config(cfg, init_ckpt, resume_ckpt)
        check_input_size(cfg.input_hw, mcfg, preset)
        indices = open_all(cfg.data)
        split = self._split(indices, resume_ckpt is not None)
        train_items = [tuple(x) for x in split["train"]]
        val_items = [tuple(x) for x in split["val"]]
        per_epoch = self._batches_per_epoch(len(train_items))
        data_hash = manifest_hash(indices, split)
        if di.main:
            self.log(
                f"run {self.out}: preset {preset} ({mcfg.channels()} channels), "
                f"{len(train_items)} train / {len(val_items)} val frames "
                f"(split by {cfg.split}, val groups {len(split.get('val_groups', []))}), device {device}, world {di.world}"
            )
        train_store, val_store = self._load_frames(indices, train_items, val_items)
        model = UNet(mcfg).to(device)
        if init_ckpt is not None:
            load_weights(model, init_ckpt, cfg.init or "--init")
        opt, sched, scaler, use_amp = self._optimisation(model, device)
        if resume_ckpt is not None:
            self._restore(resume_ckpt, model, opt, sched, scaler if use_amp else None)
        meta = {
            "preset": preset,
            "model_config": mcfg.to_dict(),
            "input_hw": list(cfg.input_hw),
            "pixel_spacing_mm": spacing_at_network(indices, train_items, cfg.input_hw),
            "data_manifest_hash": data_hash,
            "threshold": cfg.threshold,
            "normalisation": {"scale": 1.0 / 255.0, "offset": 0.0},
            "config": cfg.to_dict(),
        }
        aug_cfg = AugmentConfig(p_affine=cfg.p_affine, max_translate=cfg.affine_translate, scale_range=cfg.affine_scale)
        if di.main:
            self._write_run_files(split, meta, train_store, aug_cfg)
        augment = UltrasoundAugment(aug_cfg, seed=cfg.seed) if cfg.augment else None
        net: torch.nn.Module = model
        if di.world > 1:
            net = torch.nn.parallel.DistributedDataParallel(
                model, device_ids=[device.index] if device.type == "cuda" else None
            )
        train_ds = AugmentedFrames(train_store, augment)
        ema = self._weight_average(model, resume_ckpt)
        # (average, weight) tensor pairs, made once: state_dict tensors share the modules' storage
        if ema is not None:
            self._ema_pairs = list(zip(ema.state_dict().values(), model.state_dict().values(), strict=True))
        return RunParts(device, model, net, ema, opt, sched, scaler, use_amp, train_ds, val_store, per_epoch, meta)

    def _weight_average(self, model: UNet, resume_ckpt: dict | None) -> UNet | None:
        """The moving average of the weights: a copy of the starting model, or the one being resumed."""
        if not self.cfg.weight_ema:
            return None
        ema = copy.deepcopy(model).eval()
        if resume_ckpt is not None and "train_model" in resume_ckpt:
            load_weights(ema, resume_ckpt, self.out / "last.pt")
        for q in ema.parameters():
            q.requires_grad_(False)
        return ema

    def _device(self, device_type: str) -> torch.device:
        if device_type == "cuda":
            device = torch.device("cuda", self.di.local_rank)
            torch.cuda.set_device(device)
            return device
        if self.di.world > 1:
            torch.set_num_threads(max(1, (os.cpu_count() or 2) // self.di.world))
        return torch.device("cpu")

    def _split(self, indices, resuming: bool) -> dict:
        path = self.out / "split.json"
        if resuming and path.is_file():
            return load_split(path)
        cfg = self.cfg
        return make_split(indices, cfg.split, cfg.val_fraction, cfg.seed, cfg.holdout)

    def _batches_per_epoch(self, n_train: int) -> int:
        batch, world = self.cfg.batch_size, self.di.world
        if n_train < batch * world:
            per_rank = n_train // world
            fix = f"lower --batch-size to {per_rank} or add frames" if per_rank else "use fewer processes"
            raise UsageError(
                f"{n_train} training frames are fewer than one batch "
                f"({batch}{f' per process x {world}' if world > 1 else ''}); {fix}"
            )
        return n_train // (batch * world) if world > 1 else -(-n_train // batch)

    def _load_frames(self, indices, train_items, val_items) -> tuple[FrameStore, FrameStore | None]:
        show, hw = self.cfg.progress and self.di.main, self.cfg.input_hw
        train_store = load_frames(indices, train_items, hw, "loading train", show)
        val_store = load_frames(indices, val_items, hw, "loading val", show) if val_items else None
        if not train_store.masks.any():
            roots = ", ".join(str(idx.root) for idx in indices)
            raise UsageError(f"{roots}: no vessel in any training mask (all masks empty); check the masks/ folder")
        return train_store, val_store

    def _optimisation(self, model: UNet, device: torch.device):
        cfg = self.cfg
        opt = torch.optim.Adam(model.parameters(), lr=cfg.lr)
        sched = torch.optim.lr_scheduler.ReduceLROnPlateau(
            opt,
            mode="min",
            factor=cfg.lr_factor,
            patience=cfg.plateau_patience,
            threshold=cfg.plateau_threshold,
            threshold_mode="abs",
            min_lr=cfg.min_lr,
        )
        use_amp = cfg.amp and device.type == "cuda"
        return opt, sched, torch.amp.GradScaler("cuda", enabled=use_amp), use_amp

    def _restore(self, ckpt: dict, model, opt, sched, scaler) -> None:
        trained = {**ckpt, "model": ckpt["train_model"]} if "train_model" in ckpt else ckpt
        load_weights(model, trained, self.out / "last.pt")
        opt.load_state_dict(ckpt["optimizer"])
        sched.load_state_dict(ckpt["scheduler"])
        if scaler is not None and ckpt.get("scaler"):
            scaler.load_state_dict(ckpt["scaler"])
        self.state = TrainState.from_checkpoint(ckpt)
        self._saved_step = self.state.step
        if "torch_rng" in ckpt:
            torch.set_rng_state(ckpt["torch_rng"])
        if self.di.main:
            s = self.state
            self.log(f"resumed at step {s.step} (epoch {s.epoch}, batch {s.batch_in_epoch})")

    def _write_run_files(self, split: dict, meta: dict, train_store: FrameStore, aug_cfg: AugmentConfig) -> None:
        """The run folder after every check has passed: leftovers of a killed run go, the log is cut
        back to the checkpoint being resumed; a new run also gets split, config and augmentation preview."""
        self.out.mkdir(parents=True, exist_ok=True)
        for name in RUN_FILES:  # temporary files of a write that a kill interrupted
            for tmp in self.out.glob(f".{name}.*.tmp"):
                tmp.unlink(missing_ok=True)
        if self.resume:
            self._log_rows = read_log_rows(self.out / "log.csv", up_to_step=self.state.step)
        else:
            with writing(self.out / "split.json"):
                save_split(self.out / "split.json", split)
            config = {**meta["config"], "resolved_preset": meta["preset"], "model_config": meta["model_config"]}
            with writing(self.out / "config.json"):
                atomic_write_json(
                    self.out / "config.json", {**config, "data_manifest_hash": meta["data_manifest_hash"]}
                )
            if self.cfg.augment:
                images = train_store.images
                picks = np.linspace(0, len(images) - 1, min(4, len(images))).astype(int)
                with writing(self.out / "augment_preview.png"):
                    pairs = [(images[k], train_store.masks[k]) for k in picks]
                    preview_sheet(pairs, self.out / "augment_preview.png", aug_cfg, seed=self.cfg.seed)
        self._write_log()

    # ---------------------------------------------------------------- the loop
    def fit(self) -> dict:
        """Epochs of train_step, validate + checkpoint on schedule, until the budget is used."""
        cfg, s = self.cfg, self.state
        self._writer = self._open_tensorboard()
        self._t_start = time.perf_counter() - float(s.wall_s)
        self._last_val_step = s.step if self.resume else -1
        self._resume_final_decay()
        show = cfg.progress and self.di.main
        self._pbar = tqdm(
            total=cfg.max_steps or None, initial=s.step, disable=not show, mininterval=2, desc="train",
            dynamic_ncols=True, file=sys.stderr,
        )  # fmt: skip
        self.parts.net.train()
        try:
            while not (cfg.epochs and s.epoch >= cfg.epochs):
                if self.train_epoch():
                    break
            if self._last_val_step != s.step:
                self.checkpoint(*self.validate())
        finally:
            self._pbar.close()
            if self._writer is not None:
                self._writer.close()
        if self.di.main:
            with writing(self.out / "loss.png", "the checkpoints are complete"):
                plot_run(self.out)
        return {"step": s.step, "epoch": s.epoch, "best_dice": s.best_dice, "wall_s": s.wall_s, "out": str(self.out)}

    def train_epoch(self) -> bool:
        """The rest of the current epoch; True when the budget ran out inside it."""
        cfg, s, p, di = self.cfg, self.state, self.parts, self.di
        p.train_ds.set_epoch(s.epoch)
        sampler = EpochSampler(len(p.train_ds), cfg.seed, s.epoch, di.rank, di.world, cfg.batch_size, s.batch_in_epoch)
        loader = DataLoader(
            p.train_ds,
            batch_size=cfg.batch_size,
            sampler=sampler,
            num_workers=cfg.workers,
            drop_last=di.world > 1,
            pin_memory=p.device.type == "cuda",
            persistent_workers=False,
        )
        for x, y in loader:
            if self.train_step(x, y):
                self.checkpoint(*self.validate())
                return True
            if cfg.val_every and s.step % cfg.val_every == 0:
                self.checkpoint(*self.validate())
        s.epoch += 1
        s.batch_in_epoch = 0
        if not cfg.val_every:
            self.checkpoint(*self.validate())
        return False

    def train_step(self, x: torch.Tensor, y: torch.Tensor) -> bool:
        """One optimiser step and the lr rules; True when the budget is used up."""
        cfg, s, p = self.cfg, self.state, self.parts
        x, y = x.to(p.device, non_blocking=True), y.to(p.device, non_blocking=True)
        p.opt.zero_grad(set_to_none=True)
        with torch.autocast("cuda", enabled=p.use_amp):
            logits = p.net(x)
        loss = self.loss(logits, y)
        p.scaler.scale(loss).backward()
        p.scaler.step(p.opt)
        p.scaler.update()
        s.step += 1
        if p.ema is not None:
            self._update_weight_average(s.step)
        s.batch_in_epoch += 1
        elapsed_min = (time.perf_counter() - self._t_start) / 60
        out_of_time = 1.0 if (cfg.max_minutes and elapsed_min >= cfg.max_minutes) else 0.0
        in_decay = 1.0 if self.budget_progress(elapsed_min) >= 1.0 - cfg.final_decay else 0.0
        loss_avg, stop_any, decay_any = self._all_mean([float(loss.detach()), out_of_time, in_decay])
        if not math.isfinite(loss_avg):
            raise self._diverged(f"the training loss is {loss_avg}")
        if cfg.final_decay > 0 and decay_any > 0 and not s.final_decayed:
            self._start_final_decay()
        self._track_loss(loss_avg)
        return bool(cfg.max_steps and s.step >= cfg.max_steps) or stop_any > 0

    def _update_weight_average(self, step: int) -> None:
        """ema <- d * ema + (1 - d) * weights, d ramped up over the first steps (an average of a few
        early steps, not of the initial weights)."""
        d = min(self.cfg.weight_ema, (1 + step) / (10 + step))
        with torch.no_grad():
            for a, w in self._ema_pairs:
                if a.is_floating_point():
                    a.lerp_(w, 1 - d)
                else:
                    a.copy_(w)

    def loss(self, logits: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
        return get_loss(self.cfg.loss)(logits, y, smooth=self.cfg.dice_smooth)

    def validate(self) -> tuple[float, float]:
        """(loss, Dice at the threshold) over the validation frames, averaged over ranks; NaN without any."""
        p, di = self.parts, self.di
        vs = p.val_store
        if vs is None or len(vs.images) == 0:
            return float("nan"), float("nan")
        p.net.eval()
        idx = np.arange(di.rank, len(vs.images), di.world)
        loss_sum, dice_sum, n = 0.0, 0.0, 0
        with torch.no_grad():
            for start in range(0, len(idx), 20):
                k = idx[start : start + 20]
                x = torch.from_numpy(vs.images[k].astype(np.float32) / 255.0)[:, None].to(p.device)
                y = torch.from_numpy(vs.masks[k].astype(np.float32))[:, None].to(p.device)
                with torch.autocast("cuda", enabled=p.use_amp):
                    logits = p.delivered(x)
                loss_sum += float(self.loss(logits, y)) * len(k)
                pred = (torch.sigmoid(logits.float()) > self.cfg.threshold).cpu().numpy()[:, 0]
                dice_sum += float(batch_dice(pred, vs.masks[k]).sum())
                n += len(k)
        p.net.train()
        tot = torch.tensor([loss_sum, dice_sum, n], dtype=torch.float64, device=p.device)
        if di.world > 1:
            import torch.distributed as dist

            dist.all_reduce(tot)
        return float(tot[0] / tot[2]), float(tot[1] / tot[2])

    def checkpoint(self, val_loss: float, val_dice: float) -> None:
        """A log row, best.pt when the Dice improved, last.pt; a non-finite network stops the run instead."""
        s, p = self.state, self.parts
        s.wall_s = time.perf_counter() - self._t_start
        train_loss = float(np.mean(self._losses_since_log)) if self._losses_since_log else float("nan")
        self._losses_since_log, self._last_val_step = [], s.step
        delivered = p.delivered.state_dict()
        bad = nonfinite_tensors(delivered) + (nonfinite_tensors(p.model.state_dict()) if p.ema is not None else [])
        if bad:
            raise self._diverged(f"{len(bad)} weight tensors hold NaN or inf (first {bad[0]})")
        if not math.isfinite(val_loss) and p.val_store is not None and len(p.val_store.images):
            raise self._diverged(f"the validation loss is {val_loss}")
        if not self.di.main:
            return
        lr = p.opt.param_groups[0]["lr"]
        self._log_row(train_loss, val_loss, val_dice, lr)
        improved = not np.isnan(val_dice) and val_dice > s.best_dice
        if improved:
            s.best_dice = val_dice
        trained = {"train_model": clean_state_dict(p.model.state_dict())} if p.ema is not None else {}
        ckpt = {
            "model": clean_state_dict(delivered),
            **trained,
            "optimizer": p.opt.state_dict(),
            "scheduler": p.sched.state_dict(),
            "scaler": p.scaler.state_dict() if p.use_amp else {},
            **asdict(s),
            "torch_rng": torch.get_rng_state(),
            **p.meta,
        }
        if improved or not (self.out / "best.pt").exists():
            self._save(self.out / "best.pt", ckpt)
        self._save(self.out / "last.pt", ckpt)
        self._saved_step = s.step
        if self.cfg.keep_every and s.step % self.cfg.keep_every == 0:
            (self.out / SNAPSHOTS).mkdir(exist_ok=True)
            self._save(snapshot_path(self.out, s.step), {k: v for k, v in ckpt.items() if k not in TRAINING_STATE})
        self.log(
            f"step {s.step:6d} epoch {s.epoch:3d} {s.wall_s:7.1f}s lr {lr:.1e} "
            f"train {train_loss:.4f} val {val_loss:.4f} dice {val_dice:.4f}{' *' if improved else ''}"
        )

    def budget_progress(self, elapsed_min: float) -> float:
        """Share of the run's budget used (the largest of steps, minutes, epochs)."""
        cfg, s = self.cfg, self.state
        p = 0.0
        if cfg.max_steps:
            p = max(p, s.step / cfg.max_steps)
        if cfg.max_minutes:
            p = max(p, elapsed_min / cfg.max_minutes)
        if cfg.epochs:
            p = max(p, (s.epoch + s.batch_in_epoch / self.parts.per_epoch) / cfg.epochs)
        return p

    # ---------------------------------------------------------------- helpers of the hooks
    def _track_loss(self, loss_avg: float) -> None:
        """Logged mean and EMA of the training loss; the plateau rule on windows of it."""
        cfg, s, p = self.cfg, self.state, self.parts
        self._losses_since_log.append(loss_avg)
        ema = s.loss_ema
        s.loss_ema = loss_avg if ema is None else cfg.loss_ema_beta * ema + (1 - cfg.loss_ema_beta) * loss_avg
        s.window_sum += loss_avg
        s.window_n += 1
        if s.window_n >= cfg.plateau_window:
            p.sched.step(s.window_sum / s.window_n)
            s.window_sum, s.window_n = 0.0, 0
        if self._pbar is not None:
            self._pbar.update(1)
            self._pbar.set_postfix(loss=f"{s.loss_ema:.4f}", lr=f"{p.opt.param_groups[0]['lr']:.0e}", refresh=False)

    def _start_final_decay(self) -> None:
        """lr x lr_factor for the rest of the budget, never below min_lr and never upwards."""
        cfg, s, opt = self.cfg, self.state, self.parts.opt
        s.final_decayed, s.final_decay_factor = True, 1.0
        for g in opt.param_groups:
            new = max(g["lr"] * cfg.lr_factor, cfg.min_lr)
            if new < g["lr"]:
                s.final_decay_factor = cfg.lr_factor if new == g["lr"] * cfg.lr_factor else new / g["lr"]
                g["lr"] = new
        if self.di.main:
            lr = opt.param_groups[0]["lr"]
            self.log(f"step {s.step}: last {cfg.final_decay:.0%} of the budget, lr -> {lr:.1e}")

    def _resume_final_decay(self) -> None:
        """Resumed with a larger budget: the final decay belongs to the end of the new one."""
        s = self.state
        if s.final_decayed and self.budget_progress(s.wall_s / 60) < 1.0 - self.cfg.final_decay:
            factor = s.final_decay_factor or self.cfg.lr_factor
            for g in self.parts.opt.param_groups:
                g["lr"] = g["lr"] / factor
            s.final_decayed, s.final_decay_factor = False, None

    def _all_mean(self, values: list[float]) -> list[float]:
        t = torch.tensor(values, dtype=torch.float64, device=self.parts.device)
        if self.di.world > 1:
            import torch.distributed as dist

            dist.all_reduce(t)
            t /= self.di.world
        return t.tolist()

    def _diverged(self, what: str) -> TrainingDiverged:
        last = self.out / "last.pt"
        kept = (
            f"{last} (step {self._saved_step}) is the last good checkpoint"
            if self._saved_step is not None
            else "no checkpoint was written"
        )
        return TrainingDiverged(
            f"step {self.state.step}: {what}; training stopped, {kept}; lower --lr ({self.cfg.lr:g})"
        )

    def _save(self, path: Path, ckpt: dict) -> None:
        kept = f"{self.out / 'last.pt'} (step {self._saved_step}) is intact; " if self._saved_step is not None else ""
        with writing(path, f"training stopped at step {self.state.step}; {kept}free space, then --resume"):
            save_checkpoint(path, ckpt)

    def _log_row(self, train_loss: float, val_loss: float, val_dice: float, lr: float) -> None:
        s = self.state
        self._log_rows.append(
            [
                str(s.step),
                str(s.epoch),
                f"{s.wall_s:.2f}",
                f"{lr:.3g}",
                f"{train_loss:.5f}",
                f"{s.loss_ema or float('nan'):.5f}",
                f"{val_loss:.5f}",
                f"{val_dice:.5f}",
            ]
        )
        self._write_log()
        if self._writer is not None:
            for tag, value in (("loss/train", train_loss), ("loss/val", val_loss), ("dice/val", val_dice), ("lr", lr)):
                self._writer.add_scalar(tag, value, s.step)
            self._writer.flush()

    def _write_log(self) -> None:
        """log.csv rewritten whole (atomically): a kill never leaves half a row."""
        buf = io.StringIO()
        w = csv.writer(buf)
        w.writerow(LOG_COLUMNS)
        w.writerows(self._log_rows)
        with writing(self.out / "log.csv"):
            atomic_write_text(self.out / "log.csv", buf.getvalue())

    def _open_tensorboard(self):
        if not self.di.main:
            return None
        try:
            from torch.utils.tensorboard import SummaryWriter
        except ImportError:  # tensorboard is optional at runtime
            return None
        return SummaryWriter(str(self.out / "tb"), purge_step=self.state.step + 1 if self.resume else None)


def snapshot_path(run: Path, step: int) -> Path:
    """Where ``--keep-every`` keeps the model of ``step`` (a checkpoint without the training state)."""
    return run / SNAPSHOTS / f"step{step:06d}.pt"


def snapshots(run: Path) -> dict[int, Path]:
    """The snapshots a run kept, by step (empty without ``--keep-every``)."""
    found = {}
    for path in (run / SNAPSHOTS).glob("step*.pt"):
        digits = path.stem[len("step") :]
        if digits.isdigit():
            found[int(digits)] = path
    return dict(sorted(found.items()))


def read_log_rows(path: Path, up_to_step: int) -> list[list[str]]:
    """The rows of a log.csv up to a step, one per step (the last one written wins)."""
    if not path.is_file():
        return []
    with open(path, newline="") as f:
        rows = list(csv.reader(f))[1:]
    by_step = {int(r[0]): r for r in rows if r and r[0].isdigit() and int(r[0]) <= up_to_step}
    return [by_step[k] for k in sorted(by_step)]


def read_log(run: Path) -> dict[str, np.ndarray]:
    path = Path(run) / "log.csv"
    with open(path, newline="") as f:
        rows = list(csv.DictReader(f))
    return {k: np.array([float(r[k]) for r in rows]) for k in (rows[0].keys() if rows else [])}


def plot_run(run: Path) -> Path | None:
    """Fig. 7 of the paper (training and validation loss against iterations) and Dice against wall time."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    log = read_log(run)
    if not log or len(log.get("step", [])) == 0:
        return None
    fig, (a1, a2) = plt.subplots(1, 2, figsize=(10, 3.6))
    a1.plot(log["step"], log["train_loss"], "o-", ms=3, label="training loss")
    a1.plot(log["step"], log["val_loss"], "s-", ms=3, label="validation loss")
    a1.set_xlabel("iteration")
    a1.set_ylabel("dice loss")
    a1.set_ylim(bottom=0)
    a1.grid(alpha=0.3)
    a1.legend()
    a1.set_title("Training and validation loss (cf. paper Fig. 7)", fontsize=9)
    a2.plot(log["wall_s"] / 60, log["val_dice"], "o-", ms=3, color="C2")
    a2.axhline(0.98, color="grey", ls="--", lw=0.8)
    a2.set_xlabel("wall time (min)")
    a2.set_ylabel("validation Dice")
    a2.grid(alpha=0.3)
    a2.set_title("Validation Dice against training time", fontsize=9)
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=100)
    plt.close(fig)
    atomic_write_bytes(Path(run) / "loss.png", buf.getvalue())
    return Path(run) / "loss.png"
