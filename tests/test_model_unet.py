"""U-Net presets, GroupNorm everywhere, shapes, config errors."""

import pytest
import torch
from torch import nn

from usseg.model import PRESETS, ModelConfigError, UNet, UNetConfig, count_flops, count_parameters, preset_config


@pytest.mark.parametrize("name", sorted(PRESETS))
def test_presets_shape_and_groupnorm(name):
    m = UNet(preset_config(name)).eval()
    x = torch.rand(2, 1, 64, 64)
    with torch.no_grad():
        y = m(x)
    assert y.shape == (2, 1, 64, 64)
    assert not any(isinstance(k, nn.BatchNorm2d) for k in m.modules())
    assert any(isinstance(k, nn.GroupNorm) for k in m.modules())


def test_paper_preset_is_classic_unet():
    cfg = preset_config("paper")
    assert cfg.channels() == [64, 128, 256, 512, 1024]
    n = count_parameters(UNet(cfg))
    assert 28e6 < n < 35e6  # the classic U-Net has ~31 M parameters


def test_realtime_is_much_cheaper():
    rt, paper = UNet(preset_config("realtime")), UNet(preset_config("paper"))
    assert count_flops(rt, (64, 64)) * 50 < count_flops(paper, (64, 64))


def test_fast_is_the_realtime_network_on_the_4x_pooled_frame():
    """The loop's fast preset: the layers of a base-8 realtime net, run on a 4x average-pooled frame, logits
    up-sampled back to the frame's size; a quarter of realtime's multiply-adds."""
    rt, fast = UNet(preset_config("realtime", base_channels=8)).eval(), UNet(preset_config("fast")).eval()
    fast.load_state_dict(rt.state_dict())
    x = torch.rand(2, 1, 128, 128)
    with torch.no_grad():
        y = fast(x)
        z = nn.functional.interpolate(
            rt._forward(nn.functional.avg_pool2d(x, 4)), scale_factor=4.0, mode="bilinear", align_corners=False
        )
    assert y.shape == x.shape
    assert torch.allclose(y, z, atol=1e-6)
    assert count_flops(fast, (256, 256)) * 3.5 < count_flops(rt, (256, 256))
    assert fast.size_divisor == 64


def test_overrides_and_errors():
    assert preset_config("realtime", base_channels=16).base_channels == 16
    with pytest.raises(ModelConfigError, match="unknown preset"):
        preset_config("huge")
    with pytest.raises(ModelConfigError, match="base_channels"):
        UNetConfig(base_channels=1).validate()
    with pytest.raises(ModelConfigError, match="input_stride"):
        UNetConfig(input_stride=3).validate()
    with pytest.raises(ModelConfigError, match="unknown model config"):
        UNetConfig.from_dict({"base_channels": 8, "nonsense": 1})
    with pytest.raises(ModelConfigError, match="depth"):
        UNetConfig(depth=0).validate()


def test_roundtrip_dict():
    cfg = preset_config("realtime")
    assert UNetConfig.from_dict(cfg.to_dict()) == cfg


def test_gradients_flow():
    m = UNet(preset_config("tiny"))
    y = m(torch.rand(1, 1, 32, 32)).sum()
    y.backward()
    assert all(p.grad is not None for p in m.parameters())
