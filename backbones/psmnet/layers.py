"""PSMNet's units: the shared conv-BN blocks of :mod:`evidential_fusion_backbones.common.layers` with PSMNet's choices.

PSMNet activates with an in-place ReLU and runs conv-then-BN as written (``fold=False``: the
published arithmetic, which the bundled evidence head was fitted on). Parameter names are the shared
ones (``Sequential(conv, bn)``), which are the public checkpoints'.
"""

from __future__ import annotations

from functools import partial

from torch import nn

from evidential_fusion_backbones.common import layers as common

relu = partial(nn.ReLU, inplace=True)
"""PSMNet's activation constructor."""
conv_bn = partial(common.conv_bn_2d, fold=False)
"""(B, C_in, H, W) → (B, C_out, H/s, W/s) conv-BN: ``conv_bn(in, out, kernel_size, stride, dilation)``."""
conv_bn_3d = partial(common.conv_bn_3d, fold=False)
"""(B, C_in, D, H, W) → (B, C_out, D/s, H/s, W/s) 3×3×3 conv-BN: ``conv_bn_3d(in, out, stride=s)``."""
deconv_bn_3d = partial(common.upconv_bn_3d, fold=False)
"""(B, C_in, D, H, W) → (B, C_out, 2D, 2H, 2W) transposed conv-BN: ``deconv_bn_3d(in, out)``."""
