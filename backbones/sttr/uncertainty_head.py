"""ELFNet's evidential heads on STTR: one small weight-normalised conv net per NIG evidence parameter.

Each head maps the concatenated left/right transformer features at the sampled resolution,
(B, 2C, H', W'), to one logit map (B, 1, H', W'); :meth:`UncertaintyHead.upsampled` resizes it to the
input resolution with nearest-neighbour interpolation, as the official model does.
"""

from __future__ import annotations

import torch.nn.functional as F
from torch import Tensor, nn

from .layers import paired_conv_stack


class UncertaintyHead(nn.Sequential):
    """WN-conv → WN-conv → ReLU → WN-conv → WN-conv → ReLU → conv (3×3 throughout, no ReLU between
    the paired convs); (B, in_channels, h, w) → (B, 1, h, w)."""

    def __init__(self, in_channels: int = 256, features: int = 32) -> None:
        super().__init__(*paired_conv_stack(in_channels, features))

    def upsampled(self, features: Tensor, size: tuple[int, int]) -> Tensor:
        """(B, in_channels, h, w) → (B, H, W) logits, nearest-neighbour resized to ``size``."""
        return F.interpolate(self(features), size=size, mode="nearest").squeeze(1)
