"""PSMNet's residual trunk to 1/4 resolution, shared by PSMNet's SPP features and PCWNet's pyramid.

Image (B, 3, H, W) → ``firstconv`` (three 3×3 conv-BN-activation units, the first with stride 2) →
``layer1`` (3 blocks, 32 ch) → ``layer2`` (16 blocks, 64 ch, stride 2: 1/4) → ``layer3`` (3 blocks,
128 ch) → ``layer4`` (3 blocks, 128 ch, dilation 2). With ReLU these are exactly the first five
stages of PSMNet (and GwcNet), under the same state-dict names.
"""

from __future__ import annotations

from torch import Tensor, nn

from .layers import ActivationFactory, conv_bn_2d, residual_stage, with_activation

TRUNK_MODULES = ("firstconv", "layer1", "layer2", "layer3", "layer4")


class ResidualTrunk(nn.Module):
    """Base class of a feature extractor that starts with PSMNet's trunk (:data:`TRUNK_MODULES`).

    A subclass calls ``super().__init__(activation, fold)`` before adding its own modules, so the
    trunk's parameters come first in the state dict and in the random initialisation, as in the
    official models.

    Args:
        activation: constructor of the trunk's activation (PSMNet: ReLU, PCWNet: Mish).
        fold: fold each BatchNorm into its convolution in eval mode (see ``ConvBN``).
    """

    def __init__(self, activation: ActivationFactory, fold: bool = True) -> None:
        super().__init__()
        self.firstconv = with_activation(
            conv_bn_2d(3, 32, 3, stride=2, fold=fold), conv_bn_2d(32, 32, 3, fold=fold),
            conv_bn_2d(32, 32, 3, fold=fold), activation=activation,
        )
        self.layer1 = residual_stage(32, 32, 3, activation=activation, fold=fold)
        self.layer2 = residual_stage(32, 64, 16, stride=2, activation=activation, fold=fold)
        self.layer3 = residual_stage(64, 128, 3, activation=activation, fold=fold)
        self.layer4 = residual_stage(128, 128, 3, dilation=2, activation=activation, fold=fold)

    def trunk(self, image: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """Image (B, 3, H, W), H and W multiples of 4 → the outputs of ``layer2`` (B, 64, H/4, W/4),
        ``layer3`` (B, 128, H/4, W/4) and ``layer4`` (B, 128, H/4, W/4)."""
        quarter_a = self.layer2(self.layer1(self.firstconv(image)))
        quarter_b = self.layer3(quarter_a)
        return quarter_a, quarter_b, self.layer4(quarter_b)
