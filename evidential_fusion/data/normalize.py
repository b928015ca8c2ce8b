"""Mean/std normalisation of 0–255 RGB images, bit-exact with the official evaluation code of Lou et al. 2023.

x = (v − m_c)·r_c in float32, with m_c = fl32(fl32(mean_c)·255) and r_c = fl32(1/fl32(fl32(std_c)·255)).
For uint8 inputs this equals the official albumentations/cv2 pipeline for every value; the textbook
``(v/255 − mean)/std`` differs from it in the last bits of about two thirds of the values.

The mean and standard deviation are a model's (its input contract,
:meth:`evidential_fusion.contract.InputContract.preprocess`); this module assumes none.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch
from torch import Tensor


def normalization_constants(mean: Sequence[float], std: Sequence[float]) -> tuple[np.ndarray, np.ndarray]:
    """(offset m, reciprocal r), float32 arrays of 3, as defined in the module docstring.

    Example:
        >>> offset, reciprocal = normalization_constants((0.5, 0.5, 0.5), (0.25, 0.25, 0.25))
        >>> offset.tolist(), reciprocal.dtype
        ([127.5, 127.5, 127.5], dtype('float32'))
    """
    offset = np.float32(mean) * np.float32(255.0)
    reciprocal = np.float32(1.0) / (np.float32(std) * np.float32(255.0))
    return offset.astype(np.float32), reciprocal.astype(np.float32)


def normalize_images(images: Tensor | np.ndarray, mean: Sequence[float], std: Sequence[float]) -> Tensor:
    """0–255 RGB images → normalised float32 network input, ``(v/255 − mean)/std`` per channel
    (``mean``, ``std``: three values on 0–1 RGB), computed as the module docstring says.

    Accepts uint8 (or float 0–255) images shaped (H, W, 3), (B, H, W, 3) (numpy or torch, channels
    last) or (B, 3, H, W) (torch); returns (B, 3, H, W) float32 on the input's device.

    Example:
        >>> out = normalize_images(np.full((2, 3, 3), 255, np.uint8), (0.0, 0.5, 1.0), (1.0, 0.5, 1.0))
        >>> out.shape, [round(float(v), 5) for v in out[0, :, 0, 0]]
        (torch.Size([1, 3, 2, 3]), [1.0, 1.0, 0.0])
    """
    tensor = torch.as_tensor(images)
    if tensor.dtype == torch.bool or not (tensor.dtype == torch.uint8 or torch.is_floating_point(tensor)):
        raise TypeError(f"normalize_images expects uint8 (or 0-255 float) RGB images, got {tensor.dtype}")
    if tensor.dim() == 3:
        tensor = tensor.unsqueeze(0)
    if tensor.dim() != 4:
        raise ValueError(f"expected (H, W, 3), (B, H, W, 3) or (B, 3, H, W) images, got {tuple(tensor.shape)}")
    if tensor.shape[-1] == 3 and tensor.shape[1] != 3:
        tensor = tensor.permute(0, 3, 1, 2)
    elif tensor.shape[1] != 3:
        raise ValueError(f"expected 3 colour channels, got shape {tuple(tensor.shape)}")
    offset, reciprocal = (
        torch.from_numpy(c).to(tensor.device).view(1, 3, 1, 1) for c in normalization_constants(mean, std)
    )
    return ((tensor.float() - offset) * reciprocal).contiguous()
