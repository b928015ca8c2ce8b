"""Augmentations: geometry stays consistent with the ground truth; photometric changes are as stated."""

import numpy as np
import pytest

from evidential_fusion.data import (
    BrightnessContrast,
    ColourShift,
    Compose,
    GaussianNoise,
    HorizontalFlipSwap,
    OneOf,
    RandomCrop,
    RightShiftRotate,
    StereoSample,
    SyntheticSceneConfig,
    flip_shift_colour_augmentation,
    generate_scene,
    kitti_training_augmentation,
    warp_right_to_left,
)

LINEAR = SyntheticSceneConfig(height=80, width=128, disparity_range=(1.0, 20.0), texture_kinds=("gradient",), grain=0)


def _scene(seed=0):
    return generate_scene(LINEAR, seed=seed)


def _warp_residual(sample, checked):
    residual = np.abs(warp_right_to_left(sample.right, sample.disparity) - sample.left.astype(np.float32))
    return residual[checked].max()


def _checked(sample, left_ids, right_ids):
    """Non-occluded left pixels whose two bilinear right neighbours show the same surface."""
    height, width = sample.disparity.shape
    floor = np.floor(np.arange(width)[None, :] - sample.disparity).astype(int)
    inside = (floor >= 0) & (floor + 1 <= width - 1)
    rows = np.broadcast_to(np.arange(height)[:, None], (height, width))
    same = (right_ids[rows, np.clip(floor, 0, width - 1)] == left_ids)
    same &= right_ids[rows, np.clip(floor + 1, 0, width - 1)] == left_ids
    return ~sample.occlusion & inside & same


def _kitti_sized_sample(rng):
    height, width = 375, 1242
    disparity = rng.uniform(0, 80, (height, width)).astype(np.float32)
    return StereoSample(left=rng.integers(0, 255, (height, width, 3), dtype=np.uint8),
                        right=rng.integers(0, 255, (height, width, 3), dtype=np.uint8),
                        disparity=disparity, valid=rng.random((height, width)) > 0.5,
                        occlusion=np.zeros((height, width), dtype=bool))


def test_random_crop_is_anywhere_and_exact_on_kitti_sizes():
    sample = _kitti_sized_sample(np.random.default_rng(0))
    crop = RandomCrop(256, 512)
    offsets = []
    for seed in range(12):
        out = crop(sample, seed)
        y0, x0, h, w = out.meta["crop"]
        offsets.append((y0, x0))
        np.testing.assert_array_equal(out.left, sample.left[y0:y0 + h, x0:x0 + w])
        np.testing.assert_array_equal(out.right, sample.right[y0:y0 + h, x0:x0 + w])
        np.testing.assert_array_equal(out.disparity, sample.disparity[y0:y0 + h, x0:x0 + w])
        np.testing.assert_array_equal(out.valid, sample.valid[y0:y0 + h, x0:x0 + w])
        # pixels whose match left the crop become occluded; nothing else changes
        left_out = (np.arange(w)[None, :] - out.disparity < 0) & out.valid
        np.testing.assert_array_equal(out.occlusion, left_out)
    xs = {x for _, x in offsets}
    ys = {y for y, _ in offsets}
    assert len(xs) > 6 and len(ys) > 6 and max(xs) > 0 and min(xs) < 1242 - 512
    assert all(0 <= y <= 375 - 256 and 0 <= x <= 1242 - 512 for y, x in offsets)


def test_crop_keeps_the_geometry_of_an_exact_scene():
    scene = _scene(1)
    out = RandomCrop(48, 96)(scene.sample, 3)
    y0, x0, h, w = out.meta["crop"]
    checked = _checked(out, scene.left_ids[y0:y0 + h, x0:x0 + w], scene.right_ids[y0:y0 + h, x0:x0 + w])
    assert checked.mean() > 0.4
    assert _warp_residual(out, checked) <= 1.0 + 1e-3


def test_crop_pads_small_images_with_invalid_pixels():
    sample = _scene(2).sample
    out = RandomCrop(100, 150)(sample, 0)
    assert out.left.shape == (100, 150, 3) and out.meta["crop"] == (0, 0, 100, 150)
    assert out.valid[:80, :128].all() and not out.valid[80:].any() and not out.valid[:, 128:].any()
    with pytest.raises(ValueError, match="pad_if_smaller=False"):
        RandomCrop(100, 150, pad_if_smaller=False)(sample, 0)


def test_flip_with_swap_is_an_exact_scene_again_and_an_involution():
    scene = _scene(4)
    sample = scene.sample
    flip = HorizontalFlipSwap(p=1.0)
    flipped = flip(sample, 0)
    np.testing.assert_array_equal(flipped.left, sample.right[:, ::-1])
    np.testing.assert_array_equal(flipped.disparity, sample.disparity_right[:, ::-1])
    assert (flipped.disparity >= 0).all() and flipped.meta["flipped"]
    checked = _checked(flipped, scene.right_ids[:, ::-1], scene.left_ids[:, ::-1])
    assert checked.mean() > 0.5
    assert _warp_residual(flipped, checked) <= 1.0 + 1e-3
    back = flip(flipped, 0)
    for field in ("left", "right", "disparity", "valid", "occlusion", "disparity_right", "occlusion_right"):
        np.testing.assert_array_equal(getattr(back, field), getattr(sample, field))
    assert HorizontalFlipSwap(p=0.0)(sample, 0) is sample


def test_flip_needs_right_ground_truth():
    sample = _scene(0).sample.replace(disparity_right=None, valid_right=None, occlusion_right=None)
    with pytest.raises(ValueError, match="right-view ground truth"):
        HorizontalFlipSwap(p=1.0)(sample, 0)
    assert HorizontalFlipSwap(p=1.0, missing_right="skip")(sample, 0) is sample


def test_right_shift_moves_only_the_right_view():
    rng = np.random.default_rng(0)
    ramp = np.repeat(np.linspace(0, 200, 40, dtype=np.float32)[:, None], 30, axis=1)
    image = np.repeat(ramp[:, :, None], 3, axis=2)
    disparity = np.full((40, 30), 3.0, dtype=np.float32)
    sample = StereoSample(left=image.copy(), right=image.copy(), disparity=disparity,
                          valid=np.ones((40, 30), bool), disparity_right=disparity.copy(),
                          valid_right=np.ones((40, 30), bool))
    out = RightShiftRotate(max_shift=1.5, max_rotation=0.0)(sample, rng)
    shift, angle = out.meta["right_shift_rotate"]
    assert angle == 0.0 and abs(shift) <= 1.5
    np.testing.assert_array_equal(out.left, sample.left)
    np.testing.assert_array_equal(out.disparity, sample.disparity)
    # a vertical ramp shifted by s: row y now holds the value of row y − s (away from the borders)
    step = 200 / 39
    expected = ramp[5:-5] - shift * step
    np.testing.assert_allclose(out.right[5:-5, :, 0], expected, atol=0.05)


def test_photometric_transforms_keep_dtype_and_follow_their_formula():
    sample = _scene(5).sample
    noisy = GaussianNoise(sigma_range=(4.0, 4.0))(sample, 1)
    assert noisy.left.dtype == np.uint8
    difference = noisy.left.astype(float) - sample.left.astype(float)
    unclipped = (sample.left > 20) & (sample.left < 235)
    assert abs(difference[unclipped].std() - 4.0) < 0.3
    assert not np.array_equal(noisy.left - sample.left, noisy.right - sample.right)  # p_asym = 1 by default

    grey = np.full((80, 128, 3), 100.0, np.float32)
    floats = sample.replace(left=grey, right=grey.copy())
    shifted = ColourShift(shift=20.0, p_asym=0.0)(floats, 2)
    per_channel = shifted.left[0, 0] - 100.0
    assert np.all(np.abs(per_channel) <= 20.0) and np.ptp(per_channel) > 0
    np.testing.assert_allclose(shifted.right - floats.right, shifted.left - floats.left)

    ramp = np.tile(np.linspace(50, 200, 128, dtype=np.float32)[None, :, None], (80, 1, 3))
    ramped = floats.replace(left=ramp, right=ramp.copy())
    adjusted = BrightnessContrast(brightness=0.1, contrast=0.1, p_asym=0.0)(ramped, 3).left[0, :, 0]
    gain, offset = np.polyfit(ramp[0, :, 0], adjusted, 1)
    np.testing.assert_allclose(adjusted, gain * ramp[0, :, 0] + offset, atol=1e-3)
    assert 0.9 <= gain <= 1.1 and abs(offset) <= 25.5 + 1e-3


def test_asymmetry_probability_controls_the_right_view():
    sample = _scene(6).sample
    same = ColourShift(p_asym=0.0)(sample, 0)
    np.testing.assert_array_equal(same.left.astype(int) - sample.left, same.right.astype(int) - sample.right)
    different = ColourShift(p_asym=1.0)(sample, 0)
    assert not np.array_equal(different.left.astype(int) - sample.left, different.right.astype(int) - sample.right)


def test_pipelines_are_reproducible_from_a_seed():
    sample = _scene(7).sample
    pipeline = flip_shift_colour_augmentation(crop=(64, 96))
    a, b = pipeline(sample, 123), pipeline(sample, 123)
    for field in ("left", "right", "disparity", "occlusion"):
        np.testing.assert_array_equal(getattr(a, field), getattr(b, field))
    assert a.left.shape == (64, 96, 3)
    c = pipeline(sample, 124)
    assert not np.array_equal(a.left, c.left)
    kitti = kitti_training_augmentation((32, 48))(sample.replace(disparity_right=None, valid_right=None), 0)
    assert kitti.left.shape == (32, 48, 3)
    chosen = OneOf([ColourShift(shift=0.0), GaussianNoise()], weights=[1.0, 0.0])(sample, 0)
    np.testing.assert_array_equal(chosen.left, sample.left)  # only the zero shift can be picked
    assert Compose([])(sample, 0) is sample


def test_inputs_are_not_modified():
    sample = _scene(8).sample
    before = sample.left.copy(), sample.disparity.copy(), sample.occlusion.copy()
    flip_shift_colour_augmentation(crop=(40, 64))(sample, 0)
    for original, now in zip(before, (sample.left, sample.disparity, sample.occlusion)):
        np.testing.assert_array_equal(original, now)
