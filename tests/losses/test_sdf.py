"""The SDF barrier: hand-computed values, closed-form derivatives against autograd, descent into the lumen."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from bronchopt.anatomy.sdf import sample_sdf
from bronchopt.losses.sdf import SDFLossConfig, sdf_loss, sdf_loss_derivatives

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
