"""GroupNorm U-Net (paper Section III) with configurable width and depth.

The paper trains a classic U-Net with batch size 10 and replaces batch norm
by group norm, because batch statistics over ten frames are too noisy. The
``paper`` preset is that network (64 base channels, 4 down-sampling levels,
about 31 M parameters). ``realtime`` is the same topology, thinner, chosen by
measurement so that onnxruntime runs it at >= 50 fps on two CPU cores at
256x256 (see ``benchmarks/bench_segmentation.py``).

The network maps a (B, 1, H, W) float image in [0, 1] (uint8 / 255) to
(B, 1, H, W) logits; H and W must be divisible by ``2 ** depth``.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, replace
from typing import Any

import torch
from torch import nn

from .errors import UssegError


class ModelConfigError(UssegError, ValueError):
    """A model configuration that cannot be built (unknown preset, bad width...)."""


@dataclass(frozen=True)
class UNetConfig:
    """Architecture of the U-Net; everything needed to rebuild it from a checkpoint."""

    base_channels: int = 64
    depth: int = 4  # number of 2x down-sampling steps
    groups: int = 8  # GroupNorm groups (capped by channels // min_channels_per_group)
    min_channels_per_group: int = 4
    in_channels: int = 1
    out_channels: int = 1
    channel_multiplier: float = 2.0  # channels grow by this factor per level
    max_channels: int = 1024
    upsample: str = "transpose"  # "transpose" (classic U-Net) or "bilinear"
    # 2 or 4: run the U-Net on a 2x (4x) average-pooled frame and up-sample the
    # logits bilinearly; ~4x (16x) fewer FLOPs than at full resolution.
    input_stride: int = 1

    def channels(self) -> list[int]:
        return [
            min(self.max_channels, int(round(self.base_channels * self.channel_multiplier**i)))
            for i in range(self.depth + 1)
        ]

    def validate(self) -> UNetConfig:
        if self.depth < 1 or self.depth > 6:
            raise ModelConfigError(f"depth {self.depth}: must be 1..6")
        if self.base_channels < 2:
            raise ModelConfigError(f"base_channels {self.base_channels}: must be >= 2")
        if self.input_stride not in (1, 2, 4):
            raise ModelConfigError(f"input_stride {self.input_stride}: must be 1, 2 or 4")
        if self.upsample not in ("transpose", "bilinear"):
            raise ModelConfigError(f"upsample {self.upsample!r}: expected 'transpose' or 'bilinear'")
        for c in self.channels():
            g = groups_for(c, self)
            if c % g:
                raise ModelConfigError(f"{c} channels are not divisible into {g} GroupNorm groups")
        return self

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> UNetConfig:
        known = set(cls.__dataclass_fields__)
        unknown = set(d) - known
        if unknown:
            raise ModelConfigError(f"unknown model config keys {sorted(unknown)}")
        return cls(**d).validate()


# Presets. "realtime" was picked by measurement (benchmarks/bench_segmentation.py
# --sweep; ONNX, batch 1, 256x256, 2 threads, shared 2-core CPU): full-resolution
# base 8 ran 13-17 ms median, base 4 ~7 ms; running the U-Net at half resolution
# (input_stride=2) gave base 8: 4.4 ms, base 12: 7.5 ms, base 16: 10.3 ms. Base 12
# at stride 2 is the widest that keeps the median under 10 ms with headroom.
PRESETS: dict[str, UNetConfig] = {
    "paper": UNetConfig(base_channels=64, depth=4, groups=8),
    "realtime": UNetConfig(base_channels=12, depth=4, groups=4, max_channels=256, input_stride=2),
    # "fast": for the closed loop (issue 10), a base-8 U-Net on the 4x pooled frame (64x64 for 256x256 frames):
    # 0.09 GFLOPs. On the demo's data and 4-minute budget it trained 2066 steps to the realtime preset's 440 and
    # scored Dice 0.986 on vessel frames against 0.984; in bench_closed_loop its loop took 1.21-1.52x the
    # oracle's time per frame, the realtime preset's 2.21-3.05x (README: 129-163 fps on a quiet 2-core CPU).
    # Not measured on real recordings (0.6 mm per pooled pixel for a 40 mm depth): the real-data recipe keeps
    # "realtime".
    # "fullres": the U-Net on the whole 256x256 frame, thinner, one level deeper so that its deepest features see as
    # much of the neck as "realtime"'s. The real carotids' remaining error is at the lumen's edge, which "realtime"
    # draws on a 128x128 grid. Measured (README, sim-to-real; one pre-training seed): median frame Dice 0.926
    # against 0.915 after one labelled recording, but more look-alike blobs, so the held-out mean gains only
    # +0.004; at depth 4 it lost more carotids to them. Zero-shot over three seeds it is behind (0.808 against
    # 0.839). 17.0 ms per frame against realtime's 7.0 (network alone).
    "fullres": UNetConfig(base_channels=8, depth=5, groups=4, max_channels=256, input_stride=1),
    "fast": UNetConfig(base_channels=8, depth=4, groups=4, max_channels=256, input_stride=4),
    "tiny": UNetConfig(base_channels=4, depth=3, groups=2, min_channels_per_group=2),  # tests only
}


def preset_config(name: str, **overrides: Any) -> UNetConfig:
    """The named preset, optionally with fields overridden (e.g. base_channels)."""
    if name not in PRESETS:
        raise ModelConfigError(f"unknown preset {name!r}; choose one of {', '.join(sorted(PRESETS))}")
    overrides = {k: v for k, v in overrides.items() if v is not None}
    return replace(PRESETS[name], **overrides).validate()


def groups_for(channels: int, cfg: UNetConfig) -> int:
    """Largest group count <= cfg.groups that divides ``channels`` with enough channels per group."""
    g = max(1, min(cfg.groups, channels // max(1, cfg.min_channels_per_group)))
    while channels % g:
        g -= 1
    return g


class ConvBlock(nn.Sequential):
    """(3x3 conv -> GroupNorm -> ReLU) x 2; conv bias off since GN re-centres."""

    def __init__(self, cin: int, cout: int, cfg: UNetConfig):
        g = groups_for(cout, cfg)
        super().__init__(
            nn.Conv2d(cin, cout, 3, padding=1, bias=False),
            nn.GroupNorm(g, cout),
            nn.ReLU(inplace=True),
            nn.Conv2d(cout, cout, 3, padding=1, bias=False),
            nn.GroupNorm(g, cout),
            nn.ReLU(inplace=True),
        )


class Up(nn.Module):
    def __init__(self, cin: int, cskip: int, cout: int, cfg: UNetConfig):
        super().__init__()
        if cfg.upsample == "transpose":
            self.up: nn.Module = nn.ConvTranspose2d(cin, cskip, 2, stride=2)
        else:
            self.up = nn.Sequential(
                nn.Upsample(scale_factor=2, mode="bilinear", align_corners=False),
                nn.Conv2d(cin, cskip, 1),
            )
        self.block = ConvBlock(2 * cskip, cout, cfg)

    def forward(self, x: torch.Tensor, skip: torch.Tensor) -> torch.Tensor:
        return self.block(torch.cat([self.up(x), skip], dim=1))


class UNet(nn.Module):
    """Encoder pyramid, decoder with up-sampling, skip connections, 1x1 head."""

    def __init__(self, cfg: UNetConfig | None = None):
        super().__init__()
        self.cfg = (cfg or UNetConfig()).validate()
        ch = self.cfg.channels()
        self.stem = ConvBlock(self.cfg.in_channels, ch[0], self.cfg)
        self.down = nn.ModuleList([ConvBlock(ch[i], ch[i + 1], self.cfg) for i in range(self.cfg.depth)])
        self.pool = nn.MaxPool2d(2)
        self.up = nn.ModuleList([Up(ch[i + 1], ch[i], ch[i], self.cfg) for i in reversed(range(self.cfg.depth))])
        self.head = nn.Conv2d(ch[0], self.cfg.out_channels, 1)
        for m in self.modules():
            if isinstance(m, (nn.Conv2d, nn.ConvTranspose2d)):
                nn.init.kaiming_normal_(m.weight, nonlinearity="relu")
                if m.bias is not None:
                    nn.init.zeros_(m.bias)

    @property
    def size_divisor(self) -> int:
        return 2**self.cfg.depth * self.cfg.input_stride

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        s = self.cfg.input_stride
        if s > 1:
            return nn.functional.interpolate(
                self._forward(nn.functional.avg_pool2d(x, s)),
                scale_factor=float(s),
                mode="bilinear",
                align_corners=False,
            )
        return self._forward(x)

    def _forward(self, x: torch.Tensor) -> torch.Tensor:
        skips = [self.stem(x)]
        for block in self.down:
            skips.append(block(self.pool(skips[-1])))
        y = skips.pop()
        for up in self.up:
            y = up(y, skips.pop())
        return self.head(y)


def build_model(cfg: UNetConfig | dict) -> UNet:
    if isinstance(cfg, dict):
        cfg = UNetConfig.from_dict(cfg)
    return UNet(cfg)


def count_parameters(model: nn.Module) -> int:
    return sum(p.numel() for p in model.parameters())


def count_flops(model: UNet, size_hw: tuple[int, int] = (256, 256)) -> int:
    """Multiply-accumulate count x 2 of convolutions for one frame (norms, ReLU ignored)."""
    flops = 0

    def hook(mod, inp, out):
        nonlocal flops
        if isinstance(mod, nn.Conv2d):
            k = mod.kernel_size[0] * mod.kernel_size[1] * (mod.in_channels // mod.groups)
            flops += 2 * k * out.numel()
        elif isinstance(mod, nn.ConvTranspose2d):
            k = mod.kernel_size[0] * mod.kernel_size[1] * mod.out_channels
            flops += 2 * k * inp[0].numel()

    handles = [m.register_forward_hook(hook) for m in model.modules() if isinstance(m, (nn.Conv2d, nn.ConvTranspose2d))]
    try:
        with torch.no_grad():
            model.eval()(torch.zeros(1, model.cfg.in_channels, *size_hw))
    finally:
        for h in handles:
            h.remove()
    return flops
