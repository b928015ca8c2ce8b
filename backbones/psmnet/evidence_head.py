"""The evidential head added to PSMNet: evidence logits per disparity from PSMNet's final volumes.

PSMNet's last stage gives an aggregated volume A (B, 32, D, h, w) and the matching scores c
(B, 1, D, h, w) that ``classif3`` (plus the earlier stages) derives from it. The head predicts three
logit volumes (V_γ, V_α, V_β) that, stacked behind c, form the 4-channel volume the core's
:class:`~evidential_fusion.heads.CostVolumeNIGHead` regresses: δ = soft argmin of c (exactly PSMNet's
disparity), and each evidence logit is the expectation of V_i under the same matching distribution.

Besides A the head sees three views of the coarse matching distribution p = softmax_D(c): p itself,
and, broadcast along D, the log standard deviation of the disparity under p and the peak probability
max_D p — the classic cues of an ambiguous match, which a 3×3×3 receptive field could not see on its
own. The head has no BatchNorm, so its output never depends on the other samples of a batch.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import Tensor, nn

DISTRIBUTION_CUES = 3  # p, log std of the disparity under p, max p


def matching_distribution_cues(cost: Tensor) -> Tensor:
    """(B, 1, D, h, w) scores → (B, 3, D, h, w): [p, log σ_p (broadcast), max p (broadcast)].

    σ_p is the standard deviation of the coarse disparity index under p = softmax_D(cost), floored at
    1e-3 before the log.
    """
    probability = torch.softmax(cost, dim=2)
    index = torch.arange(cost.shape[2], dtype=cost.dtype, device=cost.device).view(1, 1, -1, 1, 1)
    mean = (probability * index).sum(dim=2, keepdim=True)
    variance = (probability * (index - mean) ** 2).sum(dim=2, keepdim=True)
    log_std = 0.5 * torch.log(variance.clamp_min(1e-6))
    peak = probability.amax(dim=2, keepdim=True)
    return torch.cat([probability, log_std.expand_as(cost), peak.expand_as(cost)], dim=1)


def _inverse_softplus(value: float) -> float:
    return value + math.log(-math.expm1(-value))


class EvidenceVolumeHead(nn.Module):
    """(aggregated (B, C, D, h, w), cost (B, 1, D, h, w)) → evidence logits (B, 3, D, h, w).

    Layers: 1×1×1 conv (C + 3 → hidden), ReLU, two 3×3×3 convs with ReLU, 1×1×1 conv to 3 channels
    (γ, α, β logits). The last conv starts at zero weight and biases that give γ = 1, α = 2, β = 1
    (aleatoric variance 1 px²) everywhere, a neutral starting point.

    Args:
        in_channels: channels of the aggregated volume (32 for PSMNet).
        hidden_channels: width of the 3-D convolutions.
    """

    def __init__(self, in_channels: int = 32, hidden_channels: int = 8) -> None:
        super().__init__()
        self.reduce = nn.Conv3d(in_channels + DISTRIBUTION_CUES, hidden_channels, 1)
        self.context = nn.Sequential(
            nn.Conv3d(hidden_channels, hidden_channels, 3, padding=1), nn.ReLU(inplace=True),
            nn.Conv3d(hidden_channels, hidden_channels, 3, padding=1), nn.ReLU(inplace=True),
        )
        self.out = nn.Conv3d(hidden_channels, 3, 1)
        nn.init.zeros_(self.out.weight)
        with torch.no_grad():
            self.out.bias.copy_(torch.tensor([_inverse_softplus(1.0)] * 3))

    def forward(self, aggregated: Tensor, cost: Tensor) -> Tensor:
        if aggregated.dim() != 5 or cost.dim() != 5 or cost.shape[1] != 1:
            raise ValueError(
                "EvidenceVolumeHead expects aggregated (B, C, D, h, w) and cost (B, 1, D, h, w), got "
                f"{tuple(aggregated.shape)} and {tuple(cost.shape)}"
            )
        features = torch.cat([aggregated, matching_distribution_cues(cost)], dim=1)
        return self.out(self.context(F.relu(self.reduce(features))))
