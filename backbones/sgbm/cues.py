"""What the SGBM branch's evidence head sees: per-pixel cues of how far a semi-global match can be trusted.

A classical matcher fails in ways it can partly see itself: OpenCV's SGBM rejects matches that fail its
left-right check, its uniqueness test or its speckle filter; around rejected matches and in textureless
areas its accepted matches are less reliable too, and a disparity that varies strongly in a small window
marks a depth edge, where block matching fattens foreground objects. These cues do not depend on what
the images show, which is why they carry over from generated scenes to real ones better than learnt
features do.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor

#: The cue channels, in order (:func:`matching_cues`).
CUE_NAMES = ("rejected", "rejected_7x7", "rejected_21x21", "log_disparity_std_5x5", "log_gradient_5x5",
             "log_gradient_15x15", "disparity_over_range")
_SOBEL_X = torch.tensor([[-1.0, 0.0, 1.0], [-2.0, 0.0, 2.0], [-1.0, 0.0, 1.0]])


def box_mean(maps: Tensor, size: int) -> Tensor:
    """Mean over a ``size``×``size`` window (odd) of (B, C, H, W) maps, over the pixels inside the image."""
    return F.avg_pool2d(maps, size, stride=1, padding=size // 2, count_include_pad=False)


def gradient_magnitude(gray: Tensor) -> Tensor:
    """|∇I| of (B, 1, H, W) intensities by 3×3 Sobel filters (edges replicated)."""
    kernel_x = _SOBEL_X.to(gray)
    kernels = torch.stack([kernel_x, kernel_x.T])[:, None]  # (2, 1, 3, 3)
    derivatives = F.conv2d(F.pad(gray, (1, 1, 1, 1), mode="replicate"), kernels)
    return derivatives.pow(2).sum(dim=1, keepdim=True).sqrt()


def matching_cues(matches: Tensor, filled: Tensor, gray: Tensor, max_disparity: float) -> Tensor:
    """The cues of :data:`CUE_NAMES` as (B, 7, H, W) float32.

    Args:
        matches: (B, H, W) SGBM disparities, NaN where SGBM rejected the match.
        filled: (B, H, W) the same with rejected pixels filled (the branch's disparity).
        gray: (B, H, W) the left image's intensities, 0–255.
        max_disparity: the matcher's search range in px (scales the disparity cue to about [0, 1]).

    Example:
        >>> matches = torch.full((1, 8, 10), 3.0)
        >>> matches[0, :, :2] = float("nan")  # rejected at the left border
        >>> cues = matching_cues(matches, torch.nan_to_num(matches, 3.0), torch.zeros(1, 8, 10), 16.0)
        >>> cues.shape, round(float(cues[0, 0].mean()), 6), float(cues[0, -1, 0, 5])
        (torch.Size([1, 7, 8, 10]), 0.2, 0.1875)
    """
    rejected = torch.isnan(matches).float()[:, None]
    disparity = filled.float()[:, None]
    mean, mean_square = box_mean(disparity, 5), box_mean(disparity * disparity, 5)
    spread = (mean_square - mean * mean).clamp_min(0).sqrt()
    log_gradient = torch.log1p(gradient_magnitude(gray.float()[:, None]))
    return torch.cat([rejected, box_mean(rejected, 7), box_mean(rejected, 21), torch.log1p(spread),
                      box_mean(log_gradient, 5) / 5, box_mean(log_gradient, 15) / 5, disparity / max_disparity],
                     dim=1)
