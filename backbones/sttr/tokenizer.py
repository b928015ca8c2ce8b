"""STTR's expanding feature path: DenseNet blocks and transposed convolutions back to full resolution.

From the backbone's [images, 1/4, 1/8, 1/16] maps (stacked pairs, (2B, ·, ·, ·)) to one
(2B, hidden_dim, H, W) feature map:

    1/16 → dense block (bottleneck) → 16 ch
         → up ×2, cat 1/8 maps  → dense block → 16 ch
         → up ×2, cat 1/4 maps  → dense block → 16 ch
         → up ×4 (convT, BN, convT), cat images → double conv → hidden_dim

Each dense block is followed by keeping only the channels it grew (growth_rate × layers).
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

from ..common.banded import RowSource, conv3x3_in_bands
from .layers import PairBatchNorm2d, SubpixelConvTranspose2d, conv3x3, subpixel_rows

GROWTH_RATE = 4
LAYERS_PER_BLOCK = 4
BOTTLENECK_FACTOR = 4  # a dense layer's 1×1 conv has BOTTLENECK_FACTOR × growth_rate channels


class DenseLayer(nn.Module):
    """BN → ReLU → 1×1 conv → BN → ReLU → 3×3 conv; (2B, Cin, H, W) → (2B, growth_rate, H, W)."""

    def __init__(self, in_channels: int, growth_rate: int = GROWTH_RATE) -> None:
        super().__init__()
        width = BOTTLENECK_FACTOR * growth_rate
        self.norm1 = PairBatchNorm2d(in_channels)
        self.relu1 = nn.ReLU(inplace=True)
        self.conv1 = nn.Conv2d(in_channels, width, kernel_size=1, bias=False)
        self.norm2 = PairBatchNorm2d(width, inplace=True)  # after conv1: nothing else reads it
        self.relu2 = nn.ReLU(inplace=True)
        self.conv2 = conv3x3(width, growth_rate)

    def forward(self, x: Tensor) -> Tensor:
        hidden = self.conv1(self.relu1(self.norm1(x)))
        return self.conv2(self.relu2(self.norm2(hidden)))


class DenseBlock(nn.Module):
    """Dense layers ``denselayer1..N``, each fed the block input and all earlier layers' outputs.

    Returns only the grown features: (2B, Cin, H, W) → (2B, N·growth_rate, H, W).
    """

    def __init__(self, in_channels: int, num_layers: int = LAYERS_PER_BLOCK, growth_rate: int = GROWTH_RATE) -> None:
        super().__init__()
        for index in range(num_layers):
            self.add_module(f"denselayer{index + 1}", DenseLayer(in_channels + index * growth_rate, growth_rate))

    def forward(self, x: Tensor) -> Tensor:
        grown: list[Tensor] = []
        for layer in self.children():
            grown.append(layer(torch.cat([x, *grown], dim=1) if grown else x))
        return torch.cat(grown, dim=1)


def center_crop(x: Tensor, height: int, width: int) -> Tensor:
    """The centred height×width window of (N, C, H', W') (offset ⌊(H'−height)/2⌋, ⌊(W'−width)/2⌋)."""
    top = (x.shape[-2] - height) // 2
    left = (x.shape[-1] - width) // 2
    return x[..., top : top + height, left : left + width]


class TransitionUp(nn.Module):
    """Upsample ×2 (one 3×3 stride-2 transposed conv) or ×4 (convT → BN → convT), centre-crop to the
    skip connection's size and concatenate it: (2B, Cin, h, w), (2B, Cs, H, W) → (2B, Cout + Cs, H, W)."""

    def __init__(self, in_channels: int, out_channels: int, scale: int = 2) -> None:
        super().__init__()
        if scale == 2:
            self.convTrans: nn.Module = SubpixelConvTranspose2d(in_channels, out_channels)
        elif scale == 4:
            self.convTrans = nn.Sequential(
                SubpixelConvTranspose2d(in_channels, out_channels, bias=False),
                PairBatchNorm2d(out_channels, inplace=True),
                SubpixelConvTranspose2d(out_channels, out_channels),
            )
        else:
            raise ValueError(f"TransitionUp supports scale 2 or 4, got {scale}")

    def forward(self, x: Tensor, skip: Tensor) -> Tensor:
        up = center_crop(self.convTrans(x), skip.shape[-2], skip.shape[-1])
        return torch.cat([up, skip], dim=1)

    def row_source(self, x: Tensor, skip: Tensor) -> RowSource:
        """The cropped upsampled map (before the concatenation with ``skip``) as a row source: rows
        [low, high) of the (2B, Cout, H, W) map, each band computed from the input rows it needs by
        the last transposed conv (:func:`~evidential_fusion_backbones.sttr.layers.subpixel_rows`; for ×4, the first
        transposed conv and the BN run whole, at half resolution)."""
        stages = list(self.convTrans) if isinstance(self.convTrans, nn.Sequential) else [self.convTrans]
        for stage in stages[:-1]:
            x = stage(x)
        last = stages[-1]
        height, width = skip.shape[-2:]
        top, left = (2 * x.shape[-2] + 1 - height) // 2, (2 * x.shape[-1] + 1 - width) // 2  # as center_crop

        def rows(low: int, high: int) -> Tensor:
            return subpixel_rows(last, x, low + top, high + top)[..., left : left + width]

        return rows


class DoubleConv(nn.Module):
    """(3×3 conv → BN → ReLU) × 2 at full resolution; (2B, Cin, H, W) → (2B, C, H, W).

    With autograd off it can take its input as a list of channel parts, tensors or row sources
    (concatenated band by band, never whole), which it empties after the first convolution so that
    they can be freed; the convolutions then run in bands of rows
    (:func:`~evidential_fusion_backbones.common.banded.conv3x3_in_bands`, the second one in place), and the batch norms
    and ReLUs in place.
    """

    def __init__(self, in_channels: int, out_channels: int) -> None:
        super().__init__()
        self.double_conv = nn.Sequential(
            conv3x3(in_channels, out_channels),
            PairBatchNorm2d(out_channels, inplace=True),
            nn.ReLU(inplace=True),
            conv3x3(out_channels, out_channels),
            PairBatchNorm2d(out_channels, inplace=True),
            nn.ReLU(inplace=True),
        )

    def forward(self, x: Tensor | list[Tensor | RowSource]) -> Tensor:
        if isinstance(x, Tensor):
            x = [x]
        if torch.is_grad_enabled():  # autograd: whole tensors, nothing overwritten in place
            return self.double_conv(torch.cat(x, dim=1) if len(x) > 1 else x[0])
        conv1, norm1, relu1, conv2, norm2, relu2 = self.double_conv
        hidden = conv3x3_in_bands(x, conv1)
        x.clear()  # the caller's parts (a full-resolution concatenation's worth) can go now
        hidden = relu1(norm1(hidden))
        return relu2(norm2(conv3x3_in_bands([hidden], conv2, out=hidden)))


class Tokenizer(nn.Module):
    """Expand the backbone pyramid to (2B, hidden_dim, H, W) features (see the module docstring)."""

    def __init__(
        self,
        hidden_dim: int = 128,
        backbone_channels: tuple[int, int, int] = (64, 128, 128),
        growth_rate: int = GROWTH_RATE,
        layers_per_block: int = LAYERS_PER_BLOCK,
    ) -> None:
        super().__init__()
        quarter, eighth, sixteenth = backbone_channels
        grown = growth_rate * layers_per_block
        self.bottle_neck = DenseBlock(sixteenth, layers_per_block, growth_rate)
        self.up = nn.ModuleList(
            [TransitionUp(grown, grown), TransitionUp(grown, grown), TransitionUp(grown, hidden_dim, scale=4)]
        )
        self.dense_block = nn.ModuleList(
            [
                DenseBlock(grown + eighth, layers_per_block, growth_rate),
                DenseBlock(grown + quarter, layers_per_block, growth_rate),
                DoubleConv(hidden_dim + 3, hidden_dim),
            ]
        )

    def forward(self, pyramid: list[Tensor]) -> Tensor:
        """[images, 1/4, 1/8, 1/16] → (2B, hidden_dim, H, W)."""
        images, quarter, eighth, sixteenth = pyramid
        x = self.bottle_neck(sixteenth)
        for up, block, skip in zip(self.up[:2], self.dense_block[:2], (eighth, quarter)):
            x = block(up(x, skip))
        if torch.is_grad_enabled():
            return self.dense_block[2](self.up[2](x, images))
        # Inference at full resolution: the upsampled map is made band by band as the double conv
        # reads it, so neither it nor its concatenation with the images ever exists whole.
        parts: list[Tensor | RowSource] = [self.up[2].row_source(x, images), images]
        del x
        return self.dense_block[2](parts)
