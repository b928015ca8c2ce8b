"""Two building blocks STTR needs beyond stock PyTorch layers.

* :class:`PairBatchNorm2d`: the official STTR BatchNorm keeps no running statistics and normalises with
  the statistics of the batch it sees, which is ``cat([left, right])``. At batch size 1 that is "the
  statistics of one stereo pair"; this layer computes exactly that *for every pair of a batch
  separately*, so a sample's output never depends on the other samples.
* :class:`WeightNormConv2d`: a 2-D convolution with weight normalisation (weight = g·v/‖v‖ per output
  channel), whose parameters are named ``weight_g`` / ``weight_v`` like the official checkpoints'.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import Tensor, nn

BATCHNORM_EPS = 1e-5


class PairBatchNorm2d(nn.Module):
    """BatchNorm2d over each stereo pair: input ``(2B, C, H, W)`` = B left images then B right images.

    Sample ``b`` is normalised per channel with the biased mean/variance over its own left and right
    maps (indices ``b`` and ``B + b``), then scaled by ``weight`` and shifted by ``bias``. This is the
    official layer's batch-of-one behaviour, in train and eval mode alike (it has no running statistics).

    State: ``weight`` (C), ``bias`` (C) and a ``num_batches_tracked`` buffer that is kept only for
    checkpoint compatibility (it is never updated, as in the official model).

    Args:
        inplace: without autograd, normalise a contiguous input in place (the layers after a
            convolution do: nothing else reads a convolution's output), which saves a buffer.
    """

    def __init__(self, num_features: int, eps: float = BATCHNORM_EPS, inplace: bool = False) -> None:
        super().__init__()
        self.num_features = num_features
        self.eps = eps
        self.inplace = inplace
        self.weight = nn.Parameter(torch.ones(num_features))
        self.bias = nn.Parameter(torch.zeros(num_features))
        self.register_buffer("num_batches_tracked", torch.tensor(0, dtype=torch.long))

    def forward(self, x: Tensor) -> Tensor:
        """(2B, C, H, W) → (2B, C, H, W)."""
        stacked, channels = x.shape[0], x.shape[1]
        if stacked % 2:
            raise ValueError(f"PairBatchNorm2d expects stacked left/right images (2B, C, H, W), got {tuple(x.shape)}")
        pairs = stacked // 2
        if self.inplace and x.is_contiguous() and not (x.requires_grad and torch.is_grad_enabled()):
            return self._normalise_in_place(x, pairs)
        if pairs == 1:
            return F.batch_norm(x, None, None, self.weight, self.bias, True, 0.0, self.eps)
        # (2B, C, H, W) viewed as (2, B·C, H, W): one "channel" per (sample, channel), reduced over the
        # two images and all pixels, i.e. the batch-of-one statistics of every pair at once.
        per_pair = x.reshape(2, pairs * channels, *x.shape[2:])
        out = F.batch_norm(
            per_pair, None, None, self.weight.repeat(pairs), self.bias.repeat(pairs), True, 0.0, self.eps
        )
        return out.view(x.shape)

    def _normalise_in_place(self, x: Tensor, pairs: int) -> Tensor:
        """Batch norm's own training-mode kernel on the same (2, B·C, H, W) view as :meth:`forward`,
        written over its input, so bit-identical to the out-of-place path (it gathers the statistics
        before transforming element by element); an ulp off there can flip STTR's disparity mode."""
        per_pair = x.view(2, pairs * self.num_features, *x.shape[2:])
        # the kernel keeps its statistics in the parameters' dtype (float32 for a bf16 input under autocast)
        statistics = self.weight.new_empty(pairs * self.num_features), self.weight.new_empty(pairs * self.num_features)
        torch.ops.aten.native_batch_norm.out(
            per_pair, self.weight.repeat(pairs), self.bias.repeat(pairs), None, None, True, 0.0, self.eps,
            out=per_pair, save_mean=statistics[0], save_invstd=statistics[1],
        )
        return x

    def extra_repr(self) -> str:
        inplace = ", inplace=True" if self.inplace else ""
        return f"{self.num_features}, eps={self.eps}, statistics=per stereo pair{inplace}"


class WeightNormConv2d(nn.Module):
    """Conv2d whose kernel is ``weight_g · weight_v / ‖weight_v‖`` (norm over all but the output dim).

    Parameters, in the official state-dict order: ``bias`` (out), ``weight_g`` (out, 1, 1, 1),
    ``weight_v`` (out, in, k, k). Shapes: (B, in, H, W) → (B, out, H, W) with ``padding = k // 2``.
    """

    def __init__(self, in_channels: int, out_channels: int, kernel_size: int = 3) -> None:
        super().__init__()
        self.padding = kernel_size // 2
        self.bias = nn.Parameter(torch.zeros(out_channels))
        self.weight_g = nn.Parameter(torch.ones(out_channels, 1, 1, 1))
        self.weight_v = nn.Parameter(torch.empty(out_channels, in_channels, kernel_size, kernel_size))
        self.reset_parameters()

    def reset_parameters(self) -> None:
        """Default Conv2d initialisation of the direction; the magnitude starts at its norm; bias 0."""
        nn.init.kaiming_uniform_(self.weight_v, a=math.sqrt(5))
        with torch.no_grad():
            self.weight_g.copy_(self._direction_norm())
            self.bias.zero_()

    def _direction_norm(self) -> Tensor:
        return self.weight_v.norm(p=2, dim=(1, 2, 3), keepdim=True)

    @property
    def weight(self) -> Tensor:
        """The effective kernel (out, in, k, k)."""
        return self.weight_v * (self.weight_g / self._direction_norm())

    def forward(self, x: Tensor) -> Tensor:
        return F.conv2d(x, self.weight, self.bias, padding=self.padding)

    def extra_repr(self) -> str:
        out, inp, k, _ = self.weight_v.shape
        return f"{inp}, {out}, kernel_size={k}, weight_norm=dim 0"


def conv3x3(in_channels: int, out_channels: int, stride: int = 1, bias: bool = False) -> nn.Conv2d:
    """3×3 convolution with padding 1."""
    return nn.Conv2d(in_channels, out_channels, kernel_size=3, stride=stride, padding=1, bias=bias)


# output parity → the 3×3 transposed-conv kernel taps it receives, in correlation order over the padded input
_PARITY_TAPS = ((0, [2, 0]), (1, [1]))


class SubpixelConvTranspose2d(nn.ConvTranspose2d):
    """3×3, stride-2, unpadded transposed convolution computed as four ordinary convolutions.

    Output pixel (2m + a, 2n + c) only receives the kernel taps of its parity class (a, c): rows
    {2, 0} of the kernel for even a (input rows m−1, m), row {1} for odd a (input row m), and likewise
    for columns. Each class is a small dense convolution over the input (2×2, 2×1, 1×2 and 1×1 taps,
    9 in all: the same arithmetic as the transposed convolution), and the four results are interleaved.
    On CPU this runs faster than the native transposed convolution. Parameters and shapes are
    ``nn.ConvTranspose2d``'s: (N, Cin, h, w) → (N, Cout, 2h + 1, 2w + 1).
    """

    def __init__(self, in_channels: int, out_channels: int, bias: bool = True) -> None:
        super().__init__(in_channels, out_channels, kernel_size=3, stride=2, bias=bias)

    def forward(self, x: Tensor, output_size: list[int] | None = None) -> Tensor:
        batch, _, height, width = x.shape
        kernel = self.weight.transpose(0, 1)  # (Cout, Cin, 3, 3)
        padded = F.pad(x, (1, 1, 1, 1))  # even outputs read input rows m−1 and m; odd ones only m
        out = x.new_empty(batch, self.out_channels, 2 * height + 1, 2 * width + 1)
        for row_parity, row_taps in _PARITY_TAPS:
            rows = slice(row_parity, height + 2 - row_parity)
            for col_parity, col_taps in _PARITY_TAPS:
                cols = slice(col_parity, width + 2 - col_parity)
                taps = kernel[:, :, row_taps][:, :, :, col_taps]
                out[..., row_parity::2, col_parity::2] = F.conv2d(padded[..., rows, cols], taps, self.bias)
        return out


def subpixel_rows(up: SubpixelConvTranspose2d, x: Tensor, start: int, stop: int) -> Tensor:
    """Output rows [start, stop) of ``up(x)``, computed from only the input rows they read.

    Output row 2m reads input rows m−1 and m, row 2m+1 row m. So the layer runs on input rows
    [⌊start/2⌋−1, ⌊(stop−1)/2⌋] (clipped to the image) and keeps the rows whose inputs all lie in that
    band or beyond the image edge, where the zero padding is the full layer's own. Each kept pixel sums
    the same products in the same order as in ``up(x)``. (N, Cin, h, w) → (N, Cout, stop−start, 2w+1).
    """
    low, high = max(0, start // 2 - 1), min(x.shape[-2], (stop - 1) // 2 + 1)
    return up(x[..., low:high, :])[..., start - 2 * low : stop - 2 * low, :]


def paired_conv_stack(in_channels: int, features: int) -> list[nn.Module]:
    """WN-conv → WN-conv → ReLU → WN-conv → WN-conv → ReLU → conv to one channel (3×3 throughout):
    the shape of STTR's occlusion head and of ELFNet's evidence heads (indices 0-6 as in the
    official checkpoints). (B, in_channels, h, w) → (B, 1, h, w)."""
    return [
        WeightNormConv2d(in_channels, features),
        WeightNormConv2d(features, features),
        nn.ReLU(inplace=True),
        WeightNormConv2d(features, features),
        WeightNormConv2d(features, features),
        nn.ReLU(inplace=True),
        conv3x3(features, 1, bias=True),
    ]
