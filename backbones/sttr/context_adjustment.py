"""STTR's context adjustment layer (CAL): refine the upsampled disparity and occlusion with the image.

Disparity: a residual on the (per-sample normalised) disparity from a stack of WDSR-style residual
blocks, each seeing the current features and the input disparity. Occlusion: a small weight-normalised
conv net on (occlusion logit, image) with a sigmoid. Everything runs at full resolution, per pixel
neighbourhood, so samples never mix.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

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
        """x (B, F, H, W), disparity (B, 1, H, W) → (B, F, H, W)."""
        return x + self.module(torch.cat([disparity, x], dim=1))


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
        feat = self.in_conv(torch.cat([disparity, image], dim=1))
        for block in self.layers:
            feat = block(feat, disparity)
        refined = disparity + self.out_conv(feat)
        return refined, self.occ_head(torch.cat([occlusion, image], dim=1))
