"""PSMNet's 3-D cost aggregation: a stem, three stacked hourglasses and their cost classifiers.

All volumes are (B, C, D, h, w) at 1/4 resolution, D = max_disp/4. An hourglass goes down to 1/8 and
1/16 (in D, h and w alike) and back, so D, h and w must be multiples of 4.
"""

from __future__ import annotations

import torch.nn.functional as F
from torch import Tensor, nn

from evidential_fusion_backbones.common.hourglass import hourglass_3d

from .layers import conv_bn_3d, deconv_bn_3d, relu

AGGREGATION_CHANNELS = 32


def cost_stem(in_channels: int, channels: int = AGGREGATION_CHANNELS) -> nn.Sequential:
    """``dres0``: two conv-BN-ReLU units, (B, C_in, D, h, w) → (B, channels, D, h, w)."""
    return nn.Sequential(
        conv_bn_3d(in_channels, channels), relu(),
        conv_bn_3d(channels, channels), relu(),
    )


def cost_residual(channels: int = AGGREGATION_CHANNELS) -> nn.Sequential:
    """``dres1``: conv-BN-ReLU then conv-BN; the caller adds the input back."""
    return nn.Sequential(conv_bn_3d(channels, channels), relu(), conv_bn_3d(channels, channels))


def cost_classifier(channels: int = AGGREGATION_CHANNELS) -> nn.Sequential:
    """``classif*``: conv-BN-ReLU then a 3×3×3 conv to one matching score per disparity.

    (B, channels, D, h, w) → (B, 1, D, h, w).
    """
    return nn.Sequential(
        conv_bn_3d(channels, channels), relu(),
        nn.Conv3d(channels, 1, 3, padding=1, bias=False),
    )


class StackedHourglassUnit(nn.Module):
    """One hourglass of the stack: encoder 1/4 → 1/8 → 1/16, decoder back to 1/4.

    ``forward(x, skip_low, skip_mid)`` with x (B, C, D, h, w):

    * ``mid`` = ReLU(conv2(conv1(x)) [+ ``skip_mid``]) at 1/8 (2C channels);
    * ``low`` = conv4(conv3(mid)) at 1/16;
    * ``up`` = ReLU(conv5(low) + (``skip_low`` if given, else ``mid``)) at 1/8;
    * ``out`` = conv6(up) at 1/4 (C channels).

    Returns ``(out, mid, up)``; the next hourglass takes them as its skips, which is how PSMNet chains
    its three hourglasses (the computation is :func:`~evidential_fusion_backbones.common.hourglass.hourglass_3d`).
    """

    def __init__(self, channels: int = AGGREGATION_CHANNELS) -> None:
        super().__init__()
        wide = 2 * channels
        self.conv1 = nn.Sequential(conv_bn_3d(channels, wide, stride=2), relu())
        self.conv2 = conv_bn_3d(wide, wide)
        self.conv3 = nn.Sequential(conv_bn_3d(wide, wide, stride=2), relu())
        self.conv4 = nn.Sequential(conv_bn_3d(wide, wide), relu())
        self.conv5 = deconv_bn_3d(wide, wide)
        self.conv6 = deconv_bn_3d(wide, channels)

    def forward(
        self, x: Tensor, skip_low: Tensor | None = None, skip_mid: Tensor | None = None
    ) -> tuple[Tensor, Tensor, Tensor]:
        def down_half(volume: Tensor) -> Tensor:
            mid = self.conv2(self.conv1(volume))
            return F.relu(mid if skip_mid is None else mid + skip_mid)

        return hourglass_3d(
            x, down_half, lambda mid: self.conv4(self.conv3(mid)), self.conv5, self.conv6,
            lambda mid: mid if skip_low is None else skip_low, F.relu,
        )
