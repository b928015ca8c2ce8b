"""Full-resolution disparity refinement of the PCWNet branch.

The fused disparity δ warps the right refinement features to the left view; a 146-channel map
(feature difference, left features, an embedding of δ, δ itself and a ±24 column correlation) goes
through a dilated 2-D network that predicts a residual added to δ.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from evidential_fusion_backbones.common.layers import cat_channels, conv_bn_2d, residual_stage, with_activation

from .cost_volume import refinement_correlation
from .features import REFINE_CHANNELS

CORRELATION_RADIUS = 24
# feature difference + left features + disparity embedding + disparity + correlation offsets
REFINE_INPUT_CHANNELS = 3 * REFINE_CHANNELS + 1 + (2 * CORRELATION_RADIUS + 1)
# coverage below which a warped pixel is treated as out of view (the official threshold)
WARP_COVERAGE_THRESHOLD = 0.999


def warp_to_left(right: Tensor, disparity: Tensor) -> Tensor:
    """Sample ``right`` (B, C, H, W) at column x − δ(x) for every left pixel; δ is (B, 1, H, W).

    Reproduces the official sampler exactly: the grid is normalised with 2x/(W−1) − 1 but sampled with
    ``align_corners=False`` (so rows are sampled between pixel centres, a half-pixel offset the trained
    weights expect), bilinear with zero padding. Pixels whose bilinear footprint is not at least
    0.999 inside the image are set to 0. Returns (B, C, H, W).
    """
    batch, _, height, width = right.shape
    columns = torch.arange(width, device=right.device, dtype=disparity.dtype).view(1, 1, width)
    rows = torch.arange(height, device=right.device, dtype=disparity.dtype).view(1, height, 1)
    grid_x = 2.0 * (columns - disparity[:, 0]) / max(width - 1, 1) - 1.0
    grid_y = (2.0 * rows / max(height - 1, 1) - 1.0).expand(batch, height, width)
    grid = torch.stack((grid_x, grid_y), dim=-1).to(right.dtype)
    sampled = F.grid_sample(right, grid, mode="bilinear", padding_mode="zeros", align_corners=False)
    coverage = F.grid_sample(
        torch.ones_like(right[:, :1]), grid, mode="bilinear", padding_mode="zeros", align_corners=False
    )
    inside = (coverage >= WARP_COVERAGE_THRESHOLD).to(sampled.dtype)
    return sampled * inside


def refinement_input(
    left_features: Tensor,
    right_features: Tensor,
    disparity: Tensor,
    disparity_embedding: Tensor,
    memory_format: torch.memory_format = torch.contiguous_format,
) -> Tensor:
    """Assemble the refinement net's input.

    Args:
        left_features, right_features: (B, 32, H, W) full-resolution refinement features.
        disparity: (B, 1, H, W) the fused disparity δ.
        disparity_embedding: (B, 32, H, W) a learnt embedding of δ.
        memory_format: the layout of the result (see :func:`~evidential_fusion_backbones.common.layers.cat_channels`).

    Returns:
        (B, 146, H, W): [left − warped right, left, embedding, δ, correlation(left, warped right)].
    """
    warped = warp_to_left(right_features, disparity)
    correlation = refinement_correlation(left_features, warped, CORRELATION_RADIUS)
    parts = (left_features - warped, left_features, disparity_embedding, disparity, correlation)
    del warped
    return cat_channels(parts, memory_format)


REFINE_WIDTHS = (128, 96, 64, 32)  # the official widths of conv1-4, conv5, conv6 and conv7


class RefinementNet(nn.Module):
    """Dilated residual 2-D network: (B, 146, H, W) → the disparity residual (B, 1, H, W).

    ``widths`` = (w, w5, w6, w7): channels of conv1-conv4, conv5, conv6 and conv7 (official
    :data:`REFINE_WIDTHS`; it runs at full resolution, so narrower widths cut its cost quadratically).
    """

    def __init__(self, in_channels: int = REFINE_INPUT_CHANNELS, widths: tuple[int, ...] = REFINE_WIDTHS) -> None:
        super().__init__()
        if len(widths) != 4 or min(widths) < 1:
            raise ValueError(f"refinement widths must be 4 positive channel counts, got {widths}")
        width, width5, width6, width7 = (int(w) for w in widths)
        self.conv1 = with_activation(conv_bn_2d(in_channels, width, 3))
        self.conv2 = with_activation(conv_bn_2d(width, width, 3))
        self.conv3 = with_activation(conv_bn_2d(width, width, 3, dilation=2))
        self.conv4 = with_activation(conv_bn_2d(width, width, 3, dilation=4))
        self.conv5 = residual_stage(width, width5, 1, dilation=8)
        self.conv6 = residual_stage(width5, width6, 1, dilation=16)
        self.conv7 = residual_stage(width6, width7, 1)
        self.conv8 = nn.Conv2d(width7, 1, 3, padding=1, bias=False)

    def forward(self, x: Tensor | list[Tensor]) -> Tensor:
        """(B, 146, H, W), or a one-element list holding it, which is emptied so that the input can be
        freed after the first layer → (B, 1, H, W)."""
        if isinstance(x, list):
            parts, x = x, x[0]
            parts.clear()
        for layer in (self.conv1, self.conv2, self.conv3, self.conv4, self.conv5, self.conv6, self.conv7):
            x = layer(x)
        return self.conv8(x)


def disparity_embedding() -> nn.Sequential:
    """1×1 conv-BN-Mish lifting δ (B, 1, H, W) to (B, 32, H, W) (the official ``dispupsample``)."""
    return with_activation(conv_bn_2d(1, REFINE_CHANNELS, 1))
