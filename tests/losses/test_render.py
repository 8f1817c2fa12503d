"""The depth-similarity terms: scale invariance, MS-SSIM against pytorch-msssim, the miss charge."""

from __future__ import annotations


import numpy as np
import pytest
import torch
from pytorch_msssim import ms_ssim

from bronchopt.losses.render import (
    contrast_fit,
    huber,
    logdepth_render_loss,
    ms_ssim_settings,
    ms_ssim_value,
    msssim_render_loss,
)

def test_ms_ssim_matches_pytorch_msssim_where_it_runs():
    torch.manual_seed(0)
    x = torch.rand(2, 1, 128, 131, dtype=torch.float64)
    y = (0.7 * x + 0.3 * torch.rand_like(x)).clamp(0, 1)
    ref = ms_ssim(x, y, data_range=1.0, size_average=False, win_size=7)
    # pytorch-msssim builds its window in float32, hence the tolerance
    np.testing.assert_allclose(ms_ssim_value(x, y).numpy(), ref.numpy(), rtol=1e-5)
    assert ms_ssim_settings(128) == (7, pytest.approx([0.0448, 0.2856, 0.3001, 0.2363, 0.1333], rel=2e-3))
    win, w = ms_ssim_settings(32)
    assert win == 7 and len(w) == 3 and sum(w) == pytest.approx(1.0)
    assert 32 > (win - 1) * 2 ** (len(w) - 1)
    # identical images give 1, and the gradient stays finite where structure is lost entirely
    assert float(ms_ssim_value(x, x)[0]) == pytest.approx(1.0)
    a = torch.zeros(1, 1, 32, 32, dtype=torch.float64, requires_grad=True)
    b = torch.rand(1, 1, 32, 32, dtype=torch.float64)
    ms_ssim_value(a, b).sum().backward()
    assert torch.isfinite(a.grad).all()


def _depth_pair(seed=0):
    g = torch.Generator().manual_seed(seed)
    d = 5.0 + 20.0 * torch.rand(1, 48, 48, generator=g, dtype=torch.float64)
    d = torch.nn.functional.avg_pool2d(d[None], 5, 1, 2)[0]
    return d, d > 0


def test_render_losses_are_scale_invariant_and_zero_at_a_match():
    d, v = _depth_pair()
    other, _ = _depth_pair(1)
    for k in (0.01, 1.0, 37.0):
        assert float(logdepth_render_loss(d, v, k * d, v)) == pytest.approx(0.0, abs=1e-12)
        assert float(msssim_render_loss(d, v, k * d, v)) == pytest.approx(0.0, abs=1e-9)
        np.testing.assert_allclose(logdepth_render_loss(d, v, k * other, v).numpy(),
                                   logdepth_render_loss(d, v, other, v).numpy(), rtol=1e-9)
        np.testing.assert_allclose(msssim_render_loss(d, v, k * other, v).numpy(),
                                   msssim_render_loss(d, v, other, v).numpy(), rtol=1e-7)
    assert float(logdepth_render_loss(d, v, other, v)) > 0.002
    assert float(msssim_render_loss(d, v, other, v)) > 0.01


def test_logdepth_loss_charges_pixels_seen_by_one_map_only():
    d, v = _depth_pair()
    blind = v.clone()
    blind[:, :, :24] = False  # the render sees nothing on the left half
    loss = float(logdepth_render_loss(torch.where(blind, d, 0.0), blind, d, v, delta=0.2, miss=1.0))
    assert loss == pytest.approx(0.5 * float(huber(torch.tensor(1.0), 0.2)), rel=1e-9)
    nothing = torch.zeros_like(v)
    assert float(logdepth_render_loss(torch.zeros_like(d), nothing, d, v)) == pytest.approx(
        float(huber(torch.tensor(1.0), 0.2)))
    assert torch.isfinite(logdepth_render_loss(torch.zeros_like(d), nothing, torch.zeros_like(d), nothing)).all()


def test_contrast_fit_removes_a_power_law_of_the_target_within_its_clamp():
    d, v = _depth_pair()
    other, _ = _depth_pair(1)
    # an estimate k d^a: free for |a - 1| within the clamp, charged as before when the fit is off
    for a in (0.9, 1.08, 1.15):
        stretched = 3.0 * d ** a
        assert float(logdepth_render_loss(d, v, stretched, v, contrast=0.15)) == pytest.approx(0.0, abs=1e-12)
        assert float(logdepth_render_loss(d, v, stretched, v)) > 1e-5
    # beyond the clamp only the clamp's share is removed
    x = torch.log(d) - torch.log(d).mean()
    slope = contrast_fit(x, 1.3 * x, v, 0.15)
    assert float(slope) == pytest.approx(1.15)
    assert float(logdepth_render_loss(d, v, d ** 1.3, v, contrast=0.15)) > 0
    # a flat render or an empty overlap fits nothing (slope 1), and a real mismatch still costs
    assert float(contrast_fit(torch.zeros_like(x), x, v, 0.15)) == 1.0
    assert float(contrast_fit(x, x, torch.zeros_like(v), 0.15)) == 1.0
    assert float(logdepth_render_loss(d, v, other, v, contrast=0.15)) > 0.002
