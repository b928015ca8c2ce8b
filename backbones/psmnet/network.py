"""PSMNet (Chang & Chen, CVPR 2018), stacked-hourglass version, with the public checkpoints' key names.

Pipeline for a pair whose height and width are multiples of 16:

1. :class:`~.features.SPPFeatureExtractor` on each image → (B, 32, H/4, W/4);
2. concatenation volume over D = max_disp/4 candidate disparities → (B, 64, D, H/4, W/4);
3. ``dres0`` (stem) and ``dres1`` (residual) → ``cost0``;
4. three chained hourglasses ``dres2``–``dres4``, each output plus ``cost0``;
5. ``classif1``–``classif3`` give one score per disparity; the scores are cumulative
   (cost2 += cost1, cost3 += cost2), so ``costs[2]`` is PSMNet's final volume.

PSMNet's disparity is the soft argmin of a volume: trilinear upsampling to (max_disp, H, W) with
``align_corners=True``, softmax over disparity, expectation — see :func:`soft_argmin_disparity`
(the evidential branch gets the same δ from the core's ``CostVolumeNIGHead``).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from evidential_fusion_backbones.initialization import fan_out_normal_init_

from .aggregation import AGGREGATION_CHANNELS, StackedHourglassUnit, cost_classifier, cost_residual, cost_stem
from .cost_volume import concatenation_volume
from .features import FEATURE_CHANNELS, SPPFeatureExtractor

SIZE_MULTIPLE = 16


@dataclass
class PSMNetVolumes:
    """What :class:`PSMNet` computes at 1/4 resolution (D = max_disp/4).

    Attributes:
        costs: the three classifier volumes (B, 1, D, h, w), cumulative; ``costs[-1]`` is the final one.
        aggregated: the last hourglass output plus ``cost0``, (B, 32, D, h, w): what ``classif3`` sees.
    """

    costs: tuple[Tensor, Tensor, Tensor]
    aggregated: Tensor

    @property
    def final_cost(self) -> Tensor:
        return self.costs[-1]


class PSMNet(nn.Module):
    """The plain network: ``forward(left, right)`` → :class:`PSMNetVolumes` (no padding, no regression).

    Inputs are ImageNet-normalised images (B, 3, H, W) with H and W multiples of 16. Parameter names
    equal the official ones without the ``module.`` prefix of its DataParallel checkpoints.

    Args:
        max_disp: disparity range in full-resolution pixels, a multiple of 16 (192 for the public weights).
    """

    def __init__(self, max_disp: int = 192) -> None:
        super().__init__()
        if max_disp <= 0 or max_disp % SIZE_MULTIPLE:
            raise ValueError(f"max_disp must be a positive multiple of {SIZE_MULTIPLE}, got {max_disp}")
        self.max_disp = int(max_disp)
        self.feature_extraction = SPPFeatureExtractor()
        self.dres0 = cost_stem(2 * FEATURE_CHANNELS)
        self.dres1 = cost_residual()
        self.dres2 = StackedHourglassUnit(AGGREGATION_CHANNELS)
        self.dres3 = StackedHourglassUnit(AGGREGATION_CHANNELS)
        self.dres4 = StackedHourglassUnit(AGGREGATION_CHANNELS)
        self.classif1 = cost_classifier()
        self.classif2 = cost_classifier()
        self.classif3 = cost_classifier()
        self.reset_parameters()

    @property
    def num_disparities(self) -> int:
        """D, the number of candidate disparities at 1/4 resolution."""
        return self.max_disp // 4

    def reset_parameters(self) -> None:
        """PSMNet's published initialisation
        (:func:`evidential_fusion_backbones.initialization.fan_out_normal_init_`)."""
        fan_out_normal_init_(self)

    def forward(self, left: Tensor, right: Tensor, features: tuple[Tensor, Tensor] | None = None) -> PSMNetVolumes:
        """``features``: the pair's ``feature_extraction`` outputs when the caller already has them."""
        if left.shape[-2] % SIZE_MULTIPLE or left.shape[-1] % SIZE_MULTIPLE:
            raise ValueError(
                f"PSMNet needs height and width that are multiples of {SIZE_MULTIPLE}, got "
                f"{tuple(left.shape[-2:])}; pad the images (EvidentialPSMNet does it for you)"
            )
        if features is None:
            features = (self.feature_extraction(left), self.feature_extraction(right))
        left_features, right_features = features
        volume = concatenation_volume(left_features, right_features, self.num_disparities)

        cost0 = self.dres0(volume)
        cost0 = self.dres1(cost0) + cost0
        out1, mid1, up1 = self.dres2(cost0)
        out1 = out1 + cost0
        out2, _, up2 = self.dres3(out1, skip_low=mid1, skip_mid=up1)
        out2 = out2 + cost0
        out3, _, _ = self.dres4(out2, skip_low=mid1, skip_mid=up2)
        out3 = out3 + cost0

        cost1 = self.classif1(out1)
        cost2 = self.classif2(out2) + cost1
        cost3 = self.classif3(out3) + cost2
        return PSMNetVolumes(costs=(cost1, cost2, cost3), aggregated=out3)


def soft_argmin_disparity(cost: Tensor, max_disp: int, output_size: tuple[int, int]) -> Tensor:
    """PSMNet's regression, densely: (B, 1, D, h, w) → disparity (B, H, W).

    Trilinear upsampling (``align_corners=True``) to (max_disp, H, W), softmax over disparity,
    expectation of the disparity index. Memory grows as max_disp·H·W; the evidential branch uses the
    chunked ``CostVolumeNIGHead`` instead, which gives the same values.
    """
    volume = F.interpolate(cost, size=(max_disp, *output_size), mode="trilinear", align_corners=True)[:, 0]
    probability = torch.softmax(volume, dim=1)
    disparities = torch.arange(max_disp, dtype=volume.dtype, device=volume.device).view(1, -1, 1, 1)
    return (probability * disparities).sum(dim=1)
