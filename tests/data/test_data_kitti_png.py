"""KITTI 16-bit disparity PNGs written with OpenCV as the benchmark stores them."""

import cv2
import numpy as np
import pytest

from evidential_fusion.data import DataFormatError, read_kitti_disparity, write_kitti_disparity


def _png_bit_depth(path):
    return path.read_bytes()[24]  # IHDR: 8-byte signature, 4 length, 4 type, 4 width, 4 height, then bit depth


def test_reads_codes_divided_by_256_with_zero_invalid(tmp_path):
    codes = np.array([[0, 256, 257], [65535, 1, 12800]], dtype=np.uint16)
    path = tmp_path / "000000_10.png"
    assert cv2.imwrite(str(path), codes)
    assert _png_bit_depth(path) == 16
    disparity, valid = read_kitti_disparity(path)
    assert disparity.dtype == np.float32 and valid.dtype == bool
    np.testing.assert_array_equal(valid, [[False, True, True], [True, True, True]])
    np.testing.assert_allclose(disparity, codes / 256.0, rtol=0, atol=0)
    assert disparity[0, 0] == 0


def test_round_trip_quantises_to_one_256th(tmp_path):
    rng = np.random.default_rng(0)
    disparity = rng.uniform(0.0, 200.0, size=(7, 11))
    valid = rng.random((7, 11)) > 0.3
    path = tmp_path / "d.png"
    write_kitti_disparity(path, disparity, valid)
    assert _png_bit_depth(path) == 16
    read, read_valid = read_kitti_disparity(path)
    np.testing.assert_array_equal(read_valid, valid)
    assert np.abs(read[valid] - disparity[valid]).max() <= 0.5 / 256 + 1e-7
    assert (read[~valid] == 0).all()


def test_tiny_valid_disparity_stays_valid():
    from evidential_fusion.data.kitti_png import encode_kitti_disparity

    codes = encode_kitti_disparity(np.array([[0.0001, 0.0]]), np.array([[True, False]]))
    np.testing.assert_array_equal(codes, [[1, 0]])


def test_rejects_values_beyond_the_format():
    with pytest.raises(ValueError, match=r"up to 255\.996"):
        write_kitti_disparity("unused.png", np.array([[300.0]]))


def test_rejects_8_bit_and_colour_pngs(tmp_path):
    eight = tmp_path / "eight.png"
    cv2.imwrite(str(eight), np.zeros((4, 4), dtype=np.uint8))
    with pytest.raises(DataFormatError, match="16-bit single-channel"):
        read_kitti_disparity(eight)
    colour = tmp_path / "colour.png"
    cv2.imwrite(str(colour), np.zeros((4, 4, 3), dtype=np.uint16))
    with pytest.raises(DataFormatError, match="3 channel"):
        read_kitti_disparity(colour)


def test_rejects_truncated_and_garbage_files(tmp_path):
    good = tmp_path / "good.png"
    cv2.imwrite(str(good), (np.arange(64 * 64).reshape(64, 64) % 60000).astype(np.uint16))
    truncated = tmp_path / "truncated.png"
    truncated.write_bytes(good.read_bytes()[:60])
    with pytest.raises(DataFormatError, match="corrupt or truncated"):
        read_kitti_disparity(truncated)
    garbage = tmp_path / "garbage.png"
    garbage.write_bytes(b"not a png at all")
    with pytest.raises(DataFormatError):
        read_kitti_disparity(garbage)
    with pytest.raises(FileNotFoundError):
        read_kitti_disparity(tmp_path / "missing.png")
