"""Padding a stereo pair without shifting its disparities."""

from __future__ import annotations

import torch.nn.functional as F
from torch import Tensor


def pad_top_right(image: Tensor, multiple: int) -> tuple[Tensor, int, int]:
    """Zero-pad (..., H, W) at the top and on the right to multiples of ``multiple``.

    Returns (padded, top, right). Padding on the left would shift every disparity, so it never is.
    """
    height, width = image.shape[-2:]
    top, right = -height % multiple, -width % multiple
    if top or right:
        image = F.pad(image, (0, right, top, 0))
    return image, top, right
