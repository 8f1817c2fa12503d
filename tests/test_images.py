"""Frames and depth maps: PNG round trips, the depth scale, bad input; the resizes and conversions."""

import numpy as np
import pytest
import torch
from PIL import Image

from bronchopt.errors import InputError
from bronchopt.images import (depth_to_input, encode_png, read_depth_array, read_rgb_array, resize_depth, resize_frame,
                              resize_map, resize_rgb, rgb_to_input, rgb_to_tensor, sample_depth, uint8_to_float,
                              write_depth_png, write_rgb_png)


def test_rgb_round_trip(tmp_path):
    rng = np.random.default_rng(0)
    a = rng.integers(0, 256, (37, 53, 3), dtype=np.uint8)
    write_rgb_png(tmp_path / "a.png", a)
    assert np.array_equal(read_rgb_array(tmp_path / "a.png"), a)
    assert np.array_equal(np.asarray(Image.open(tmp_path / "a.png")), a)  # a standard PNG
    f = torch.rand(3, 8, 9)
    write_rgb_png(tmp_path / "f.png", f)
    back = rgb_to_tensor(read_rgb_array(tmp_path / "f.png"))
    assert back.shape == (3, 8, 9) and (back - f).abs().max() <= 0.5 / 255 + 1e-6


def test_depth_round_trip_in_hundredths_of_a_millimetre(tmp_path):
    d = np.array([[0.0, 0.004, 0.006, 12.345], [655.35, np.nan, -1.0, 300.0]], dtype=np.float32)
    write_depth_png(tmp_path / "d.png", d)
    assert Image.open(tmp_path / "d.png").mode == "I;16"
    raw = np.asarray(Image.open(tmp_path / "d.png"))
    assert raw.tolist() == [[0, 0, 1, 1234], [65535, 0, 0, 30000]]  # round(mm * 100); NaN and < 0 -> none
    back = read_depth_array(tmp_path / "d.png")
    assert back.dtype == np.float32 and np.allclose(back, raw / 100.0)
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


def test_resizes_keep_their_conventions():
    rng = np.random.default_rng(1)
    frame = rng.integers(0, 256, (40, 50, 3), dtype=np.uint8)
    small = resize_frame(frame, 16)
    assert small.shape == (3, 16, 16) and small.dtype == torch.uint8
    assert torch.equal(uint8_to_float(small), small.float() / 255.0)
    x = rgb_to_tensor(frame)[None]
    assert resize_rgb(x, (40, 50)) is x  # already that size: the input itself
    flat = np.full((40, 50, 3), 77, dtype=np.uint8)
    assert torch.all(resize_frame(flat, 16) == 77)  # a flat frame stays flat
    # area resize in log-depth: a 2x2 block of 1 and 4 mm -> their geometric mean; half-empty -> kept
    d = torch.tensor([[1.0, 4.0, 0.0, 0.0], [4.0, 1.0, 0.0, 2.0]] * 2)
    r = resize_depth(d, 2)
    assert r[0, 0] == pytest.approx(2.0) and r[0, 1] == 0.0
    # point samples: a constant valid map is exact where all four neighbours are valid, unknown beside holes
    c = torch.full((8, 8), 5.0)
    valid = torch.ones(8, 8, dtype=torch.bool)
    valid[:, :2] = False
    out, known = sample_depth(torch.where(valid, c, 0.0), valid, (4, 4))
    assert out.shape == known.shape == (1, 4, 4)
    assert torch.allclose(out[known], torch.tensor(5.0)) and not known[0, :, 0].any() and known[0, :, 2:].all()
    z = torch.arange(12.0).reshape(1, 3, 4)
    assert resize_map(z, (3, 4)) is z and resize_map(z, (6, 8)).shape == (1, 6, 8)


def test_encoder_input_normalisation_is_scale_invariant_for_depth():
    d = 5.0 + torch.rand(2, 16, 16)
    d[0, :3] = 0.0
    a, b = depth_to_input(d), depth_to_input(3.7 * d)
    assert a.shape == (2, 3, 16, 16) and torch.allclose(a, b, atol=1e-5)
    black = rgb_to_input(torch.zeros(1, 3, 2, 2))
    assert torch.allclose(a[0, :, 0, 0], black[0, :, 0, 0])  # no surface -> the normalised black image
