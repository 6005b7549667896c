"""ResNet18 focus estimator, in the style of torchvision's ``resnet.py``.

BasicBlock residual units in four stages of ``[2, 2, 2, 2]`` blocks, batch
normalisation after every convolution, global average pooling, dropout and a
linear head, as in the paper: a regression head (the estimate itself) or a
bins head (logits over focus bins, :mod:`model_export.binned`). Adapted to small, undersampled
windows (32 px for TRICK in H): a 3x3 stem without max-pool, and a narrow
width, so that one window costs a few MFLOPs and onnxruntime estimates it in
well under 0.25 ms on one CPU thread (the daemon's budget).

The first module is the input normalisation (divide each window by its total
flux) and the last one scales the output to nm RMS, so both live inside the
exported ONNX graph and the daemon feeds raw background-subtracted windows.
"""

from __future__ import annotations

from typing import Literal

import torch
from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator
from torch import Tensor, nn

from model_export.binned import bin_centres, moments


class ResNetConfig(BaseModel):
    """Architecture of the focus estimator.

    Attributes
    ----------
    width
        Channels of the first stage; stages 2-4 double it each time.
    layers
        BasicBlocks per stage (ResNet18: ``(2, 2, 2, 2)``).
    stem_stride
        Stride of the 3x3 stem convolution (2 quarters the cost of every stage:
        half the side, a quarter of the pixels).
    dropout
        Dropout probability before the head.
    n_outputs
        Output columns: 1 (focus) or 2 (focus, astigmatism).
    head
        ``regression``: a linear layer gives the output directly.
        ``bins``: it gives logits over ``n_bins`` focus bins, trained by
        cross-entropy (:mod:`model_export.binned`), and the graph outputs
        their expectation (focus) and their standard deviation (the
        estimate's own uncertainty, ``focus_sd_nm``).
    n_bins
        Bins of the ``bins`` head.
    bins_range_nm
        Centres of the first and last bin, nm RMS; the output cannot leave
        this interval, so it must cover the labels.
    target_scale_nm
        The network is trained on ``label_nm / target_scale_nm``; the graph
        multiplies back so that it outputs nm RMS.
    flux_floor
        Lower clamp of the window's total flux, ADU, before dividing, so that
        an empty or noise-only window cannot blow up the activations (and the
        batch-norm statistics); 50 ADU is a sixth of an S8 (H = 15) star.
        (No ``_adu`` in the name: it is a key of every checkpoint and recipe.)
    input_scale
        Fixed factor applied after flux normalisation, so that a window of
        ``w * w`` pixels has pixel values of order one.
    """

    model_config = ConfigDict(frozen=True, extra="forbid", allow_inf_nan=False)

    width: int = Field(default=16, ge=4, le=128)
    layers: tuple[int, int, int, int] = (2, 2, 2, 2)
    stem_stride: int = Field(default=2, ge=1, le=2)
    dropout: float = Field(default=0.05, ge=0.0, lt=1.0)
    n_outputs: int = Field(default=1, ge=1, le=2)
    target_scale_nm: float = Field(default=1000.0, gt=0)
    flux_floor: float = Field(default=50.0, gt=0)
    input_scale: float = Field(default=100.0, gt=0)
    head: Literal["regression", "bins"] = "regression"
    n_bins: int = Field(default=65, ge=2, le=4096)
    bins_range_nm: tuple[float, float] = (-1600.0, 1600.0)

    @field_validator("bins_range_nm")
    @classmethod
    def _range_increases(cls, value: tuple[float, float]) -> tuple[float, float]:
        # a field's own check: its error names the field (and so the flag)
        lo, hi = value
        if not lo < hi:
            raise ValueError(f"the bin centres must increase, got {lo:g} .. {hi:g}")
        return value

    @model_validator(mode="after")
    def _check_head(self) -> ResNetConfig:
        if self.head == "bins" and self.n_outputs != 1:
            raise ValueError("the bins head outputs focus only (n_outputs 1)")
        return self


class FluxNorm(nn.Module):
    """Divide each window by its total flux (clamped), times a fixed scale.

    The estimator must not depend on the star's brightness, only on the
    shape of its PSF; doing this inside the graph keeps the daemon simple.
    """

    def __init__(self, *, flux_floor_adu: float, scale: float) -> None:
        super().__init__()
        self.flux_floor_adu = float(flux_floor_adu)
        self.scale = float(scale)

    def forward(self, x: Tensor) -> Tensor:
        total = x.sum(dim=(1, 2, 3), keepdim=True).clamp(min=self.flux_floor_adu)
        return x * (self.scale / total)


def conv3x3(in_ch: int, out_ch: int, stride: int = 1) -> nn.Conv2d:
    """3x3 convolution with padding, no bias (a batch norm follows)."""
    return nn.Conv2d(in_ch, out_ch, kernel_size=3, stride=stride, padding=1, bias=False)


def conv1x1(in_ch: int, out_ch: int, stride: int = 1) -> nn.Conv2d:
    """1x1 convolution, used for the projection shortcut."""
    return nn.Conv2d(in_ch, out_ch, kernel_size=1, stride=stride, bias=False)


class BasicBlock(nn.Module):
    """Two 3x3 conv-BN layers with an identity (or 1x1 projection) shortcut."""

    def __init__(self, in_ch: int, out_ch: int, stride: int = 1) -> None:
        super().__init__()
        self.conv1 = conv3x3(in_ch, out_ch, stride)
        self.bn1 = nn.BatchNorm2d(out_ch)
        self.relu = nn.ReLU(inplace=True)
        self.conv2 = conv3x3(out_ch, out_ch)
        self.bn2 = nn.BatchNorm2d(out_ch)
        self.downsample: nn.Module | None = None
        if stride != 1 or in_ch != out_ch:
            self.downsample = nn.Sequential(conv1x1(in_ch, out_ch, stride), nn.BatchNorm2d(out_ch))

    def forward(self, x: Tensor) -> Tensor:
        identity = x if self.downsample is None else self.downsample(x)
        out = self.relu(self.bn1(self.conv1(x)))
        out = self.bn2(self.conv2(out))
        return self.relu(out + identity)


class FocusResNet(nn.Module):
    """Fully convolutional ResNet with global pooling: any window size works.

    Input ``(batch, 1, w, w)`` float32 background-subtracted ADU; output
    ``(batch, n_outputs)`` float32 nm RMS (column 0 focus, Noll Z4; column 1
    astigmatism), or ``(batch, 2)`` for the bins head (focus, its posterior
    standard deviation).
    """

    output_scale: Tensor
    bin_centres: Tensor

    def __init__(self, config: ResNetConfig) -> None:
        super().__init__()
        self.config = config
        w = config.width
        self.norm = FluxNorm(flux_floor_adu=config.flux_floor, scale=config.input_scale)
        self.conv1 = conv3x3(1, w, stride=config.stem_stride)
        self.bn1 = nn.BatchNorm2d(w)
        self.relu = nn.ReLU(inplace=True)
        widths = (w, 2 * w, 4 * w, 8 * w)
        strides = (1, 2, 2, 2)
        stages: list[nn.Module] = []
        in_ch = w
        for out_ch, stride, n_blocks in zip(widths, strides, config.layers, strict=True):
            blocks: list[nn.Module] = [BasicBlock(in_ch, out_ch, stride)]
            blocks += [BasicBlock(out_ch, out_ch) for _ in range(n_blocks - 1)]
            stages.append(nn.Sequential(*blocks))
            in_ch = out_ch
        self.layer1, self.layer2, self.layer3, self.layer4 = stages
        self.avgpool = nn.AdaptiveAvgPool2d(1)
        self.dropout = nn.Dropout(config.dropout)
        binned = config.head == "bins"
        self.fc = nn.Linear(in_ch, config.n_bins if binned else config.n_outputs)
        self.register_buffer(
            "output_scale", torch.tensor(config.target_scale_nm, dtype=torch.float32)
        )
        if binned:
            # Centres in scaled units (nm / target_scale_nm), the labels' unit.
            lo, hi = (v / config.target_scale_nm for v in config.bins_range_nm)
            self.register_buffer("bin_centres", bin_centres(lo, hi, config.n_bins))
        self._init_weights()

    def _init_weights(self) -> None:
        for m in self.modules():
            if isinstance(m, nn.Conv2d):
                nn.init.kaiming_normal_(m.weight, mode="fan_out", nonlinearity="relu")
            elif isinstance(m, nn.BatchNorm2d):
                nn.init.ones_(m.weight)
                nn.init.zeros_(m.bias)
        # Zero-init the last BN of each block (torchvision's zero_init_residual):
        # every block starts as the identity, which trains faster on small nets.
        for m in self.modules():
            if isinstance(m, BasicBlock):
                nn.init.zeros_(m.bn2.weight)

    def head_output(self, x: Tensor) -> Tensor:
        """What the loss sees: the output in units of ``target_scale_nm``
        (regression head), or the ``(batch, n_bins)`` logits (bins head)."""
        x = self.norm(x)
        x = self.relu(self.bn1(self.conv1(x)))
        x = self.layer4(self.layer3(self.layer2(self.layer1(x))))
        x = torch.flatten(self.avgpool(x), 1)
        return self.fc(self.dropout(x))

    def scaled(self, head_output: Tensor) -> Tensor:
        """The output in units of ``target_scale_nm`` from :meth:`head_output`.

        Regression head: the head output itself. Bins head: two columns, the
        expectation and the standard deviation over the bins.
        """
        if self.config.head == "bins":
            return moments(head_output, self.bin_centres)
        return head_output

    def forward(self, x: Tensor) -> Tensor:
        return self.scaled(self.head_output(x)) * self.output_scale


def resnet18_focus(config: ResNetConfig | None = None) -> FocusResNet:
    """The ResNet18 (BasicBlock, [2, 2, 2, 2]) focus estimator."""
    cfg = config or ResNetConfig()
    if cfg.layers != (2, 2, 2, 2):
        raise ValueError(f"ResNet18 has layers (2, 2, 2, 2), got {cfg.layers}")
    return FocusResNet(cfg)


def count_parameters(model: nn.Module) -> int:
    """Number of trainable parameters."""
    return sum(p.numel() for p in model.parameters() if p.requires_grad)
