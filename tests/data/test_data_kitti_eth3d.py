"""KITTI 2012/2015 and ETH3D folder layouts on miniature trees in the real formats."""

import numpy as np
import pytest
from stereo_trees import CALIB_TEXT, small_scene, write_png_grey, write_png_rgb

from evidential_fusion.data import Eth3dDataset, KittiDataset, RandomCrop, write_pfm


@pytest.mark.parametrize("year", [2012, 2015])
def test_training_frames_disparity_and_noc_occlusion(kitti_tree, year):
    roots, truth = kitti_tree
    dataset = KittiDataset(roots[year], year=year, split="train")
    assert len(dataset) == 2  # the *_11 frames are not reference frames
    for index in range(2):
        sample = dataset[index]
        source, valid_occ, valid_noc = truth[(year, index)]
        assert sample.meta["name"] == f"{index:06d}_10" and sample.meta["dataset"] == f"kitti{year}"
        np.testing.assert_array_equal(sample.left, source.left)
        np.testing.assert_array_equal(sample.valid, valid_occ)
        assert np.abs(sample.disparity[valid_occ] - source.disparity[valid_occ]).max() <= 0.5 / 256 + 1e-6
        np.testing.assert_array_equal(sample.occlusion, valid_occ & ~valid_noc)
        np.testing.assert_array_equal(sample.valid & ~sample.occlusion, valid_noc)
        assert sample.disparity_right is None


def test_test_split_has_images_only(kitti_tree):
    roots, _ = kitti_tree
    sample = KittiDataset(roots[2015], year=2015, split="test")[0]
    assert sample.disparity is None and sample.valid is None and sample.occlusion is None


def test_missing_ground_truth_and_wrong_year_folder(kitti_tree):
    roots, _ = kitti_tree
    with pytest.raises(FileNotFoundError, match="colored_0"):
        KittiDataset(roots[2015], year=2012)
    (roots[2015] / "training" / "disp_occ_0" / "000001_10.png").unlink()
    with pytest.raises(FileNotFoundError, match=r"disp_occ_0/000001_10\.png"):
        KittiDataset(roots[2015], year=2015)


def test_seeded_augmentation_is_reproducible_and_crops_kitti_sizes(kitti_tree):
    roots, _ = kitti_tree
    crop = RandomCrop(32, 40)
    dataset = KittiDataset(roots[2012], year=2012, transform=crop, seed=5)
    first, again = dataset[1], dataset[1]
    assert first.left.shape == (32, 40, 3)
    np.testing.assert_array_equal(first.left, again.left)
    offsets = set()
    for epoch in range(6):
        dataset.set_epoch(epoch)
        offsets.add(dataset[1].meta["crop"])
    assert len(offsets) > 1


def test_eth3d_two_view_layout(tmp_path):
    sample = small_scene(seed=3).sample
    images = tmp_path / "two_view_training" / "delivery_area_1l"
    truth = tmp_path / "two_view_training_gt" / "delivery_area_1l"
    grey_left = sample.left.mean(axis=2).astype(np.uint8)
    write_png_grey(images / "im0.png", grey_left)
    write_png_rgb(images / "im1.png", sample.right)
    (images / "calib.txt").write_text(CALIB_TEXT.format(width=sample.width, height=sample.height))
    truth.mkdir(parents=True)
    disparity = np.where(sample.occlusion, np.inf, sample.disparity).astype(np.float32)
    write_pfm(truth / "disp0GT.pfm", disparity)
    write_png_grey(truth / "mask0nocc.png", np.where(sample.occlusion, 128, 255).astype(np.uint8))
    loaded = Eth3dDataset(tmp_path, split="train")[0]
    np.testing.assert_array_equal(loaded.left, np.repeat(grey_left[:, :, None], 3, axis=2))
    np.testing.assert_array_equal(loaded.valid, ~sample.occlusion)
    np.testing.assert_array_equal(loaded.occlusion, sample.occlusion)
    assert loaded.meta["calib"].ndisp == 290
    (truth / "disp0GT.pfm").unlink()
    with pytest.raises(FileNotFoundError, match="disp0GT"):
        Eth3dDataset(tmp_path)
