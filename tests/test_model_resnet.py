"""The network: ResNet18 layout, flux invariance, any window size, speed budget inputs."""

from __future__ import annotations

import pytest
import torch

from model_export.flops import count_macs
from model_export.resnet import BasicBlock, ResNetConfig, count_parameters, resnet18_focus


def test_resnet18_layout_and_output_shape() -> None:
    model = resnet18_focus(ResNetConfig(width=8)).eval()
    blocks = [m for m in model.modules() if isinstance(m, BasicBlock)]
    assert len(blocks) == 8  # [2, 2, 2, 2]
    assert any(isinstance(m, torch.nn.Dropout) for m in model.modules())
    assert any(isinstance(m, torch.nn.BatchNorm2d) for m in model.modules())
    for w in (32, 48):  # fully convolutional + global pooling: curriculum stages may differ
        out = model(torch.rand(3, 1, w, w))
        assert out.shape == (3, 1)


def test_flux_normalisation_makes_output_brightness_invariant() -> None:
    torch.manual_seed(0)
    model = resnet18_focus(ResNetConfig(width=8)).eval()
    x = torch.rand(4, 1, 32, 32) * 100.0
    with torch.no_grad():
        a, b = model(x), model(37.0 * x)
    torch.testing.assert_close(a, b, rtol=1e-4, atol=1e-3)


def test_empty_window_gives_finite_output() -> None:
    model = resnet18_focus(ResNetConfig(width=8)).eval()
    with torch.no_grad():
        out = model(torch.zeros(2, 1, 32, 32))
    assert torch.isfinite(out).all()


def test_output_is_scaled_to_nm() -> None:
    cfg = ResNetConfig(width=8, target_scale_nm=1000.0)
    model = resnet18_focus(cfg).eval()
    x = torch.rand(2, 1, 32, 32)
    with torch.no_grad():
        torch.testing.assert_close(model(x), 1000.0 * model.head_output(x))


def test_stride_two_stem_quarters_the_cost() -> None:
    s1 = count_macs(resnet18_focus(ResNetConfig(width=8, stem_stride=1)), 32)
    s2 = count_macs(resnet18_focus(ResNetConfig(width=8, stem_stride=2)), 32)
    assert 3.5 < s1 / s2 < 4.5
    small = resnet18_focus(ResNetConfig(width=8))
    wide = resnet18_focus(ResNetConfig(width=16))
    assert 3.5 < count_parameters(wide) / count_parameters(small) < 4.5


def test_non_resnet18_layers_rejected() -> None:
    with pytest.raises(ValueError, match="layers"):
        resnet18_focus(ResNetConfig(layers=(1, 1, 1, 1)))
