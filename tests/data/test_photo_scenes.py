"""The photo-based scene generator: determinism, ground truth consistent with the views, depth edges on
the photograph's edges, and the configuration's checks."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from evidential_fusion.data.geometry import warp_right_to_left
from evidential_fusion.data.photo_scenes import (
    PhotoSceneConfig,
    PhotoStereoDataset,
    generate_photo_scene,
    photo_scene_item,
)
from evidential_fusion.data.photos import Photo

SMALL = PhotoSceneConfig(height=64, width=96, max_disparity=16.0)
QUIET = dataclasses.replace(SMALL, exposure=0.0, colour=0.0, gamma=0.0, noise=0.0, blur=0.0)


def _blocks_photo(seed: int = 0) -> Photo:
    """Rectangles of one colour each plus fine texture: its only strong edges are the rectangles' borders."""
    rng = np.random.default_rng(seed)
    image = np.zeros((160, 260, 3), np.float32)
    for _ in range(14):
        top, left = rng.integers(0, 140), rng.integers(0, 240)
        image[top:top + rng.integers(20, 80), left:left + rng.integers(20, 120)] = rng.uniform(0, 255, 3)
    image += rng.normal(0, 8.0, image.shape)  # texture inside each block, as photographs have
    return Photo("test", f"blocks{seed}", np.clip(image, 0, 255).astype(np.uint8))


def _textured_photo(seed: int = 0, cells: tuple[int, int] = (40, 64)) -> Photo:
    """Smooth random texture (every pixel matchable) from a grid of ``cells`` random values, 0..255."""
    import cv2

    rng = np.random.default_rng(seed)
    coarse = rng.uniform(0, 255, (*cells, 3)).astype(np.float32)
    return Photo("test", f"texture{seed}", cv2.resize(coarse, (320, 200), interpolation=cv2.INTER_CUBIC).clip(0, 255)
                 .astype(np.uint8))


def test_a_seed_gives_the_same_scene_and_other_seeds_differ():
    photos = [_textured_photo(0), _blocks_photo(1)]
    first = generate_photo_scene(SMALL, seed=5, photos=photos)
    again = generate_photo_scene(SMALL, seed=5, photos=photos)
    other = generate_photo_scene(SMALL, seed=6, photos=photos)
    for name in ("left", "right", "disparity", "occlusion", "disparity_right", "valid_right", "occlusion_right"):
        np.testing.assert_array_equal(getattr(first, name), getattr(again, name))
    assert not np.array_equal(first.disparity, other.disparity)


def test_fields_shapes_and_disparity_range():
    for seed in range(6):
        sample = generate_photo_scene(SMALL, seed=seed, photos=[_textured_photo(seed)])
        assert sample.left.shape == sample.right.shape == (64, 96, 3) and sample.left.dtype == np.uint8
        assert sample.valid.all() and sample.disparity.dtype == np.float32
        assert sample.disparity.min() > 0 and sample.disparity.max() <= SMALL.max_disparity * SMALL.near_fraction[1]
        # the right view's ground truth is missing exactly where it is disoccluded
        np.testing.assert_array_equal(~sample.valid_right, sample.occlusion_right)
        assert (sample.disparity_right[~sample.valid_right] == 0).all()


def test_the_right_view_matches_the_left_through_the_ground_truth():
    # Without camera differences, resampling the right view at x − d reproduces the left view at every
    # pixel both cameras see, up to interpolation and uint8 rounding; a half-pixel error in d does not.
    errors, shifted = [], []
    for seed in range(4):
        sample = generate_photo_scene(QUIET, seed=seed, photos=[_textured_photo(seed, cells=(10, 16))])
        seen = ~sample.occlusion
        seen[:, :2] = False
        left = sample.left.astype(np.float32)
        errors.append(np.abs(warp_right_to_left(sample.right, sample.disparity) - left)[seen])
        shifted.append(np.abs(warp_right_to_left(sample.right, sample.disparity + 0.5) - left)[seen])
        assert seen.mean() > 0.6
    error, control = np.concatenate(errors), np.concatenate(shifted)
    assert np.median(error) < 0.6 and np.percentile(error, 95) < 2.5
    assert np.median(control) > 2 * np.median(error)


def test_left_and_right_disparities_agree_where_both_views_see():
    sample = generate_photo_scene(SMALL, seed=3, photos=[_blocks_photo(3)])
    width = sample.disparity.shape[1]
    rows, cols = np.nonzero(~sample.occlusion)
    target = np.rint(cols - sample.disparity[rows, cols]).astype(int)
    inside = (target >= 0) & (target < width)
    right = sample.disparity_right[rows[inside], target[inside]]
    agree = np.abs(right - sample.disparity[rows[inside], cols[inside]]) < 1.0
    assert agree.mean() > 0.97


def test_depth_edges_lie_on_the_photographs_edges():
    # Depth may only jump at region borders of the photograph's segmentation. Pooled over scenes, nearly
    # every depth edge is within a pixel of an image edge, far above what edges placed at random would hit.
    config = dataclasses.replace(QUIET, object_probability=1.0, oversample=1)
    on_edges = depth_edges = near_edge_pixels = pixels = 0
    for seed in range(6):
        sample = generate_photo_scene(config, seed=seed, photos=[_blocks_photo(seed)])
        image = sample.left.astype(np.float32).sum(axis=2)
        depth_edge = np.abs(np.diff(sample.disparity, axis=1)) > 0.5
        image_edge = np.abs(np.diff(image, axis=1)) > 20
        near_image_edge = image_edge | np.roll(image_edge, 1, axis=1) | np.roll(image_edge, -1, axis=1)
        on_edges += int((depth_edge & near_image_edge).sum())
        depth_edges += int(depth_edge.sum())
        near_edge_pixels += int(near_image_edge.sum())
        pixels += near_image_edge.size
    chance = near_edge_pixels / pixels
    assert depth_edges > 300  # objects stand out: there are depth edges to check
    assert on_edges / depth_edges > 0.85 and on_edges / depth_edges > 4 * chance


def test_disparities_cover_the_range_across_scenes():
    nearest = [generate_photo_scene(SMALL, seed=s, photos=[_textured_photo(s)]).disparity.max() for s in range(12)]
    low, high = SMALL.near_fraction
    assert min(nearest) < SMALL.max_disparity * (low + 0.25 * (high - low))
    assert max(nearest) > SMALL.max_disparity * (high - 0.25 * (high - low))


def test_dataset_items_are_fixed_by_seed_and_index():
    photos = [_textured_photo(0)]
    data = PhotoStereoDataset(3, SMALL, seed=9, photos=photos)
    assert len(data) == 3 and data[-1].meta["index"] == 2
    np.testing.assert_array_equal(data[1].left, photo_scene_item(SMALL, 9, 1, photos=photos).left)
    np.testing.assert_array_equal(data[1].left, data[1].left)
    with pytest.raises(IndexError):
        data[3]


@pytest.mark.parametrize("change", [
    {"height": 8}, {"max_disparity": 0.5}, {"near_fraction": (0.0, 0.5)}, {"far_fraction": (0.6, 0.5)},
    {"regions": (0, 4)}, {"object_probability": 1.5}, {"max_slant": 0.5}, {"oversample": 0}, {"split": "test"},
    {"noise": -1.0},
])
def test_bad_configurations_are_refused(change):
    with pytest.raises(ValueError):
        dataclasses.replace(SMALL, **change)
