"""The bundled Middlebury Motorcycle pair, and OpenCV SGBM scored on it as a known-good reference.

Reference numbers measured with OpenCV 4.x / scikit-image 0.26 (SGBM: 64 disparities, block 5,
P1 = 8·3·25, P2 = 32·3·25, uniqueness 10, speckle window 100 / range 2, disp12MaxDiff 1):
on the pixels SGBM fills, EPE ≈ 1.11 px and bad-3 ≈ 5.5 %; with its holes (≈ 12.7 % of the valid
pixels, mostly the left border) counted as disparity 0, EPE ≈ 4.08 px, bad-3 = D1 ≈ 17.6 %.
"""

import sys

import cv2
import numpy as np
import pytest

from evidential_fusion.data import MissingOptionalDependencyError, available_samples, load_sample
from evidential_fusion.metrics import DisparityMetrics


@pytest.fixture(scope="module")
def motorcycle():
    return load_sample("motorcycle")


def test_motorcycle_loads_with_an_exact_valid_mask(motorcycle):
    import skimage.data

    _, _, raw = skimage.data.stereo_motorcycle()
    assert motorcycle.left.shape == (500, 741, 3) and motorcycle.left.dtype == np.uint8
    assert motorcycle.disparity.shape == (500, 741) and motorcycle.disparity.dtype == np.float32
    np.testing.assert_array_equal(motorcycle.valid, np.isfinite(raw))
    assert np.isposinf(raw[~np.isfinite(raw)]).all()  # scikit-image marks unknown pixels with +inf
    assert (~motorcycle.valid).sum() == 27226
    assert (motorcycle.disparity[~motorcycle.valid] == 0).all()
    np.testing.assert_array_equal(motorcycle.disparity[motorcycle.valid], raw[np.isfinite(raw)])
    assert motorcycle.disparity[motorcycle.valid].min() > 7.0 and motorcycle.disparity.max() < 61.0
    assert motorcycle.meta["calib"].baseline == 193.001 and motorcycle.meta["name"] == "Motorcycle"
    assert "motorcycle" in available_samples()


def test_unknown_sample_name_lists_the_known_ones():
    with pytest.raises(KeyError, match="motorcycle"):
        load_sample("teddy")


def test_missing_scikit_image_names_the_extra(monkeypatch):
    monkeypatch.setitem(sys.modules, "skimage.data", None)
    with pytest.raises(MissingOptionalDependencyError, match=r"pip install evidential-fusion\[sample\]"):
        load_sample("motorcycle")


def _sgbm(sample):
    block = 5
    matcher = cv2.StereoSGBM_create(minDisparity=0, numDisparities=64, blockSize=block, P1=8 * 3 * block**2,
                                    P2=32 * 3 * block**2, disp12MaxDiff=1, uniquenessRatio=10,
                                    speckleWindowSize=100, speckleRange=2, mode=cv2.STEREO_SGBM_MODE_SGBM)
    left = cv2.cvtColor(sample.left, cv2.COLOR_RGB2BGR)
    right = cv2.cvtColor(sample.right, cv2.COLOR_RGB2BGR)
    return matcher.compute(left, right).astype(np.float32) / 16.0


def test_sgbm_on_motorcycle_through_the_metrics(motorcycle):
    disparity = _sgbm(motorcycle)
    holes = disparity < 0
    assert 0.10 < holes[motorcycle.valid].mean() < 0.16

    dense = DisparityMetrics(bad_thresholds=(1, 2, 3))
    dense.update(disparity, motorcycle.disparity, motorcycle.valid & ~holes)
    scores = dense.compute()
    assert 0.9 < scores["epe"] < 1.4
    assert 0.04 < scores["bad_3"] < 0.075
    assert scores["bad_1"] > scores["bad_2"] > scores["bad_3"] >= scores["d1"]
    assert scores["num_images"] == 1 and scores["epe"] == scores["epe_per_image"]

    filled = DisparityMetrics()
    filled.update(np.where(holes, 0.0, disparity), motorcycle.disparity, motorcycle.valid)
    scores = filled.compute()
    assert 3.5 < scores["epe"] < 4.8
    assert 0.15 < scores["bad_3"] < 0.21
    # every ground-truth disparity is below 60 px, where 5 % is at most 3 px: D1 reduces to bad-3
    assert scores["d1"] == pytest.approx(scores["bad_3"])

    # the convention check: ground truth is left-view (x_right = x − d); a 2 px offset is clearly worse
    shifted = DisparityMetrics()
    shifted.update(disparity, motorcycle.disparity + 2.0, motorcycle.valid & ~holes)
    assert shifted.compute()["epe"] > 1.5
