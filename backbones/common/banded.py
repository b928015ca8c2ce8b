"""3×3 convolutions over full-resolution maps computed in bands of rows, for inference.

A convolution on a plain (NCHW) float tensor on the CPU first copies its input into oneDNN's blocked
layout and computes its output in that layout before copying it back: at full resolution each copy is
as large as the tensor itself. Band by band the copies stay small. A band of output rows reads its
rows and one more above and below (zeros at the image's top and bottom, as the convolution's padding);
each output pixel sums the same products in the same order, so the result is the full convolution's.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import torch
import torch.nn.functional as F
from torch import Tensor, nn

BAND_PIXELS = 8192  # pixels per band and image (32 rows at width 256, 16 at 512): its temporary copies scale with it


def band_rows(width: int) -> int:
    """Output rows per band for a map ``width`` pixels wide: about :data:`BAND_PIXELS` pixels, at least 8.

    Example:
        >>> band_rows(256), band_rows(512), band_rows(4000)
        (32, 16, 8)
    """
    return max(8, BAND_PIXELS // max(width, 1))


RowSource = Callable[[int, int], Tensor]
"""``rows(low, high)`` → rows [low, high) of a (B, C, H, W) map that is computed on demand, never whole."""


def conv3x3_in_bands(parts: Sequence[Tensor | RowSource], conv: nn.Conv2d, out: Tensor | None = None,
                     rows: int | None = None) -> Tensor:
    """``conv(torch.cat(parts, dim=1))`` for a 3×3, stride-1, padding-1, undilated, ungrouped ``conv``.

    Args:
        parts: (B, C_k, H, W) maps whose channels are concatenated (built band by band, never whole);
            a part may be a :data:`RowSource` (at least one must be a tensor: it gives B, H and W).
        conv: the convolution (its weight and bias are used).
        out: where to write the (B, C_out, H, W) result; may be ``parts[0]`` itself when it is the only
            part and has C_out channels (then it is overwritten in place, one band behind the reads).
        rows: output rows per band (default :func:`band_rows` of the width).
    Returns:
        ``out`` (a new tensor when not given).

    Example:
        >>> conv = nn.Conv2d(5, 4, 3, padding=1)
        >>> x, y = torch.randn(2, 3, 40, 9), torch.randn(2, 2, 40, 9)
        >>> expected = conv(torch.cat([x, y], dim=1))
        >>> bool(torch.allclose(conv3x3_in_bands([x, y], conv, rows=16), expected, atol=1e-6))
        True
        >>> from_rows = lambda low, high: x[:, :, low:high] * 1.0  # x's rows, as if computed on demand
        >>> bool(torch.allclose(conv3x3_in_bands([from_rows, y], conv, rows=16), expected, atol=1e-6))
        True
    """
    if conv.kernel_size != (3, 3) or conv.stride != (1, 1) or conv.padding != (1, 1) or conv.dilation != (1, 1) \
            or conv.groups != 1:
        raise ValueError(f"conv3x3_in_bands needs a plain 3×3 stride-1 padding-1 convolution, got {conv}")
    reference = next((part for part in parts if isinstance(part, Tensor)), None)
    if reference is None:
        raise ValueError("conv3x3_in_bands needs at least one tensor among its parts (for the batch and size)")
    batch, _, height, width = reference.shape
    rows = band_rows(width) if rows is None else rows
    in_place = out is not None and len(parts) == 1 and out is parts[0]
    if out is None:
        out = reference.new_empty(batch, conv.out_channels, height, width)
    saved_row = None  # in place: input row start−1, kept before its band overwrote it
    for start in range(0, height, rows):
        stop = min(height, start + rows)
        low, high = max(0, start - 1), min(height, stop + 1)
        slices = [part[:, :, low:high] if isinstance(part, Tensor) else part(low, high) for part in parts]
        band = torch.cat(slices, dim=1) if len(slices) > 1 else slices[0]
        if saved_row is not None:
            band = torch.cat([saved_row, band[:, :, 1:]], dim=2)
        band = F.pad(band, (0, 0, 1 - (start - low), 1 - (high - stop)))  # zero rows beyond the image
        result = F.conv2d(band, conv.weight, conv.bias, padding=(0, 1))
        if in_place:
            saved_row = reference[:, :, stop - 1 : stop].clone()
        out[:, :, start:stop] = result
    return out
