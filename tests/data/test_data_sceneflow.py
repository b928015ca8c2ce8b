"""Scene Flow readers on miniature trees of both layouts, built from exact synthetic scenes."""

import numpy as np
import pytest

from evidential_fusion.data import DataFormatError, SceneFlowDataset
from evidential_fusion.data.sceneflow import detect_sceneflow_layout, discover_sceneflow


def test_full_layout_reads_both_views(sceneflow_full_tree):
    root, truth = sceneflow_full_tree
    assert detect_sceneflow_layout(root) == "full"
    dataset = SceneFlowDataset(root, pass_name="clean", split="train")
    assert len(dataset) == 2
    for index, frame in enumerate((6, 7)):
        sample, source = dataset[index], truth[("TRAIN", frame)]
        assert sample.meta["name"] == f"TRAIN/A/0000/left/{frame:04d}"
        np.testing.assert_array_equal(sample.left, source.left)
        np.testing.assert_array_equal(sample.right, source.right)
        np.testing.assert_array_equal(sample.disparity, source.disparity)  # big-endian PFM
        np.testing.assert_array_equal(sample.disparity_right, source.disparity_right)
        assert sample.valid.all() and sample.valid_right.all()
        # no occlusion maps in this layout: the L/R consistency estimate agrees with the exact masks
        assert (sample.occlusion == source.occlusion).mean() > 0.97
        assert (sample.occlusion_right == source.occlusion_right).mean() > 0.97
    assert len(SceneFlowDataset(root, pass_name="clean", split="test")) == 1
    assert len(discover_sceneflow(root, pass_name="clean", split=None)) == 3


def test_full_layout_without_derived_occlusion(sceneflow_full_tree):
    root, _ = sceneflow_full_tree
    sample = SceneFlowDataset(root, pass_name="clean", derive_occlusion=False)[0]
    assert sample.occlusion is None and sample.occlusion_right is None


def test_subset_layout_uses_its_occlusion_maps(sceneflow_subset_tree):
    root, truth = sceneflow_subset_tree
    assert detect_sceneflow_layout(root) == "subset"
    dataset = SceneFlowDataset(root, pass_name="clean", split="train")
    assert [dataset[i].meta["name"] for i in range(len(dataset))] == ["train/0000000", "train/0000001"]
    for index, stem in enumerate(("0000000", "0000001")):
        sample, source = dataset[index], truth[("train", stem)]
        np.testing.assert_array_equal(sample.occlusion, source.occlusion)
        np.testing.assert_array_equal(sample.occlusion_right, source.occlusion_right)
        np.testing.assert_array_equal(sample.disparity, source.disparity)
    val = SceneFlowDataset(root, pass_name="clean", split="test")
    assert len(val) == 1 and val[0].meta["name"] == "val/0000000"


def test_missing_files_and_wrong_roots(sceneflow_full_tree, tmp_path):
    root, _ = sceneflow_full_tree
    with pytest.raises(FileNotFoundError, match="frames_finalpass"):
        SceneFlowDataset(root, pass_name="final")
    (root / "disparity" / "TRAIN" / "A" / "0000" / "right" / "0007.pfm").unlink()
    with pytest.raises(FileNotFoundError, match=r"1 required file\(s\) missing:\n  .*right/0007\.pfm"):
        SceneFlowDataset(root, pass_name="clean")
    with pytest.raises(FileNotFoundError, match="not a Scene Flow root"):
        SceneFlowDataset(tmp_path / "FlyingThings3D" / "disparity")
    with pytest.raises(ValueError, match="pass_name"):
        SceneFlowDataset(root, pass_name="dirty")


def test_damaged_disparity_is_a_format_error(sceneflow_full_tree):
    root, _ = sceneflow_full_tree
    path = root / "disparity" / "TRAIN" / "A" / "0000" / "left" / "0006.pfm"
    path.write_bytes(path.read_bytes()[:40])
    with pytest.raises(DataFormatError, match="truncated"):
        SceneFlowDataset(root, pass_name="clean")[0]
