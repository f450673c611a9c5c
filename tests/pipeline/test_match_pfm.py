"""PFM encoding: Middlebury's bottom-to-top rows, scale sign = byte order, +inf kept, bad files refused."""

from __future__ import annotations

import numpy as np
import pytest

from server.pipeline.pfm import decode_pfm, encode_pfm, read_pfm, write_pfm
from shared.errors import FormatError


def test_round_trip_keeps_rows_and_inf(tmp_path):
    img = np.arange(12, dtype=np.float32).reshape(3, 4)
    img[0, 0] = np.inf
    write_pfm(tmp_path / "d.pfm", img)
    back = read_pfm(tmp_path / "d.pfm")
    assert back.dtype == np.float32 and back.shape == (3, 4)
    np.testing.assert_array_equal(back, img)


def test_layout_is_little_endian_bottom_row_first():
    img = np.array([[1.0, 2.0], [3.0, 4.0]], np.float32)
    data = encode_pfm(img)
    assert data.startswith(b"Pf\n2 2\n-1.0\n")
    body = np.frombuffer(data[len(b"Pf\n2 2\n-1.0\n"):], "<f4")
    np.testing.assert_array_equal(body, [3.0, 4.0, 1.0, 2.0])


def test_big_endian_file_is_read():
    img = np.array([[1.5, -2.0, 7.0]], np.float32)
    data = encode_pfm(img, little_endian=False)
    assert b"\n1.0\n" in data
    np.testing.assert_array_equal(decode_pfm(data), img)


def test_colour_pfm_round_trip():
    img = np.random.default_rng(0).normal(size=(4, 5, 3)).astype(np.float32)
    np.testing.assert_array_equal(decode_pfm(encode_pfm(img)), img)


@pytest.mark.parametrize("data", [b"P6\n2 2\n255\n", b"Pf\n2 2\n-1.0\n" + b"\0" * 8, b"Pf\n2 2\n0\n" + b"\0" * 16])
def test_bad_files_are_refused(data):
    with pytest.raises(FormatError):
        decode_pfm(data)
