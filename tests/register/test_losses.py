"""The refiner's loss terms: hand-computed SDF values, scale invariance, MS-SSIM against pytorch-msssim."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from pytorch_msssim import ms_ssim

from bronchopt.anatomy.sdf import sample_sdf
from bronchopt.register.losses import (
    SDFLossConfig,
    huber,
    logdepth_render_loss,
    ms_ssim_settings,
    ms_ssim_value,
    msssim_render_loss,
    sdf_loss,
    sdf_loss_derivatives,
)

CFG = SDFLossConfig(tau=1.0, gamma=2.0, eps=0.01)


def _softplus(x: float) -> float:
    return math.log1p(math.exp(x))


@pytest.mark.parametrize(
    "s, expected",
    [
        # deep inside: only the soft wall term, tiny
        (-3.0, _softplus(2.0 * (-3.0 + 1.0)) ** 2),
        # within tau of the wall: soft term + log barrier -log(0.4 / 1)
        (-0.4, _softplus(2.0 * 0.6) ** 2 - math.log(0.4)),
        # outside: soft term + clamped barrier -log(0.01) + relu(s)^2
        (0.5, _softplus(2.0 * 1.5) ** 2 - math.log(0.01) + 0.25),
        # at the wall the barrier is at its ceiling
        (0.0, _softplus(2.0) ** 2 - math.log(0.01)),
    ],
)
def test_sdf_loss_matches_hand_computed_values(s, expected):
    assert float(sdf_loss(torch.tensor(s, dtype=torch.float64), CFG)) == pytest.approx(expected, rel=1e-12)


def test_sdf_loss_weights_and_margin():
    s = torch.tensor([-2.0, -0.3, 0.7], dtype=torch.float64)
    only_out = SDFLossConfig(w_in=0.0, w_near=0.0, w_out=1.0)
    np.testing.assert_allclose(sdf_loss(s, only_out).numpy(), [0.0, 0.0, 0.49])
    only_near = SDFLossConfig(tau=0.5, w_in=0.0, w_near=1.0, w_out=0.0)
    np.testing.assert_allclose(sdf_loss(s, only_near).numpy(), [0.0, -math.log(0.3 / 0.5), -math.log(0.01 / 0.5)])
    assert (sdf_loss(torch.linspace(-5, 3, 50), CFG) >= 0).all()


def test_sdf_loss_derivatives_match_autograd():
    s = torch.tensor([-4.0, -1.5, -0.6, -0.2, -0.005, 0.3, 2.0], dtype=torch.float64, requires_grad=True)
    f, d1, d2 = sdf_loss_derivatives(s, CFG)
    (g,) = torch.autograd.grad(sdf_loss(s, CFG).sum(), s, create_graph=True)
    (h,) = torch.autograd.grad(g.sum(), s)
    np.testing.assert_allclose(f.detach().numpy(), sdf_loss(s, CFG).detach().numpy())
    np.testing.assert_allclose(d1.detach().numpy(), g.detach().numpy(), rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(d2.detach().numpy(), h.numpy(), rtol=1e-10, atol=1e-12)


def test_sdf_gradient_pushes_an_outside_camera_inward(small_case):
    sdf, w2i = small_case.sdf.torch(dtype=torch.float64)
    # A point in the tissue beside the trachea: 1.5 radii off its centerline.
    trachea = small_case.tree.by_id()[small_case.tree.root]
    i = len(trachea.points) // 2
    axis = trachea.points[i + 2] - trachea.points[i - 2]
    side = np.cross(axis, [1.0, 0.0, 0.0])
    side /= np.linalg.norm(side)
    p = torch.tensor(trachea.points[i] + 1.5 * trachea.radius[i] * side, requires_grad=True)
    s = sample_sdf(p, sdf, w2i)
    assert float(s.detach()) > 0
    (g,) = torch.autograd.grad(sdf_loss(s, CFG), p)
    step = p.detach() - 0.5 * g / g.norm()
    assert float(sample_sdf(step, sdf, w2i)) < float(s.detach()) - 0.3  # descent moves towards the lumen
    centre = torch.tensor(trachea.points[i])
    assert float(((centre - p.detach()) * -g).sum()) > 0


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
