"""3-D cost aggregation of the PCWNet branch: encoder-decoder ("hourglass") blocks and stage heads.

All blocks work on volumes (B, C, D, h, w) at the 1/4 level (D = max_disp/4); D, h and w must be
divisible by 4, which the branch's padding of the images to a multiple of 16 guarantees.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

from evidential_fusion_backbones.common.hourglass import hourglass_3d
from evidential_fusion_backbones.common.layers import Mish, conv_bn_3d, mish_, upconv_bn_3d, with_activation

from .layers import conv_bn_mish_3d


class Hourglass(nn.Module):
    """Two stride-2 encoder levels and two transposed-conv decoder levels with 1×1×1 skip paths
    (:func:`~evidential_fusion_backbones.common.hourglass.hourglass_3d` with Mish and projection skips).

    (B, C, D, h, w) → (B, C, D, h, w); the widths are C, 2C, 4C. The input may be handed over in a
    one-element list, which is emptied (see :func:`~evidential_fusion_backbones.common.hourglass.hourglass_3d`).
    """

    def __init__(self, channels: int) -> None:
        super().__init__()
        self.conv1 = conv_bn_mish_3d(channels, 2 * channels, stride=2)
        self.conv2 = conv_bn_mish_3d(2 * channels, 2 * channels)
        self.conv3 = conv_bn_mish_3d(2 * channels, 4 * channels, stride=2)
        self.conv4 = conv_bn_mish_3d(4 * channels, 4 * channels)
        self.conv5 = upconv_bn_3d(4 * channels, 2 * channels)
        self.conv6 = upconv_bn_3d(2 * channels, channels)
        self.redir1 = conv_bn_3d(channels, channels, kernel_size=1)
        self.redir2 = conv_bn_3d(2 * channels, 2 * channels, kernel_size=1)

    def forward(self, volume: Tensor | list[Tensor]) -> Tensor:
        return hourglass_3d(
            volume, lambda v: self.conv2(self.conv1(v)), lambda h: self.conv4(self.conv3(h)), self.conv5,
            self.conv6, self.redir2, mish_, skip_full=self.redir1,
        )[0]


class PyramidHourglass(nn.Module):
    """Hourglass whose encoder levels also take the coarser matching volumes (PCWNet's "combine").

    The 1/4 volume is strided to 1/8 with a plain conv, concatenated with the 1/8 matching volume
    and fused; the same again at 1/16; then a decoder like :class:`Hourglass` goes back to 1/4.

    Args:
        channels: C, the width of the 1/4 input (the decoder returns C channels).
        side_channels: channels of each coarser matching volume (G + 2C').

    Shapes: volume (B, C, D, h, w), eighth (B, S, D/2, h/2, w/2), sixteenth (B, S, D/4, h/4, w/4)
    → (B, C, D, h, w). The volume may be handed over in a one-element list, as for :class:`Hourglass`.
    """

    def __init__(self, channels: int, side_channels: int) -> None:
        super().__init__()
        self.conv1 = nn.Conv3d(channels, 2 * channels, 3, stride=2, padding=1, bias=False)
        self.conv2 = conv_bn_mish_3d(2 * channels, 2 * channels)
        self.conv3 = nn.Conv3d(2 * channels, 4 * channels, 3, stride=2, padding=1, bias=False)
        self.conv4 = conv_bn_mish_3d(4 * channels, 4 * channels)
        self.conv8 = upconv_bn_3d(4 * channels, 2 * channels)
        self.conv9 = upconv_bn_3d(2 * channels, channels)
        self.combine1 = conv_bn_mish_3d(2 * channels + side_channels, 2 * channels)
        self.combine2 = conv_bn_mish_3d(4 * channels + side_channels, 4 * channels)
        self.redir1 = conv_bn_3d(channels, channels, kernel_size=1)
        self.redir2 = conv_bn_3d(2 * channels, 2 * channels, kernel_size=1)
        self.redir3 = conv_bn_3d(4 * channels, 4 * channels, kernel_size=1)

    def forward(self, volume: Tensor | list[Tensor], eighth: Tensor, sixteenth: Tensor) -> Tensor:
        def down_half(full: Tensor) -> Tensor:
            return self.conv2(self.combine1(torch.cat((self.conv1(full), eighth), dim=1)))

        def down_quarter(half: Tensor) -> Tensor:
            return mish_(self.redir3(self.conv4(self.combine2(torch.cat((self.conv3(half), sixteenth), dim=1)))))

        return hourglass_3d(
            volume, down_half, down_quarter, self.conv8, self.conv9, self.redir2, mish_, skip_full=self.redir1
        )[0]


def stem_3d(in_channels: int, channels: int) -> nn.Sequential:
    """Two 3×3×3 conv-BN-Mish layers: the matching volume (B, in, D, h, w) → (B, channels, D, h, w)."""
    return with_activation(conv_bn_3d(in_channels, channels), conv_bn_3d(channels, channels))


def residual_body_3d(channels: int) -> nn.Sequential:
    """conv-BN-Mish then conv-BN (no final activation); the caller adds its input back."""
    return with_activation(conv_bn_3d(channels, channels), conv_bn_3d(channels, channels), activate_last=False)


def stage_classifier(channels: int) -> nn.Sequential:
    """conv-BN-Mish then a plain 3×3×3 conv to 4 channels, the (cost, γ, α, β) logits that
    ``CostVolumeNIGHead`` turns into a NIG: (B, channels, D, h, w) → (B, 4, D, h, w)."""
    return nn.Sequential(
        conv_bn_3d(channels, channels), Mish(inplace=True), nn.Conv3d(channels, 4, 3, padding=1, bias=False)
    )
