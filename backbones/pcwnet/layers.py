"""Convolution building blocks of the PCWNet branch.

Every block is an ``nn.Sequential`` (or holds ``nn.Sequential`` children) laid out so that parameter
names match the official ELFNet checkpoint: a "conv-BN" pair is ``Sequential(conv, bn)`` (keys ``.0.*``
and ``.1.*``), and an activation that follows one takes the next index (it has no parameters, so the
next conv lands on index 2, 4, ...).

All convolutions are bias-free and keep the spatial size at stride 1 ("same" padding, dilation aware).
BatchNorm uses PyTorch's defaults (eps 1e-5, momentum 0.1, running statistics in eval mode).
"""

from __future__ import annotations

from collections.abc import Callable

import torch
import torch.nn.functional as F
from torch import Tensor, nn

ActivationFactory = Callable[[], nn.Module]
ACTIVATIONS: dict[str, ActivationFactory] = {"mish": nn.Mish, "relu": nn.ReLU}


def activation_factory(name: str) -> ActivationFactory:
    """``"mish"`` (PCWNet's own) or ``"relu"`` (the PSMNet/GwcNet trunk) → a module constructor."""
    try:
        return ACTIVATIONS[name]
    except KeyError:
        raise ValueError(f"unknown activation {name!r}; choose one of {sorted(ACTIVATIONS)}") from None


def same_padding(kernel_size: int, dilation: int = 1) -> int:
    """Padding that keeps the size of an odd ``kernel_size`` convolution at stride 1."""
    return dilation * (kernel_size // 2)


def use_channels_last(training: bool, x: Tensor) -> bool:
    """Whether to run the following 2-D convolutions channels-last: in eval mode in float32 only.

    Measured faster for the folded conv-BN layers in eval; under autocast (bf16 on a CPU without
    native bf16 instructions in particular) oneDNN's channels-last path was far slower, so it is off.
    """
    return not training and x.dtype == torch.float32 and not torch.is_autocast_enabled(x.device.type)


def with_mish(
    *blocks: nn.Module, activate_last: bool = True, activation: ActivationFactory = nn.Mish
) -> nn.Sequential:
    """``Sequential(block, Mish, block, Mish, ...)``: an activation (Mish unless ``activation`` says
    otherwise) after every block (but the last when ``activate_last=False``). Blocks then sit at the
    even indices 0, 2, 4, ..."""
    modules: list[nn.Module] = []
    for index, block in enumerate(blocks):
        modules.append(block)
        if activate_last or index < len(blocks) - 1:
            modules.append(activation())
    return nn.Sequential(*modules)


class ConvBN(nn.Sequential):
    """``Sequential(conv, BatchNorm)`` (keys ``.0.*`` and ``.1.*``) that folds the BatchNorm into the
    convolution in eval mode.

    With running statistics the BatchNorm is the per-channel affine map y·s + t (s = γ/√(var+ε),
    t = β − mean·s), so conv-then-BN equals one convolution with weights W·s and bias t: one pass over
    the output instead of two. The folded weights are recomputed on every eval call (O(parameters),
    negligible next to the convolution), so they can never be stale. Training mode runs the two layers
    as they are (batch statistics, running-statistic updates), and so does eval mode with ``fold``
    False (a frozen part of a model in training: its arithmetic then stays that of conv-then-BN).
    """

    fold: bool = True

    def forward(self, x: Tensor) -> Tensor:
        conv, norm = self[0], self[1]
        if self.training or not self.fold or not norm.track_running_stats or norm.running_var is None:
            return norm(conv(x))
        scale = norm.weight * torch.rsqrt(norm.running_var + norm.eps)
        bias = norm.bias - norm.running_mean * scale
        if conv.bias is not None:
            bias = bias + conv.bias * scale
        if isinstance(conv, nn.ConvTranspose3d):  # weight (C_in, C_out, k, k, k)
            weight = conv.weight * scale.view(1, -1, 1, 1, 1)
            return F.conv_transpose3d(
                x, weight, bias, conv.stride, conv.padding, conv.output_padding, conv.groups, conv.dilation
            )
        weight = conv.weight * scale.view(-1, *([1] * (conv.weight.dim() - 1)))
        function = F.conv2d if isinstance(conv, nn.Conv2d) else F.conv3d
        return function(x, weight, bias, conv.stride, conv.padding, conv.dilation, conv.groups)


def conv_bn_2d(
    in_channels: int, out_channels: int, kernel_size: int, stride: int = 1, dilation: int = 1
) -> ConvBN:
    """``ConvBN(Conv2d (no bias), BatchNorm2d)``: (B, C_in, H, W) → (B, C_out, H/stride, W/stride)."""
    return ConvBN(
        nn.Conv2d(
            in_channels,
            out_channels,
            kernel_size,
            stride=stride,
            padding=same_padding(kernel_size, dilation),
            dilation=dilation,
            bias=False,
        ),
        nn.BatchNorm2d(out_channels),
    )


def conv_bn_3d(in_channels: int, out_channels: int, kernel_size: int = 3, stride: int = 1) -> ConvBN:
    """``ConvBN(Conv3d (no bias), BatchNorm3d)``: (B, C_in, D, H, W) → (B, C_out, D/s, H/s, W/s)."""
    return ConvBN(
        nn.Conv3d(
            in_channels, out_channels, kernel_size, stride=stride, padding=same_padding(kernel_size), bias=False
        ),
        nn.BatchNorm3d(out_channels),
    )


def conv_bn_mish_3d(in_channels: int, out_channels: int, stride: int = 1) -> nn.Sequential:
    """``Sequential(conv_bn_3d(3×3×3), Mish)``: keys ``.0.0.weight``, ``.0.1.*``."""
    return with_mish(conv_bn_3d(in_channels, out_channels, 3, stride))


def upconv_bn_3d(in_channels: int, out_channels: int) -> ConvBN:
    """``ConvBN(ConvTranspose3d 3×3×3 stride 2, BatchNorm3d)``: doubles D, H and W exactly."""
    return ConvBN(
        nn.ConvTranspose3d(in_channels, out_channels, 3, stride=2, padding=1, output_padding=1, bias=False),
        nn.BatchNorm3d(out_channels),
    )


def projection_head_2d(in_channels: int, hidden_channels: int, out_channels: int) -> nn.Sequential:
    """3×3 conv-BN, Mish, then a plain 1×1 conv (no BN, no bias): keys ``.0.0``, ``.0.1``, ``.2``."""
    return nn.Sequential(
        conv_bn_2d(in_channels, hidden_channels, 3),
        nn.Mish(),
        nn.Conv2d(hidden_channels, out_channels, 1, bias=False),
    )


class BasicBlock(nn.Module):
    """Residual block: ``conv2(conv1(x)) + shortcut(x)``, with no activation after the sum.

    ``conv1`` is a 3×3 conv-BN (stride ``stride``) followed by Mish (or ``activation``), ``conv2`` a
    3×3 conv-BN. The shortcut is the identity, or a 1×1 conv-BN (``downsample``) when the stride or
    width changes.

    Shapes: (B, C_in, H, W) → (B, C_out, H/stride, W/stride).
    """

    def __init__(
        self,
        in_channels: int,
        out_channels: int,
        stride: int = 1,
        dilation: int = 1,
        activation: ActivationFactory = nn.Mish,
    ) -> None:
        super().__init__()
        self.conv1 = with_mish(conv_bn_2d(in_channels, out_channels, 3, stride, dilation), activation=activation)
        self.conv2 = conv_bn_2d(out_channels, out_channels, 3, 1, dilation)
        self.downsample: nn.Module | None = None
        if stride != 1 or in_channels != out_channels:
            self.downsample = conv_bn_2d(in_channels, out_channels, 1, stride)

    def forward(self, x: Tensor) -> Tensor:
        shortcut = x if self.downsample is None else self.downsample(x)
        return self.conv2(self.conv1(x)) + shortcut


def residual_stage(
    in_channels: int,
    out_channels: int,
    num_blocks: int,
    stride: int = 1,
    dilation: int = 1,
    activation: ActivationFactory = nn.Mish,
) -> nn.Sequential:
    """``num_blocks`` BasicBlocks; only the first one strides and changes the width."""
    blocks = [BasicBlock(in_channels, out_channels, stride, dilation, activation)]
    blocks += [BasicBlock(out_channels, out_channels, 1, dilation, activation) for _ in range(num_blocks - 1)]
    return nn.Sequential(*blocks)


def mish(x: Tensor) -> Tensor:
    """Mish activation x·tanh(softplus(x)) as a function (for sums inside a block's forward)."""
    return nn.functional.mish(x)
