"""A generic evidential stereo branch around any feature encoder (timm or not).

Pipeline: pad the pair on the right and at the bottom to the encoder's size multiple → shared
:class:`~.encoder.StereoFeatureEncoder` on both images (B, C, H/4, W/4) → group-wise correlation
volume (B, G, max_disp/4, H/4, W/4) → :class:`~.aggregation.EvidentialAggregation` to a 4-channel
volume → the core's :class:`~evidential_fusion.heads.CostVolumeNIGHead` → crop to (B, H, W).
"""

from __future__ import annotations

from typing import Any

import torch.nn.functional as F
from torch import Tensor, nn

from evidential_fusion.compose import BranchOutput
from evidential_fusion.contract import InputContract
from evidential_fusion.heads import DEFAULT_MIN_EVIDENCE, CostVolumeNIGHead
from evidential_fusion.validation import validate_stereo_pair
from evidential_fusion_backbones.common.contracts import stereo_contract

from .aggregation import EvidentialAggregation
from .cost_volume import groupwise_correlation_volume
from .encoder import StereoFeatureEncoder


class GwcEvidentialBranch(nn.Module):
    """Stereo pair → :class:`~evidential_fusion.compose.BranchOutput` with any 1/4-resolution encoder.

    Args:
        encoder: maps (B, 3, H, W) to (B, C, H/4, W/4) for H, W multiples of ``encoder.size_multiple``
            (a :class:`StereoFeatureEncoder`, or any module with ``out_channels`` and ``size_multiple``).
        max_disp: disparity range; a positive multiple of 16.
        num_groups: correlation groups G (C must be divisible by G).
        volume_channels: width of the 3-D aggregation.
        min_evidence: floor after softplus in the NIG activation.
    """

    min_input_size = (1, 1)

    @property
    def input_contract(self) -> InputContract:
        """ImageNet-normalised input (the encoder maps it to its own normalisation), its range
        ``max_disp``, the Scene Flow augmentation."""
        return stereo_contract(self.max_disp)

    def __init__(
        self,
        encoder: StereoFeatureEncoder | nn.Module,
        max_disp: int = 192,
        num_groups: int = 8,
        volume_channels: int = 32,
        min_evidence: float = DEFAULT_MIN_EVIDENCE,
    ) -> None:
        super().__init__()
        if max_disp <= 0 or max_disp % 16:
            raise ValueError(f"max_disp must be a positive multiple of 16, got {max_disp}")
        if encoder.out_channels % num_groups:
            raise ValueError(f"encoder width {encoder.out_channels} is not divisible by num_groups={num_groups}")
        self.encoder = encoder
        self.max_disp = int(max_disp)
        self.num_groups = int(num_groups)
        self.aggregation = EvidentialAggregation(num_groups, volume_channels)
        self.regression = CostVolumeNIGHead(max_disp=max_disp, min_evidence=min_evidence)

    def forward(self, left: Tensor, right: Tensor, **_: Any) -> BranchOutput:
        """Normalised images (B, 3, H, W) → ``BranchOutput``: ``nig`` fields (B, H, W);
        ``extras["volume"]`` the 4-channel volume (B, 4, max_disp/4, Hp/4, Wp/4) of the padded pair
        (padding on the right and at the bottom). Other keyword arguments are ignored."""
        validate_stereo_pair(left, right, min_size=self.min_input_size)
        height, width = left.shape[-2:]
        multiple = int(self.encoder.size_multiple)
        pad = (0, -width % multiple, 0, -height % multiple)
        if any(pad):
            left, right = F.pad(left, pad), F.pad(right, pad)
        left_features, right_features = self.encoder(left), self.encoder(right)
        correlation = groupwise_correlation_volume(left_features, right_features, self.max_disp // 4, self.num_groups)
        volume = self.aggregation(correlation)
        nig = self.regression(volume, output_size=tuple(left.shape[-2:]))
        return BranchOutput(nig=nig[:, :height, :width], extras={"volume": volume})
