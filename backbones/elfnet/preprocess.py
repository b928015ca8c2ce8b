"""The official ELFNet evaluation preprocessing, bit for bit: ImageNet normalisation of uint8 RGB.

x = (v − m_c)·r_c in float32, with m_c = fl32(fl32(mean_c)·255) and r_c = fl32(1/fl32(fl32(std_c)·255)),
mean = (0.485, 0.456, 0.406), std = (0.229, 0.224, 0.225). This equals the official albumentations/cv2
pipeline for every uint8 value; the textbook ``(v/255 − mean)/std`` differs in the last bits.
"""

from __future__ import annotations

import numpy as np
import torch
from torch import Tensor

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)
_OFFSET = np.float32(np.float32(IMAGENET_MEAN) * np.float32(255.0))
_RECIPROCAL = np.float32(1.0) / (np.float32(IMAGENET_STD) * np.float32(255.0))


def normalize_images(images: Tensor | np.ndarray) -> Tensor:
    """uint8 RGB images → normalised float32 network input.

    Accepts (H, W, 3), (B, H, W, 3) (numpy or torch, channels last) or (B, 3, H, W) torch uint8;
    returns (B, 3, H, W) float32 on the input's device.
    """
    tensor = torch.as_tensor(images)
    if tensor.dtype != torch.uint8:
        raise TypeError(
            f"normalize_images expects uint8 RGB images, got {tensor.dtype}; convert 0..255 images with "
            ".to(torch.uint8) or normalise float images yourself"
        )
    if tensor.dim() == 3:
        tensor = tensor.unsqueeze(0)
    if tensor.dim() != 4:
        raise ValueError(f"expected (H, W, 3), (B, H, W, 3) or (B, 3, H, W) images, got {tuple(tensor.shape)}")
    if tensor.shape[-1] == 3 and tensor.shape[1] != 3:
        tensor = tensor.permute(0, 3, 1, 2)
    elif tensor.shape[1] != 3:
        raise ValueError(f"expected 3 colour channels, got shape {tuple(tensor.shape)}")
    offset = torch.from_numpy(_OFFSET).to(tensor.device).view(1, 3, 1, 1)
    reciprocal = torch.from_numpy(_RECIPROCAL).to(tensor.device).view(1, 3, 1, 1)
    return ((tensor.float() - offset) * reciprocal).contiguous()
