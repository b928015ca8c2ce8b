"""PFM reader/writer against byte layouts built by hand from the format description."""

import struct

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from evidential_fusion.data import DataFormatError, encode_pfm, parse_pfm, read_pfm, write_pfm


def _hand_made_pfm(rows_top_down, magic, scale_text, endian):
    """Header + samples written bottom row first, packed with struct (independent of numpy)."""
    height = len(rows_top_down)
    width = len(rows_top_down[0]) if magic == b"Pf" else len(rows_top_down[0]) // 3
    header = magic + f"\n{width} {height}\n{scale_text}\n".encode()
    body = b"".join(struct.pack(f"{endian}{len(row)}f", *row) for row in reversed(rows_top_down))
    return header + body


def test_grey_little_endian_is_written_byte_for_byte(tmp_path):
    image = np.array([[0.0, 1.5, -2.0], [3.25, np.inf, 7.0]], dtype=np.float32)
    write_pfm(tmp_path / "g.pfm", image)
    expected = _hand_made_pfm([[0.0, 1.5, -2.0], [3.25, float("inf"), 7.0]], b"Pf", "-1.000000", "<")
    assert (tmp_path / "g.pfm").read_bytes() == expected


def test_colour_big_endian_is_written_byte_for_byte():
    image = np.arange(2 * 2 * 3, dtype=np.float32).reshape(2, 2, 3) / 4
    encoded = encode_pfm(image, scale=2.0, little_endian=False)
    rows = [image[0].reshape(-1).tolist(), image[1].reshape(-1).tolist()]
    assert encoded == _hand_made_pfm(rows, b"PF", "2.000000", ">")
    assert encoded.startswith(b"PF\n2 2\n2.000000\n")


@pytest.mark.parametrize("endian, scale_text, scale", [("<", "-1", -1.0), (">", "1.0", 1.0), ("<", "-0.5", -0.5)])
def test_reads_hand_made_files_of_both_endians(tmp_path, endian, scale_text, scale):
    rows = [[1.0, 2.0], [3.0, float("nan")], [5.0, -6.5]]
    path = tmp_path / "x.pfm"
    path.write_bytes(_hand_made_pfm(rows, b"Pf", scale_text, endian))
    image, read_scale = read_pfm(path)
    assert read_scale == scale
    assert image.dtype == np.float32 and image.shape == (3, 2)
    np.testing.assert_array_equal(image, np.array(rows, dtype=np.float32))  # top row first; NaN == NaN
    assert image.flags.c_contiguous and image.dtype.byteorder in ("=", "<" if np.little_endian else ">")


def test_reads_colour_with_interleaved_channels():
    rows = [[1, 2, 3, 4, 5, 6]]  # one row, two pixels, RGB interleaved
    image, _ = parse_pfm(_hand_made_pfm(rows, b"PF", "-1", "<"))
    np.testing.assert_array_equal(image, np.array([[[1, 2, 3], [4, 5, 6]]], dtype=np.float32))


def test_header_tokens_may_be_separated_by_any_whitespace():
    body = struct.pack("<2f", 4.0, 8.0)
    image, scale = parse_pfm(b"Pf 2  1\t-1.0\n" + body)
    np.testing.assert_array_equal(image, [[4.0, 8.0]])
    assert scale == -1.0


@settings(max_examples=25, deadline=None)
@given(height=st.integers(1, 6), width=st.integers(1, 6), colour=st.booleans(), little=st.booleans(),
       seed=st.integers(0, 2**16))
def test_round_trip(height, width, colour, little, seed):
    rng = np.random.default_rng(seed)
    shape = (height, width, 3) if colour else (height, width)
    image = (rng.standard_normal(shape) * 100).astype(np.float32)
    decoded, scale = parse_pfm(encode_pfm(image, little_endian=little))
    np.testing.assert_array_equal(decoded, image)
    assert (scale < 0) == little


@pytest.mark.parametrize("payload, message", [
    (b"P6\n2 1\n255\n\x00\x00\x00", "not a PFM"),
    (b"Pf\n2 1\n-1\n" + struct.pack("<f", 1.0), "truncated"),
    (b"Pf\n2 1\n0\n" + struct.pack("<2f", 1.0, 2.0), "scale is 0"),
    (b"Pf\n0 1\n-1\n", "positive"),
    (b"PF\n2 2\n-1\n" + struct.pack("<11f", *range(11)), "truncated"),
    (b"", "not a PFM"),
])
def test_corrupt_files_are_rejected_with_a_clear_error(tmp_path, payload, message):
    path = tmp_path / "bad.pfm"
    path.write_bytes(payload)
    with pytest.raises(DataFormatError, match=message):
        read_pfm(path)


def test_missing_file_is_file_not_found(tmp_path):
    with pytest.raises(FileNotFoundError, match=r"nothere\.pfm"):
        read_pfm(tmp_path / "nothere.pfm")


def test_writer_rejects_unsupported_shapes():
    with pytest.raises(ValueError, match="PFM holds"):
        encode_pfm(np.zeros((2, 2, 2), dtype=np.float32))
