"""Benchmark inputs: a real Middlebury Motorcycle crop of any size, with ground truth for a training step.

The bundled Motorcycle pair is 500×741; sizes up to that are centre crops, larger ones are the pair
resized (bilinear, disparity scaled with the width) until it covers the size and then centre-cropped.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
import torch
from torch import Tensor

from evidential_fusion.data import load_sample
from evidential_fusion.data.geometry import left_out_of_view
from evidential_fusion_backbones.elfnet import normalize_images


@dataclass
class BenchInputs:
    """Normalised images (B, 3, H, W), disparity (B, H, W) (0 = no ground truth), occlusion masks (B, H, W)."""

    left: Tensor
    right: Tensor
    disp: Tensor
    occ_mask: Tensor
    occ_mask_right: Tensor

    def targets(self) -> dict[str, Tensor]:
        return {"disp": self.disp, "occ_mask": self.occ_mask, "occ_mask_right": self.occ_mask_right}


def parse_size(text: str) -> tuple[int, int]:
    """``"256x512"`` → (256, 512)."""
    height, width = text.lower().split("x")
    return int(height), int(width)


def _centre_crop(array: np.ndarray, height: int, width: int) -> np.ndarray:
    top = (array.shape[0] - height) // 2
    left = (array.shape[1] - width) // 2
    return array[top : top + height, left : left + width]


def motorcycle_crop(height: int, width: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """uint8 left/right (H, W, 3) and float32 disparity (H, W) (NaN/invalid → 0) of the Motorcycle pair."""
    sample = load_sample("motorcycle")
    left, right = sample.left, sample.right
    disparity = np.where(sample.valid, np.nan_to_num(sample.disparity), 0.0).astype(np.float32)
    scale = max(height / left.shape[0], width / left.shape[1], 1.0)
    if scale > 1.0:
        size = (int(np.ceil(left.shape[1] * scale)), int(np.ceil(left.shape[0] * scale)))
        left = cv2.resize(left, size, interpolation=cv2.INTER_LINEAR)
        right = cv2.resize(right, size, interpolation=cv2.INTER_LINEAR)
        disparity = cv2.resize(disparity, size, interpolation=cv2.INTER_NEAREST) * (size[0] / sample.left.shape[1])
    return (
        np.ascontiguousarray(_centre_crop(left, height, width)),
        np.ascontiguousarray(_centre_crop(right, height, width)),
        np.ascontiguousarray(_centre_crop(disparity, height, width)),
    )


def make_inputs(height: int, width: int, batch: int = 1) -> BenchInputs:
    """A batch of ``batch`` copies of the Motorcycle crop of size (height, width)."""
    left_u8, right_u8, disparity = motorcycle_crop(height, width)
    occlusion = left_out_of_view(disparity) & (disparity > 0)
    left = normalize_images(torch.from_numpy(left_u8)[None]).repeat(batch, 1, 1, 1)
    right = normalize_images(torch.from_numpy(right_u8)[None]).repeat(batch, 1, 1, 1)
    disp = torch.from_numpy(disparity)[None].repeat(batch, 1, 1)
    occ = torch.from_numpy(occlusion)[None].repeat(batch, 1, 1)
    return BenchInputs(left, right, disp, occ, torch.zeros_like(occ))
