"""PCWNet's 2-D feature pyramid (the truncated variant used by ELFNet: levels 1/4, 1/8 and 1/16).

A residual trunk (stem at 1/2, then residual stages down to 1/16) feeds three kinds of outputs per
image: 320-channel features for group-wise correlation and 12-channel features for the concatenation
volume at each of the three levels, and a 32-channel 1/4-resolution feature for the refinement net.
Attribute names follow the official checkpoint (``layer7`` is the 1/16 stage; there is no ``layer6``).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from evidential_fusion_backbones.common.layers import (
    ConvBN,
    activation_factory,
    conv_bn_2d,
    residual_stage,
    with_activation,
)
from evidential_fusion_backbones.common.trunk import TRUNK_MODULES, ResidualTrunk

from .layers import projection_head_2d, use_channels_last

CORRELATION_CHANNELS = 320
CONCAT_CHANNELS = 12
REFINE_CHANNELS = 32


@dataclass(frozen=True)
class PyramidFeatures:
    """Features of one image. ``correlation[i]`` (B, 320, H/4·2⁻ⁱ, W/4·2⁻ⁱ) and ``concat[i]``
    (B, 12, same) for the levels i = 0, 1, 2 (1/4, 1/8, 1/16); ``refine`` (B, 32, H/4, W/4)."""

    correlation: tuple[Tensor, Tensor, Tensor]
    concat: tuple[Tensor, Tensor, Tensor]
    refine: Tensor

    def split(self, size: int) -> tuple[PyramidFeatures, PyramidFeatures]:
        """Features of a batch of 2·size images → those of the first and of the last ``size``."""

        def part(index: int) -> PyramidFeatures:
            def take(x: Tensor) -> Tensor:
                return x[index * size : (index + 1) * size]

            return PyramidFeatures(
                correlation=tuple(map(take, self.correlation)),  # type: ignore[arg-type]
                concat=tuple(map(take, self.concat)),  # type: ignore[arg-type]
                refine=take(self.refine),
            )

        return part(0), part(1)


PYRAMID_CHANNELS = (192, 256)  # layer5 (1/8) and layer7 (1/16) in ELFNet


class FeatureExtractor(ResidualTrunk):
    """Image (B, 3, H, W), H and W multiples of 16 → :class:`PyramidFeatures`.

    Args:
        trunk_activation: activation of the trunk up to 1/4 resolution (:data:`TRUNK_MODULES`),
            ``"mish"`` as in PCWNet, or ``"relu"``: the trunk is then exactly PSMNet's (and GwcNet's)
            first five stages, so their pretrained weights load into it unchanged.
        freeze_trunk: keep the trunk fixed: no gradients (it runs under ``no_grad``, storing no
            activations), and its BatchNorms stay in eval mode when the model trains.
        pyramid_channels: widths of ``layer5`` (1/8) and ``layer7`` (1/16); official (192, 256).
    """

    def __init__(
        self,
        trunk_activation: str = "mish",
        freeze_trunk: bool = False,
        pyramid_channels: tuple[int, int] = PYRAMID_CHANNELS,
    ) -> None:
        super().__init__(activation_factory(trunk_activation))
        self.freeze_trunk = bool(freeze_trunk)
        if len(pyramid_channels) != 2 or min(pyramid_channels) < 1:
            raise ValueError(f"pyramid_channels must be two positive widths, got {pyramid_channels}")
        eighth, sixteenth = (int(c) for c in pyramid_channels)
        self.layer5 = residual_stage(128, eighth, 3, stride=2)  # 1/8
        self.layer7 = residual_stage(eighth, sixteenth, 3, stride=2)  # 1/16

        quarter_channels = 64 + 128 + 128  # layer2, layer3 and layer4 side by side
        self.gw2 = projection_head_2d(eighth, CORRELATION_CHANNELS, CORRELATION_CHANNELS)
        self.gw3 = projection_head_2d(sixteenth, CORRELATION_CHANNELS, CORRELATION_CHANNELS)
        self.layer11 = projection_head_2d(quarter_channels, CORRELATION_CHANNELS, CORRELATION_CHANNELS)
        self.layer_refine = with_activation(conv_bn_2d(quarter_channels, 128, 3), conv_bn_2d(128, REFINE_CHANNELS, 1))
        self.lastconv = projection_head_2d(quarter_channels, 128, CONCAT_CHANNELS)
        self.concat2 = projection_head_2d(eighth, 128, CONCAT_CHANNELS)
        self.concat3 = projection_head_2d(sixteenth, 128, CONCAT_CHANNELS)
        if self.freeze_trunk:
            for name in TRUNK_MODULES:
                getattr(self, name).requires_grad_(False)

    def train(self, mode: bool = True) -> FeatureExtractor:
        """Training mode leaves a frozen trunk in eval mode (running statistics), computing conv-then-BN
        as written (no folding: training results do not depend on that inference optimisation)."""
        super().train(mode)
        if self.freeze_trunk:
            for name in TRUNK_MODULES:
                getattr(self, name).eval()
                for module in getattr(self, name).modules():
                    if isinstance(module, ConvBN):
                        module.fold = not mode
        return self

    def trunk(self, image: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """Image (B, 3, H, W) → the 1/4-resolution outputs of ``layer2``, ``layer3`` and ``layer4``
        (B, 64 / 128 / 128, H/4, W/4); no gradients reach a frozen trunk."""
        with torch.set_grad_enabled(torch.is_grad_enabled() and not self.freeze_trunk):
            return super().trunk(image)

    def forward(self, image: Tensor) -> PyramidFeatures:
        if use_channels_last(self.training, image):
            image = image.contiguous(memory_format=torch.channels_last)
        quarter_a, quarter_b, quarter_c = self.trunk(image)
        eighth = self.layer5(quarter_c)
        sixteenth = self.layer7(eighth)
        quarter = torch.cat((quarter_a, quarter_b, quarter_c), dim=1)
        return PyramidFeatures(
            correlation=(self.layer11(quarter).contiguous(), self.gw2(eighth).contiguous(),
                         self.gw3(sixteenth).contiguous()),
            concat=(self.lastconv(quarter).contiguous(), self.concat2(eighth).contiguous(),
                    self.concat3(sixteenth).contiguous()),
            refine=self.layer_refine(quarter).contiguous(),
        )
