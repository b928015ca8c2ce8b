"""A compact 3-D aggregation network: stem, one hourglass, a 4-channel evidential classifier.

Volumes are (B, C, D, h, w); the hourglass halves D, h and w twice, so they must be multiples of 4.
"""

from __future__ import annotations

import torch.nn.functional as F
from torch import Tensor, nn

from evidential_fusion_backbones.common.hourglass import hourglass_3d


def conv3d_bn_relu(in_channels: int, out_channels: int, stride: int = 1) -> nn.Sequential:
    """3×3×3 conv (no bias) → BatchNorm3d → ReLU."""
    return nn.Sequential(
        nn.Conv3d(in_channels, out_channels, 3, stride=stride, padding=1, bias=False),
        nn.BatchNorm3d(out_channels),
        nn.ReLU(inplace=True),
    )


def upconv3d_bn(in_channels: int, out_channels: int) -> nn.Sequential:
    """Transposed 3×3×3 conv with stride 2 (exactly doubles D, h, w) → BatchNorm3d."""
    return nn.Sequential(
        nn.ConvTranspose3d(in_channels, out_channels, 3, stride=2, padding=1, output_padding=1, bias=False),
        nn.BatchNorm3d(out_channels),
    )


class Hourglass3D(nn.Module):
    """Encoder-decoder with identity skips: (B, C, D, h, w) → (B, C, D, h, w), via 1/2 (2C) and 1/4 (4C)
    (:func:`~evidential_fusion_backbones.common.hourglass.hourglass_3d` with ReLU)."""

    def __init__(self, channels: int) -> None:
        super().__init__()
        wide, wider = 2 * channels, 4 * channels
        self.down1 = nn.Sequential(conv3d_bn_relu(channels, wide, 2), conv3d_bn_relu(wide, wide))
        self.down2 = nn.Sequential(conv3d_bn_relu(wide, wider, 2), conv3d_bn_relu(wider, wider))
        self.up2 = upconv3d_bn(wider, wide)
        self.up1 = upconv3d_bn(wide, channels)

    def forward(self, x: Tensor) -> Tensor:
        return hourglass_3d(x, self.down1, self.down2, self.up2, self.up1, lambda half: half, F.relu,
                            skip_full=lambda full: full)[0]


class EvidentialAggregation(nn.Module):
    """Group-wise correlation volume (B, G, D, h, w) → 4-channel volume (B, 4, D, h, w).

    The channels are (cost, γ, α, β) logits, the input of the core's ``CostVolumeNIGHead``.
    """

    def __init__(self, num_groups: int, channels: int = 32) -> None:
        super().__init__()
        self.stem = nn.Sequential(conv3d_bn_relu(num_groups, channels), conv3d_bn_relu(channels, channels))
        self.hourglass = Hourglass3D(channels)
        self.classifier = nn.Sequential(conv3d_bn_relu(channels, channels), nn.Conv3d(channels, 4, 3, padding=1))

    def forward(self, volume: Tensor) -> Tensor:
        return self.classifier(self.hourglass(self.stem(volume)))
