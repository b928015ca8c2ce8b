"""Synthetic scenes: geometric exactness, exact occlusion, determinism, datasets and speed."""

import time
from types import SimpleNamespace

import numpy as np
import pytest

from evidential_fusion.data import (
    InfiniteSyntheticStereoDataset,
    RandomCrop,
    SyntheticSceneConfig,
    SyntheticStereoDataset,
    generate_scene,
    occlusion_from_consistency,
    warp_right_to_left,
)
from evidential_fusion.data import synthetic as synthetic_module

# Linear-in-x colour ramps are reproduced exactly by bilinear interpolation, so any warp residual
# above uint8 quantisation would be a geometric error.
LINEAR = SyntheticSceneConfig(height=96, width=160, disparity_range=(1.0, 24.0), texture_kinds=("gradient",), grain=0)


def _right_neighbour_ids(scene):
    """Surface ids of the two right pixels that bilinear sampling at x − d uses, and whether both exist."""
    sample = scene.sample
    height, width = sample.disparity.shape
    floor = np.floor(np.arange(width)[None, :] - sample.disparity).astype(int)
    inside = (floor >= 0) & (floor + 1 <= width - 1)
    rows = np.broadcast_to(np.arange(height)[:, None], (height, width))
    first = scene.right_ids[rows, np.clip(floor, 0, width - 1)]
    second = scene.right_ids[rows, np.clip(floor + 1, 0, width - 1)]
    return first, second, inside


@pytest.mark.parametrize("seed", range(6))
def test_warping_right_by_ground_truth_reproduces_left(seed):
    scene = generate_scene(LINEAR, seed=seed)
    sample = scene.sample
    first, second, inside = _right_neighbour_ids(scene)
    same_surface = (first == scene.left_ids) & (second == scene.left_ids)
    checked = ~sample.occlusion & inside & same_surface
    assert checked.mean() > 0.6
    residual = np.abs(warp_right_to_left(sample.right, sample.disparity) - sample.left.astype(np.float32))
    assert residual[checked].max() <= 1.0 + 1e-3  # two uint8 roundings of 0.5 each
    # the right-view disparity, sampled where the left pixel lands, is the same plane value
    right_at_match = warp_right_to_left(sample.disparity_right, sample.disparity)
    assert np.abs(right_at_match - sample.disparity)[checked].max() < 1e-4


def test_photographic_textures_warp_much_better_with_the_true_disparity():
    scene = generate_scene(SyntheticSceneConfig(height=128, width=256, disparity_range=(1.0, 40.0)), seed=3)
    sample = scene.sample
    first, second, inside = _right_neighbour_ids(scene)
    checked = ~sample.occlusion & inside & (first == scene.left_ids) & (second == scene.left_ids)
    left = sample.left.astype(np.float32)
    true_residual = np.abs(warp_right_to_left(sample.right, sample.disparity) - left)[checked].mean()
    shifted_residual = np.abs(warp_right_to_left(sample.right, sample.disparity + 1.0) - left)[checked].mean()
    assert true_residual < 0.5 * shifted_residual


@pytest.mark.parametrize("seed", range(4))
def test_occlusion_masks_are_consistent_with_both_renderings(seed):
    scene = generate_scene(LINEAR, seed=seed)
    sample = scene.sample
    first, second, inside = _right_neighbour_ids(scene)
    own = scene.left_ids
    seen_by_both_neighbours = (first == own) & (second == own) & inside
    seen_by_neither = (first != own) & (second != own) & inside
    # up to sub-pixel slivers of a nearer surface lying between two right pixel centres
    assert (sample.occlusion & seen_by_both_neighbours).sum() <= 0.002 * inside.sum()
    assert (~sample.occlusion & seen_by_neither).sum() <= 0.002 * inside.sum()
    out_of_view = np.arange(sample.width)[None, :] - sample.disparity < 0
    assert sample.occlusion[out_of_view].all()
    # an independent estimate from the two disparity maps agrees almost everywhere
    estimate = occlusion_from_consistency(sample.disparity, sample.disparity_right)
    assert (estimate == sample.occlusion).mean() > 0.98
    estimate_right = occlusion_from_consistency(sample.disparity_right[:, ::-1], sample.disparity[:, ::-1])[:, ::-1]
    assert (estimate_right == sample.occlusion_right).mean() > 0.98


def test_ground_truth_ranges_types_and_slanted_planes():
    config = SyntheticSceneConfig(height=64, width=128, disparity_range=(2.0, 30.0), slanted_probability=1.0)
    scene = generate_scene(config, seed=11)
    sample = scene.sample
    assert sample.left.dtype == np.uint8 and sample.left.shape == (64, 128, 3)
    assert sample.disparity.dtype == np.float32 and sample.valid.all() and sample.valid_right.all()
    assert sample.disparity.min() >= 2.0 - 1e-4 and sample.disparity.max() <= 30.0 + 1e-4
    object_ids = [k for k in np.unique(scene.left_ids) if k > 0 and (scene.left_ids == k).sum() > 20]
    spreads = [np.ptp(sample.disparity[scene.left_ids == k]) for k in object_ids]
    assert object_ids and max(spreads) > 0.5  # slanted planes vary in disparity
    flat = generate_scene(SyntheticSceneConfig(height=64, width=128, slanted_probability=0.0), seed=11)
    for k in np.unique(flat.left_ids):
        if k > 0:
            assert np.ptp(flat.sample.disparity[flat.left_ids == k]) < 1e-4  # fronto-parallel objects


def test_background_only_scene_is_occluded_only_at_the_border():
    scene = generate_scene(SyntheticSceneConfig(height=32, width=48, num_objects=(0, 0), max_slant=0.0), seed=1)
    sample = scene.sample
    expected = np.arange(48)[None, :] - sample.disparity < 0
    np.testing.assert_array_equal(sample.occlusion, expected)


def test_seeds_reproduce_and_differ():
    config = SyntheticSceneConfig(height=48, width=64)
    a, b, c = (generate_scene(config, seed=s).sample for s in (5, 5, 6))
    for field in ("left", "right", "disparity", "occlusion", "disparity_right", "occlusion_right"):
        np.testing.assert_array_equal(getattr(a, field), getattr(b, field))
    assert not np.array_equal(a.left, c.left)


def test_procedural_only_textures_work_without_photographs():
    config = SyntheticSceneConfig(height=40, width=64, texture_kinds=("value_noise", "stripes", "checker"))
    sample = generate_scene(config, seed=2).sample
    assert sample.left.std() > 5


def test_fixed_length_and_infinite_datasets_agree(monkeypatch):
    config = SyntheticSceneConfig(height=32, width=48, num_objects=(1, 3))
    fixed = SyntheticStereoDataset(4, config, seed=9)
    assert len(fixed) == 4
    np.testing.assert_array_equal(fixed[2].left, fixed[2].left)
    assert fixed[2].meta["index"] == 2
    stream = iter(InfiniteSyntheticStereoDataset(config, seed=9))
    for index in range(3):
        np.testing.assert_array_equal(next(stream).disparity, fixed[index].disparity)
    # worker 1 of 2 yields items 1, 3, … (no overlap with worker 0)
    monkeypatch.setattr(synthetic_module, "get_worker_info", lambda: SimpleNamespace(id=1, num_workers=2))
    worker_stream = iter(InfiniteSyntheticStereoDataset(config, seed=9))
    np.testing.assert_array_equal(next(worker_stream).left, fixed[1].left)
    np.testing.assert_array_equal(next(worker_stream).left, fixed[3].left)
    with pytest.raises(IndexError):
        fixed[4]


def test_dataset_augmentation_is_seeded_per_item():
    config = SyntheticSceneConfig(height=40, width=64)
    dataset = SyntheticStereoDataset(3, config, seed=1, transform=RandomCrop(24, 32))
    a, b = dataset[0], dataset[0]
    assert a.left.shape == (24, 32, 3) and a.meta["crop"] == b.meta["crop"]
    np.testing.assert_array_equal(a.left, b.left)


@pytest.mark.parametrize("bad", [dict(max_slant=0.6), dict(disparity_range=(5.0, 1.0)), dict(num_objects=(3, 1)),
                                 dict(texture_kinds=("marble",)), dict(height=1)])
def test_invalid_configs_are_rejected(bad):
    with pytest.raises(ValueError):
        SyntheticSceneConfig(**bad)


def test_generation_at_256x512_is_well_under_100_ms_of_cpu():
    config = SyntheticSceneConfig()
    generate_scene(config, seed=0)  # warm the photograph bank
    durations = []
    for seed in range(5):
        start = time.process_time()
        generate_scene(config, seed=seed)
        durations.append(time.process_time() - start)
    assert float(np.median(durations)) < 0.1


def test_dataloader_batches_synthetic_samples():
    from torch.utils.data import DataLoader

    from evidential_fusion.data import collate_stereo

    config = SyntheticSceneConfig(height=32, width=48, num_objects=(1, 2))
    loader = DataLoader(SyntheticStereoDataset(4, config, seed=0), batch_size=2, collate_fn=collate_stereo)
    batch = next(iter(loader))
    assert batch["left"].shape == (2, 3, 32, 48) and batch["disparity"].shape == (2, 32, 48)
    assert batch["occlusion"].dtype == batch["occlusion_right"].dtype == batch["valid"].dtype
    assert [m["index"] for m in batch["meta"]] == [0, 1]
