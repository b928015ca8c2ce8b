"""The common sample type and its torch view."""

import numpy as np
import pytest
import torch

from evidential_fusion.contract import IMAGENET_MEAN, IMAGENET_STD
from evidential_fusion.data import StereoSample, collate_stereo


def _sample(height=4, width=6, value=10):
    image = np.full((height, width, 3), value, dtype=np.uint8)
    disparity = np.arange(height * width, dtype=np.float32).reshape(height, width)
    return StereoSample(left=image, right=image.copy(), disparity=disparity, valid=disparity > 3,
                        occlusion=disparity > 20, meta={"name": f"s{value}"})


def test_validation_names_the_bad_field():
    image = np.zeros((4, 6, 3), dtype=np.uint8)
    with pytest.raises(ValueError, match="disparity must be float32"):
        StereoSample(left=image, right=image, disparity=np.zeros((4, 6)), valid=np.ones((4, 6), bool))
    with pytest.raises(ValueError, match="valid must be an array of shape"):
        StereoSample(left=image, right=image, disparity=np.zeros((4, 6), np.float32), valid=np.ones((4, 5), bool))
    with pytest.raises(ValueError, match="given together"):
        StereoSample(left=image, right=image, disparity=np.zeros((4, 6), np.float32))
    with pytest.raises(ValueError, match="differ in shape"):
        StereoSample(left=image, right=np.zeros((4, 7, 3), np.uint8))


def test_to_tensors_normalises_and_keeps_the_field_names():
    view = _sample(value=255).to_tensors()
    assert view["left"].shape == (3, 4, 6) and view["left"].dtype == torch.float32
    expected = (1.0 - torch.tensor(IMAGENET_MEAN)) / torch.tensor(IMAGENET_STD)
    torch.testing.assert_close(view["left"][:, 0, 0], expected)
    assert set(view) == {"left", "right", "disparity", "valid", "occlusion", "meta"}
    raw = _sample(value=51).to_tensors(normalize=False)
    torch.testing.assert_close(raw["right"], torch.full((3, 4, 6), 0.2))


def test_collate_stacks_and_keeps_meta():
    batch = collate_stereo([_sample(value=1), _sample(value=2)])
    assert batch["left"].shape == (2, 3, 4, 6) and batch["disparity"].shape == (2, 4, 6)
    assert batch["valid"].dtype == torch.bool and [m["name"] for m in batch["meta"]] == ["s1", "s2"]
    partial = _sample(value=3).replace(occlusion=None)
    assert "occlusion" not in collate_stereo([_sample(value=1), partial])
    with pytest.raises(ValueError, match="different sizes"):
        collate_stereo([_sample(), _sample(height=5)])
