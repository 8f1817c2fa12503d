"""The randomised look family: seeded draws, ranges, and the sensor effects' basic laws."""

from dataclasses import fields

import numpy as np
import pytest
import torch

from bronchopt.geometry.camera import DEFAULT_CAMERA
from bronchopt.render import sensor
from bronchopt.render.looks import Look, LookRanges, sample_look

CAMERA = DEFAULT_CAMERA.resized(48, 48)


def test_same_seed_same_look_and_other_seeds_differ():
    a = sample_look(np.random.default_rng(7))
    assert a == sample_look(np.random.default_rng(7))
    others = [sample_look(np.random.default_rng(s)) for s in range(8, 16)]
    assert all(o != a for o in others)


def test_draws_stay_in_their_ranges_and_cover_every_option():
    r = LookRanges()
    looks = [sample_look(np.random.default_rng(s), r) for s in range(400)]
    counts = {len(lk.light_positions_mm) for lk in looks}
    assert counts == {1, 2, 3}
    for lk in looks:
        for x, y, z in lk.light_positions_mm:
            assert np.hypot(x, y) <= r.light_ring_mm[1] + 1e-9 and r.light_depth_mm[0] <= z <= r.light_depth_mm[1]
        assert r.falloff_power[0] <= lk.falloff_power <= r.falloff_power[1]
        assert r.gamma[0] <= lk.gamma <= r.gamma[1]
        assert all(r.white_balance[0] - 1e-9 <= g <= r.white_balance[1] + 1e-9 for g in lk.white_balance)
        assert lk.mucosa_rgb[0] >= lk.mucosa_rgb[1]  # red mucosa: red is the strongest channel
        assert all(0.0 <= c <= 1.0 for c in (*lk.mucosa_rgb, *lk.tint_rgb, *lk.vessel_rgb))
        assert lk.jpeg_quality == 0 or r.jpeg_quality[0] <= lk.jpeg_quality <= r.jpeg_quality[1]
    # Every optional effect is both on and off in some looks, near its probability.
    for name, p in (("blur_sigma_px", r.blur_probability), ("jpeg_quality", r.jpeg_probability),
                    ("fov_radius", r.fov_probability), ("vessel_strength", r.vessel_probability),
                    ("spot_strength", r.spot_probability)):
        share = np.mean([getattr(lk, name) > 0 for lk in looks])
        assert abs(share - p) < 0.1, name
    assert abs(np.mean([lk.auto_exposure for lk in looks]) - r.auto_exposure_probability) < 0.1
    assert Look(**{f.name: getattr(looks[0], f.name) for f in fields(Look)}) == looks[0]


def test_bad_look_is_rejected():
    good = sample_look(np.random.default_rng(0)).to_dict()
    with pytest.raises(ValueError):
        Look(**{**good, "light_positions_mm": (), "light_intensities": ()})
    with pytest.raises(ValueError):
        Look(**{**good, "gamma": 0.0})


def test_blur_keeps_a_constant_image_and_smooths_an_edge():
    flat = torch.full((1, 3, 20, 20), 0.4)
    assert torch.allclose(sensor.gaussian_blur(flat, 1.2), flat, atol=1e-6)
    edge = torch.zeros(1, 1, 20, 20)
    edge[..., 10:] = 1.0
    out = sensor.gaussian_blur(edge, 1.5)
    assert 0.2 < out[0, 0, 5, 9] < 0.5 < out[0, 0, 5, 10] < 0.8
    assert torch.equal(sensor.gaussian_blur(edge, 0.0), edge)


def test_noise_is_seeded_and_grows_with_signal():
    img = torch.cat([torch.full((1, 3, 32, 32), 0.1), torch.full((1, 3, 32, 32), 0.8)], dim=-1)
    a = sensor.sensor_noise(img, 0.0, 0.05, torch.Generator().manual_seed(3))
    assert torch.equal(a, sensor.sensor_noise(img, 0.0, 0.05, torch.Generator().manual_seed(3)))
    dark, bright = (a - img)[..., :32].std(), (a - img)[..., 32:].std()
    assert bright > 2.0 * dark


def test_jpeg_is_close_but_not_equal_and_mask_blacks_the_corners():
    g = torch.Generator().manual_seed(0)
    img = sensor.gaussian_blur(torch.rand(1, 3, 48, 48, generator=g), 3.0)
    out = sensor.jpeg_roundtrip(img, 30)
    assert out.shape == img.shape and 0.0 < (out - img).abs().mean() < 0.05
    mask = sensor.fov_mask(CAMERA, 0.9)
    assert mask[0, 0] == 0 and mask[-1, -1] == 0 and mask[int(CAMERA.cy), int(CAMERA.cx)] == 1
    assert torch.equal(sensor.fov_mask(CAMERA, 0.0), torch.ones(48, 48))


def test_tone_curve_is_monotonic_and_fixes_black_and_white():
    x = torch.linspace(0, 1, 101)
    for c in (-0.4, 0.0, 0.8):
        y = sensor.tone_curve(x, 2.2, c)
        assert (y[1:] >= y[:-1]).all() and y[0] == 0 and abs(y[-1] - 1) < 1e-6
    assert (sensor.tone_curve(x, 2.2, 0.8) != sensor.tone_curve(x, 2.2, 0.0)).any()
