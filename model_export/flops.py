"""Multiply-accumulate count of a network, from forward hooks.

Only convolutions and linear layers are counted (batch norm, ReLU and the
additions are a few percent of the total and are folded or fused by
onnxruntime). FLOPs are reported as 2 x MACs.
"""

from __future__ import annotations

import torch
from torch import nn


def count_macs(model: nn.Module, window_px: int) -> int:
    """Multiply-accumulates for one ``(1, 1, window_px, window_px)`` window."""
    total = 0

    def conv_hook(module: nn.Module, _inp: tuple[torch.Tensor, ...], out: torch.Tensor) -> None:
        nonlocal total
        assert isinstance(module, nn.Conv2d)
        kh, kw = module.kernel_size
        per_output = kh * kw * module.in_channels // module.groups
        total += int(out.numel()) * per_output

    def linear_hook(module: nn.Module, _inp: tuple[torch.Tensor, ...], out: torch.Tensor) -> None:
        nonlocal total
        assert isinstance(module, nn.Linear)
        total += int(out.numel()) * module.in_features

    handles = []
    for m in model.modules():
        if isinstance(m, nn.Conv2d):
            handles.append(m.register_forward_hook(conv_hook))
        elif isinstance(m, nn.Linear):
            handles.append(m.register_forward_hook(linear_hook))
    was_training = model.training
    model.eval()
    try:
        with torch.no_grad():
            model(torch.ones(1, 1, window_px, window_px))
    finally:
        for h in handles:
            h.remove()
        model.train(was_training)
    return total
