"""Convolution blocks of PSMNet, laid out so that parameter names match the public checkpoints.

Naming scheme (it is what makes the KITTI 2015 weights load without renaming):

* a "conv-BN" unit is ``Sequential(conv, bn)``, so its keys end in ``.0.weight`` and ``.1.*``;
* an activation after a unit takes the next index of the enclosing ``Sequential`` (it has no
  parameters, so the following unit sits at index 2, 4, ...);
* every convolution in PSMNet is bias-free: a BatchNorm follows it, or it is a final projection.

BatchNorm keeps PyTorch's defaults (eps 1e-5, momentum 0.1); in eval mode it uses its running
statistics, so every sample of a batch gets its batch-of-one result.
"""

from __future__ import annotations

from torch import Tensor, nn


def conv_bn(
    in_channels: int, out_channels: int, kernel_size: int, stride: int = 1, dilation: int = 1
) -> nn.Sequential:
    """``Sequential(Conv2d, BatchNorm2d)`` with "same" padding: (B, C_in, H, W) → (B, C_out, H/s, W/s).

    Padding is ``dilation·(kernel_size // 2)``: 0 for 1×1 kernels, ``dilation`` for 3×3 ones.
    """
    padding = dilation * (kernel_size // 2)
    conv = nn.Conv2d(
        in_channels, out_channels, kernel_size, stride=stride, padding=padding, dilation=dilation, bias=False
    )
    return nn.Sequential(conv, nn.BatchNorm2d(out_channels))


def conv_bn_3d(in_channels: int, out_channels: int, stride: int = 1) -> nn.Sequential:
    """``Sequential(Conv3d 3×3×3, BatchNorm3d)``: (B, C_in, D, H, W) → (B, C_out, D/s, H/s, W/s)."""
    conv = nn.Conv3d(in_channels, out_channels, 3, stride=stride, padding=1, bias=False)
    return nn.Sequential(conv, nn.BatchNorm3d(out_channels))


def deconv_bn_3d(in_channels: int, out_channels: int) -> nn.Sequential:
    """``Sequential(ConvTranspose3d stride 2, BatchNorm3d)``: doubles D, H and W exactly.

    (B, C_in, D, H, W) → (B, C_out, 2D, 2H, 2W).
    """
    deconv = nn.ConvTranspose3d(
        in_channels, out_channels, 3, stride=2, padding=1, output_padding=1, bias=False
    )
    return nn.Sequential(deconv, nn.BatchNorm3d(out_channels))


class ResidualBlock(nn.Module):
    """Two 3×3 conv-BN units with an identity (or 1×1 projection) shortcut; no activation after the sum.

    Keys: ``conv1.0.{0,1}`` (conv-BN, then a ReLU at ``conv1.1``), ``conv2.{0,1}`` and, when the shape
    changes, ``downsample.{0,1}`` (1×1 conv with the block's stride, then BN).

    Shapes: (B, C_in, H, W) → (B, C_out, H/stride, W/stride).
    """

    def __init__(self, in_channels: int, out_channels: int, stride: int = 1, dilation: int = 1) -> None:
        super().__init__()
        self.conv1 = nn.Sequential(
            conv_bn(in_channels, out_channels, 3, stride=stride, dilation=dilation), nn.ReLU(inplace=True)
        )
        self.conv2 = conv_bn(out_channels, out_channels, 3, dilation=dilation)
        self.downsample: nn.Module | None = None
        if stride != 1 or in_channels != out_channels:
            self.downsample = nn.Sequential(
                nn.Conv2d(in_channels, out_channels, 1, stride=stride, bias=False), nn.BatchNorm2d(out_channels)
            )

    def forward(self, x: Tensor) -> Tensor:
        shortcut = x if self.downsample is None else self.downsample(x)
        return self.conv2(self.conv1(x)) + shortcut


def residual_stage(
    in_channels: int, out_channels: int, num_blocks: int, stride: int = 1, dilation: int = 1
) -> nn.Sequential:
    """``num_blocks`` :class:`ResidualBlock` in a row; only the first one strides or changes channels."""
    blocks = [ResidualBlock(in_channels, out_channels, stride=stride, dilation=dilation)]
    blocks += [ResidualBlock(out_channels, out_channels, dilation=dilation) for _ in range(num_blocks - 1)]
    return nn.Sequential(*blocks)
