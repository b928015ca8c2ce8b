"""STTR's context adjustment layer (CAL): refine the upsampled disparity and occlusion with the image.

Disparity: a residual on the (per-sample normalised) disparity from a stack of WDSR-style residual
blocks, each seeing the current features and the input disparity. Occlusion: a small weight-normalised
conv net on (occlusion logit, image) with a sigmoid. Everything runs at full resolution, per pixel
neighbourhood, so samples never mix.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

from ..common.layers import cat_channels
from .layers import WeightNormConv2d, conv3x3, paired_conv_stack


class ResBlock(nn.Module):
    """x + conv(relu(conv(cat[disparity, x]))) with weight-normalised convs (features × expansion wide)."""

    def __init__(self, features: int, expansion: int) -> None:
        super().__init__()
        self.module = nn.Sequential(
            WeightNormConv2d(features + 1, features * expansion),
            nn.ReLU(inplace=True),
            WeightNormConv2d(features * expansion, features),
        )

    def forward(self, x: Tensor, disparity: Tensor) -> Tensor:
        """x (B, F, H, W), disparity (B, 1, H, W) → (B, F, H, W), in ``x``'s memory layout."""
        return x + self.module(cat_channels([disparity, x], _layout_of(x)))


class ContextAdjustmentLayer(nn.Module):
    """(disparity (B,1,H,W), occlusion (B,1,H,W), image (B,3,H,W)) → refined disparity and occlusion
    probability, both (B, 1, H, W). Inputs are normalised: disparity to zero mean / unit std, occlusion
    to [−1, 1]."""

    def __init__(self, num_blocks: int = 8, features: int = 16, expansion: int = 4) -> None:
        super().__init__()
        self.in_conv = conv3x3(4, features, bias=True)
        self.layers = nn.ModuleList([ResBlock(features, expansion) for _ in range(num_blocks)])
        self.out_conv = conv3x3(features, 1, bias=True)
        self.occ_head = nn.Sequential(*paired_conv_stack(1 + 3, features), nn.Sigmoid())

    def forward(self, disparity: Tensor, occlusion: Tensor, image: Tensor) -> tuple[Tensor, Tensor]:
        layout = _inference_layout(image)
        feat = self.in_conv(cat_channels([disparity, image], layout))
        for block in self.layers:
            feat = block(feat, disparity)
        refined = disparity + self.out_conv(feat).contiguous()
        return refined, self.occ_head(cat_channels([occlusion, image], layout)).contiguous()


def _inference_layout(x: Tensor) -> torch.memory_format:
    """Channels-last for float32 CPU inference, where oneDNN's convolutions with these few channels
    (4 to 64) run about twice as fast on it (measured); the default layout otherwise."""
    inference = x.device.type == "cpu" and x.dtype == torch.float32 and not torch.is_grad_enabled()
    return torch.channels_last if inference else torch.contiguous_format


def _layout_of(x: Tensor) -> torch.memory_format:
    channels_last = x.is_contiguous(memory_format=torch.channels_last) and not x.is_contiguous()
    return torch.channels_last if channels_last else torch.contiguous_format
