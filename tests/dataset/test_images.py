"""PNG files of the dataset: lossless round trips, the depth scale, bad input."""

import numpy as np
import pytest
import torch
from PIL import Image

from bronchopt.errors import InputError
from bronchopt.images import (encode_png, read_depth_array, read_depth_png, read_rgb_array, read_rgb_png,
                              write_depth_png, write_rgb_png)


def test_rgb_round_trip(tmp_path):
    rng = np.random.default_rng(0)
    a = rng.integers(0, 256, (37, 53, 3), dtype=np.uint8)
    write_rgb_png(tmp_path / "a.png", a)
    assert np.array_equal(read_rgb_array(tmp_path / "a.png"), a)
    assert np.array_equal(np.asarray(Image.open(tmp_path / "a.png")), a)  # a standard PNG
    f = torch.rand(3, 8, 9)
    write_rgb_png(tmp_path / "f.png", f)
    back = read_rgb_png(tmp_path / "f.png")
    assert back.shape == (3, 8, 9) and (back - f).abs().max() <= 0.5 / 255 + 1e-6


def test_depth_round_trip_in_hundredths_of_a_millimetre(tmp_path):
    d = np.array([[0.0, 0.004, 0.006, 12.345], [655.35, np.nan, -1.0, 300.0]], dtype=np.float32)
    write_depth_png(tmp_path / "d.png", d)
    assert Image.open(tmp_path / "d.png").mode == "I;16"
    raw = np.asarray(Image.open(tmp_path / "d.png"))
    assert raw.tolist() == [[0, 0, 1, 1234], [65535, 0, 0, 30000]]  # round(mm * 100); NaN and < 0 -> none
    back = read_depth_array(tmp_path / "d.png")
    assert back.dtype == np.float32 and np.allclose(back, raw / 100.0)
    assert torch.equal(read_depth_png(tmp_path / "d.png"), torch.from_numpy(back))
    with pytest.raises(ValueError, match="16-bit"):
        write_depth_png(tmp_path / "far.png", np.array([[700.0]]))


def test_equal_arrays_give_equal_bytes_and_bad_arrays_are_refused():
    a = np.arange(60, dtype=np.uint8).reshape(4, 5, 3)
    assert encode_png(a) == encode_png(a.copy())
    with pytest.raises(ValueError):
        encode_png(a.astype(np.float32))
    with pytest.raises(ValueError):
        encode_png(np.zeros((4, 5), np.uint8))


def test_missing_corrupt_and_wrong_kind(tmp_path):
    with pytest.raises(InputError, match="missing"):
        read_rgb_array(tmp_path / "none.png")
    (tmp_path / "bad.png").write_bytes(b"\x89PNG\r\n\x1a\nrubbish")
    with pytest.raises(InputError, match=r"bad\.png: corrupt"):
        read_rgb_array(tmp_path / "bad.png")
    write_depth_png(tmp_path / "d.png", np.ones((3, 3)))
    with pytest.raises(InputError, match="expected an 8-bit RGB PNG"):
        read_rgb_array(tmp_path / "d.png")
    write_rgb_png(tmp_path / "c.png", np.zeros((3, 3, 3), np.uint8))
    with pytest.raises(InputError, match="one 16-bit channel"):
        read_depth_array(tmp_path / "c.png")
