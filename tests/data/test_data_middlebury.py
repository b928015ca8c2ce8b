"""Middlebury 2014 / MiddEval3 readers on a miniature tree in the real formats."""

import numpy as np
import pytest
from stereo_trees import CALIB_TEXT, write_png_grey

from evidential_fusion.data import (
    DataFormatError,
    Middlebury2014Dataset,
    load_middlebury_scene,
    parse_middlebury_calib,
    read_nocc_mask,
    write_pfm,
)
from evidential_fusion.data.middlebury import discover_middlebury_scenes


def test_calib_fields_are_parsed_exactly():
    calib = parse_middlebury_calib(CALIB_TEXT.format(width=2880, height=1988) + "\nextra_key=abc\n")
    np.testing.assert_array_equal(calib.cam0, [[1758.23, 0, 953.34], [0, 1758.23, 552.29], [0, 0, 1]])
    assert (calib.width, calib.height, calib.ndisp, calib.isint, calib.vmin, calib.vmax) == (2880, 1988, 290, 0, 8, 264)
    assert (calib.doffs, calib.baseline, calib.dyavg, calib.dymax) == (0.0, 97.99, 0.04, 0.11)
    assert isinstance(calib.ndisp, int) and calib.extra == {"extra_key": "abc"}
    # Z = baseline * f / (d + doffs)
    np.testing.assert_allclose(calib.depth_from_disparity(np.array([100.0])), [97.99 * 1758.23 / 100.0])


@pytest.mark.parametrize("text, message", [
    ("cam0=[1 0 0; 0 1 0]\ncam1=[1 0 0; 0 1 0; 0 0 1]\nwidth=4\nheight=4", "3x3"),
    ("cam1=[1 0 0; 0 1 0; 0 0 1]\nwidth=4\nheight=4", "missing required key 'cam0'"),
    ("cam0=[1 0 0; 0 1 0; 0 0 1]\ncam1=[1 0 0; 0 1 0; 0 0 1]\nwidth=4\nheight=4\nndisp=1.5", "integer"),
    ("cam0=[1 0 0; 0 1 0; 0 0 1]\ncam1=[1 0 0; 0 1 0; 0 0 1]\nwidth=four\nheight=4", "not a number"),
    ("this line has no equals sign", "key=value"),
])
def test_malformed_calib_is_rejected(text, message):
    with pytest.raises(DataFormatError, match=message):
        parse_middlebury_calib(text)


def test_dataset_reads_training_scenes_with_masks(middlebury_tree):
    root, truth = middlebury_tree
    dataset = Middlebury2014Dataset(root, split="training", resolution="Q")
    assert len(dataset) == 2
    names = [dataset[i].meta["name"] for i in range(2)]
    assert names == ["Adirondack", "Motorcycle"]
    for i, name in enumerate(names):
        sample = dataset[i]
        source, written_disparity, code = truth[("trainingQ", name)]
        np.testing.assert_array_equal(sample.left, source.left)
        np.testing.assert_array_equal(sample.right, source.right)
        expected_valid = np.isfinite(written_disparity)
        np.testing.assert_array_equal(sample.valid, expected_valid)
        np.testing.assert_array_equal(sample.disparity[expected_valid], written_disparity[expected_valid])
        assert (sample.disparity[~expected_valid] == 0).all()
        np.testing.assert_array_equal(sample.occlusion, code == 128)
        np.testing.assert_array_equal(sample.disparity_right, source.disparity_right)
        assert sample.occlusion_right is None  # no mask1nocc.png written
        assert sample.meta["calib"].ndisp == 290 and sample.meta["ndisp"] == 290
        assert sample.meta["calib"].width == source.width


def test_other_resolution_and_test_split(middlebury_tree):
    root, _ = middlebury_tree
    assert len(Middlebury2014Dataset(root, resolution="H")) == 1
    test = Middlebury2014Dataset(root, split="test", resolution="Q")
    sample = test[0]
    assert sample.meta["name"] == "Australia" and sample.disparity is None and sample.valid is None
    with pytest.raises(FileNotFoundError, match="trainingF"):
        Middlebury2014Dataset(root, resolution="F")


def test_full_release_naming_disp0_pfm(tmp_path, middlebury_tree):
    root, _ = middlebury_tree
    scene = root / "trainingQ" / "Adirondack"
    (scene / "disp0GT.pfm").rename(scene / "disp0.pfm")
    sample = load_middlebury_scene(scene)
    assert sample.valid.sum() > 0
    assert [p.name for p in discover_middlebury_scenes(root / "trainingQ")] == ["Adirondack", "Motorcycle"]


def test_missing_ground_truth_fails_at_construction(middlebury_tree):
    root, _ = middlebury_tree
    (root / "trainingQ" / "Motorcycle" / "disp0GT.pfm").unlink()
    with pytest.raises(FileNotFoundError, match=r"Motorcycle: expected disp0GT\.pfm \(MiddEval3\) or disp0\.pfm"):
        Middlebury2014Dataset(root, resolution="Q")


def test_corrupt_files_fail_with_format_errors(middlebury_tree):
    root, _ = middlebury_tree
    scene = root / "trainingQ" / "Adirondack"
    data = (scene / "disp0GT.pfm").read_bytes()
    (scene / "disp0GT.pfm").write_bytes(data[: len(data) // 2])
    dataset = Middlebury2014Dataset(root, resolution="Q")
    with pytest.raises(DataFormatError, match="truncated"):
        dataset[0]
    (scene / "im0.png").write_bytes(b"\x89PNG\r\n\x1a\n broken")
    with pytest.raises(DataFormatError, match=r"im0\.png"):
        load_middlebury_scene(scene)


def test_colour_pfm_as_disparity_is_rejected(middlebury_tree):
    root, _ = middlebury_tree
    scene = root / "trainingQ" / "Adirondack"
    write_pfm(scene / "disp0GT.pfm", np.zeros((4, 4, 3), dtype=np.float32))
    with pytest.raises(DataFormatError, match="one channel"):
        load_middlebury_scene(scene)


def test_nocc_mask_codes(tmp_path):
    code = np.array([[255, 128, 0]], dtype=np.uint8)
    write_png_grey(tmp_path / "m.png", code)
    occluded, known = read_nocc_mask(tmp_path / "m.png")
    np.testing.assert_array_equal(occluded, [[False, True, False]])
    np.testing.assert_array_equal(known, [[True, True, False]])
    write_png_grey(tmp_path / "bad.png", np.array([[255, 7]], dtype=np.uint8))
    with pytest.raises(DataFormatError, match="0/128/255"):
        read_nocc_mask(tmp_path / "bad.png")


def test_wrong_root_is_reported(tmp_path):
    with pytest.raises(FileNotFoundError, match="Middlebury root not found"):
        Middlebury2014Dataset(tmp_path / "nope")
    (tmp_path / "empty").mkdir()
    with pytest.raises(FileNotFoundError, match="no Middlebury scenes"):
        Middlebury2014Dataset(tmp_path / "empty")
