"""The bit-exact mean/std normalisation (with ImageNet's, the default contract's) against the official
fixture inputs and its accepted layouts."""

from pathlib import Path

import numpy as np
import pytest
import torch

from evidential_fusion.contract import IMAGENET_MEAN, IMAGENET_STD
from evidential_fusion.data import StereoSample
from evidential_fusion.data import normalize_images as normalize_with

FIXTURE = Path(__file__).resolve().parents[1] / "fixtures" / "case_B.pt"


def normalize_images(images):
    return normalize_with(images, IMAGENET_MEAN, IMAGENET_STD)


def test_equals_the_official_model_input_bit_for_bit():
    fixture = torch.load(FIXTURE, weights_only=True)
    for side in ("left", "right"):
        assert torch.equal(normalize_images(fixture["raw"][f"{side}_u8"]), fixture["inputs"][side])


def test_every_uint8_value_matches_the_cv2_style_formula():
    values = np.arange(256, dtype=np.uint8)
    image = np.stack([values] * 3, axis=-1)[None]  # (1, 256, 3)
    out = normalize_images(image)[0]  # (3, 1, 256)
    mean = np.float32([0.485, 0.456, 0.406]) * np.float32(255)
    reciprocal = np.float32(1) / (np.float32([0.229, 0.224, 0.225]) * np.float32(255))
    expected = (values.astype(np.float32)[None, :] - mean[:, None]) * reciprocal[:, None]
    assert np.array_equal(out[:, 0].numpy(), expected.astype(np.float32))


def test_layouts_and_errors():
    hwc = np.random.default_rng(0).integers(0, 256, (5, 7, 3), dtype=np.uint8)
    single = normalize_images(hwc)
    assert single.shape == (1, 3, 5, 7)
    assert torch.equal(normalize_images(torch.from_numpy(hwc).permute(2, 0, 1)[None]), single)
    sample = StereoSample(left=hwc, right=hwc, disparity=np.zeros((5, 7), np.float32), valid=np.ones((5, 7), bool))
    assert torch.equal(sample.to_tensors()["left"], single[0])
    with pytest.raises(TypeError, match="uint8"):
        normalize_images(torch.zeros(1, 3, 4, 4, dtype=torch.int32))
    with pytest.raises(ValueError, match="3 colour channels"):
        normalize_images(torch.zeros(1, 4, 5, 5, dtype=torch.uint8))
