"""PSMNet's 2-D feature extractor: a residual CNN at 1/4 resolution with spatial pyramid pooling (SPP).

Image (B, 3, H, W) → features (B, 32, H/4, W/4):

1. ``firstconv``: three 3×3 conv-BN-ReLU units (the first with stride 2);
2. ``layer1``–``layer4``: residual stages (32 ch; 64 ch at stride 2; 128 ch; 128 ch dilated by 2);
3. ``branch1``–``branch4``: average pooling over 64, 32, 16 and 8 pixel windows of the 1/4-resolution
   map, a 1×1 conv-BN-ReLU to 32 channels, bilinear upsampling back (``align_corners=True``, the
   behaviour the weights were trained with);
4. ``lastconv``: the concatenation [layer2, layer4, branch4, branch3, branch2, branch1] (320 ch) →
   3×3 conv-BN-ReLU (128 ch) → 1×1 conv (32 ch).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from evidential_fusion_backbones.common.trunk import ResidualTrunk

from .layers import conv_bn, relu

FEATURE_CHANNELS = 32
POOL_WINDOWS = (64, 32, 16, 8)  # branch1 .. branch4, in pixels of the 1/4-resolution map


class WindowAveragePool(nn.Module):
    """Average pooling over non-overlapping ``window``×``window`` tiles (the remainder is dropped).

    The official network needs the 1/4-resolution map to be at least ``window`` pixels in each
    direction (input ≥ 256 px for the 64-pixel branch). Here a smaller map is pooled over its whole
    extent along that direction instead, so small crops run; for inputs the official code accepts the
    result is identical. Shapes: (B, C, h, w) → (B, C, ⌊h/k_h⌋, ⌊w/k_w⌋), k = min(window, size).
    """

    def __init__(self, window: int) -> None:
        super().__init__()
        self.window = int(window)

    def forward(self, x: Tensor) -> Tensor:
        kernel = (min(self.window, x.shape[-2]), min(self.window, x.shape[-1]))
        return F.avg_pool2d(x, kernel, stride=kernel)

    def extra_repr(self) -> str:
        return f"window={self.window}"


def _pyramid_branch(window: int, channels: int) -> nn.Sequential:
    """pool (index 0) → 1×1 conv-BN (index 1) → ReLU (index 2)."""
    return nn.Sequential(WindowAveragePool(window), conv_bn(channels, 32, 1), relu())


class SPPFeatureExtractor(ResidualTrunk):
    """The feature tower shared by the left and right images: (B, 3, H, W) → (B, 32, H/4, W/4).

    H and W should be multiples of 4 (PSMNet itself needs multiples of 16). The trunk
    (``firstconv``, ``layer1``–``layer4``) is :class:`~evidential_fusion_backbones.common.trunk.ResidualTrunk`
    with ReLU.
    """

    def __init__(self) -> None:
        super().__init__(relu, fold=False)
        self.branch1 = _pyramid_branch(POOL_WINDOWS[0], 128)
        self.branch2 = _pyramid_branch(POOL_WINDOWS[1], 128)
        self.branch3 = _pyramid_branch(POOL_WINDOWS[2], 128)
        self.branch4 = _pyramid_branch(POOL_WINDOWS[3], 128)
        self.lastconv = nn.Sequential(
            conv_bn(64 + 128 + 4 * 32, 128, 3), relu(),
            nn.Conv2d(128, FEATURE_CHANNELS, 1, bias=False),
        )

    def forward(self, image: Tensor) -> Tensor:
        quarter, _, deep = self.trunk(image)  # (B, 64, H/4, W/4), layer3's output, (B, 128, H/4, W/4)
        size = deep.shape[-2:]
        pooled = [
            F.interpolate(branch(deep), size=size, mode="bilinear", align_corners=True)
            for branch in (self.branch4, self.branch3, self.branch2, self.branch1)
        ]
        return self.lastconv(torch.cat([quarter, deep, *pooled], dim=1))
