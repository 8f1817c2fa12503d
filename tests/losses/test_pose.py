"""Pose-network loss: zero at the truth, hand-computed values, frame invariance, robustness at t -> 0,
the render term and the sequence weights."""

from __future__ import annotations

import math

import pytest
import torch

from bronchopt.geometry.camera import DEFAULT_CAMERA, Camera
from bronchopt.geometry.se3 import look_along, se3_exp
from bronchopt.losses.pose import (
    PoseLossConfig,
    pose_loss,
    pose_sequence_loss,
    relative_translation,
    render_loss,
    sequence_loss,
    sequence_weights,
    translation_direction_loss,
)
from bronchopt.losses.render import ms_ssim_window, normalize_depth_pair
from bronchopt.config import from_dict

torch.set_num_threads(1)
F64 = torch.float64


def poses(dtype=F64) -> tuple[torch.Tensor, torch.Tensor]:
    """(T_init, T_true) (2, 4, 4): two pairs, the truth 4-6 mm and 0.2-0.3 rad from the initial pose."""
    T_init = look_along(torch.tensor([[10.0, -20.0, 30.0], [0.0, 5.0, -7.0]], dtype=dtype),
                        torch.tensor([[0.2, 0.1, 1.0], [1.0, 0.0, 0.3]], dtype=dtype), roll=0.4)
    xi = torch.tensor([[3.0, -2.0, 3.0, 0.1, -0.2, 0.1], [-1.0, 4.0, 2.0, 0.0, 0.3, 0.05]], dtype=dtype)
    return T_init, T_init @ se3_exp(xi)


def plane_depth(T: torch.Tensor, camera: Camera) -> torch.Tensor:
    """Depth (B, H, W) of the tilted world plane `n . p = 40`, differentiable w.r.t. `T (B, 4, 4)`."""
    n = torch.tensor([0.1, 0.2, 1.0], dtype=T.dtype)
    n = n / n.norm()
    rays = camera.ray_directions(T.dtype).reshape(-1, 3)
    denom = (rays @ T[:, :3, :3].transpose(1, 2)) @ n  # (B, HW)
    depth = (40.0 - T[:, :3, 3] @ n)[:, None] / denom
    return depth.reshape(-1, camera.height, camera.width)


def test_zero_at_the_truth():
    T_init, T_true = poses()
    total, direction, rotation, magnitude = pose_loss(T_true, T_true, T_init)
    for term in (direction, rotation, magnitude):
        assert torch.allclose(term, torch.zeros(2, dtype=F64), atol=1e-12)
    assert torch.allclose(total, torch.zeros(2, dtype=F64), atol=1e-12)
    cam = DEFAULT_CAMERA.resized(128, 128)
    d = plane_depth(T_true, cam)
    assert torch.allclose(render_loss(d, d), torch.zeros(2, dtype=F64), atol=1e-6)
    out = pose_sequence_loss(T_true[None].expand(3, -1, -1, -1), T_true, T_init,
                             d[None].expand(3, -1, -1, -1), d)
    assert out.loss.abs() < 1e-6


def test_values_of_each_term():
    T_init = torch.eye(4, dtype=F64)[None]
    T_true = T_init.clone()
    T_true[0, :3, 3] = torch.tensor([10.0, 0.0, 0.0])
    # Perpendicular translation of the same length, rotated by 0.3 rad: direction pi/2, magnitude 0.
    T_hat = se3_exp(torch.tensor([0.0, 0.0, 0.0, 0.3, 0.0, 0.0], dtype=F64))[None]
    T_hat[0, :3, 3] = torch.tensor([0.0, 10.0, 0.0])
    total, direction, rotation, magnitude = pose_loss(T_hat, T_true, T_init)
    gate = (100.0 / (100.0 + 0.01)) * (100.0 / (100.0 + 1e-6))
    assert direction.item() == pytest.approx(gate * math.pi / 2, rel=1e-12)
    assert rotation.item() == pytest.approx(0.3, rel=1e-12)
    assert magnitude.item() == pytest.approx(0.0, abs=1e-12)
    # Same direction, twice as far: only the magnitude term, 0.1 per mm.
    T_far = T_true.clone()
    T_far[0, :3, 3] = torch.tensor([20.0, 0.0, 0.0])
    total, direction, rotation, magnitude = pose_loss(T_far, T_true, T_init)
    assert direction.item() == 0 and magnitude.item() == pytest.approx(10.0)
    assert total.item() == pytest.approx(1.0)
    cfg = PoseLossConfig(lambda_t=2.0, lambda_rot=3.0, lambda_tm=0.5)
    total, *_ = pose_loss(T_hat, T_true, T_init, cfg)
    assert total.item() == pytest.approx(2.0 * gate * math.pi / 2 + 3.0 * 0.3, rel=1e-12)


def test_direction_equals_arccos_of_the_normalised_dot_product():
    torch.manual_seed(0)
    a, b = 5.0 * torch.randn(100, 3, dtype=F64), 5.0 * torch.randn(100, 3, dtype=F64)
    angle = torch.arccos((a * b).sum(-1) / (a.norm(dim=-1) * b.norm(dim=-1)))
    na2, nb2 = a.norm(dim=-1) ** 2, b.norm(dim=-1) ** 2
    gates = (na2 / (na2 + 1e-6)) * (nb2 / (nb2 + 0.01))
    assert torch.allclose(translation_direction_loss(a, b, tau=0.1, eps=1e-3), gates * angle, atol=1e-10)
    # The gates only matter for tiny translations: above 1 mm the term is the angle to 1 %.
    assert torch.all(gates[(na2 > 1) & (nb2 > 1)] > 0.99)


def test_translations_are_relative_to_the_initial_camera():
    # The loss must not change when the whole scene (all three poses) moves rigidly.
    T_init, T_true = poses()
    T_hat = T_init @ se3_exp(torch.tensor([[1.0, 1.0, 2.0, 0.0, 0.1, 0.0], [0.5, 2.0, 1.0, 0.1, 0.1, 0.0]], dtype=F64))
    G = se3_exp(torch.tensor([100.0, -40.0, 7.0, 0.5, -1.0, 2.0], dtype=F64))
    a = pose_loss(T_hat, T_true, T_init)
    b = pose_loss(G @ T_hat, G @ T_true, G @ T_init)
    for x, y in zip(a, b):
        assert torch.allclose(x, y, atol=1e-9)
    # t is the true camera centre in the initial camera frame.
    t = relative_translation(T_init, T_true)
    c = T_true[:, :3, 3] - T_init[:, :3, 3]
    assert torch.allclose(t, (T_init[:, :3, :3].transpose(1, 2) @ c[..., None])[..., 0])


@pytest.mark.parametrize("case", ["t_zero", "t_hat_zero", "both_zero", "at_truth"])
def test_finite_gradients_at_zero_translation(case):
    T_init, T_true = poses()
    if case in ("t_zero", "both_zero"):
        T_true = T_true.clone()
        T_true[:, :3, 3] = T_init[:, :3, 3]  # a pure rotation perturbation: t = 0
    xi = torch.zeros(2, 6, dtype=F64, requires_grad=True)
    if case == "at_truth":
        base = T_true
    elif case == "t_zero":
        base = T_init @ se3_exp(torch.tensor([0.5, 0.0, 0.0, 0.0, 0.0, 0.1], dtype=F64))
    else:
        base = T_init  # t_hat = 0
    cam = DEFAULT_CAMERA.resized(64, 64)
    T_hat = base @ se3_exp(xi)
    out = pose_sequence_loss(T_hat[None], T_true, T_init, plane_depth(T_hat, cam)[None], plane_depth(T_true, cam))
    out.loss.backward()
    assert torch.isfinite(out.loss)
    assert torch.isfinite(xi.grad).all()
    for term in (out.steps[0].direction, out.steps[0].rotation, out.steps[0].magnitude, out.steps[0].render):
        assert torch.isfinite(term).all()


def test_direction_gradient_is_bounded_for_tiny_translations():
    t = torch.tensor([[5.0, 0.0, 0.0]], dtype=F64)
    for scale in (0.0, 1e-8, 1e-4, 1e-3, 1e-2, 1.0):
        t_hat = (scale * torch.tensor([[0.0, 1.0, 0.0]], dtype=F64)).requires_grad_()
        translation_direction_loss(t_hat, t, tau=0.1, eps=1e-3).sum().backward()
        assert torch.isfinite(t_hat.grad).all()
        assert t_hat.grad.norm() < 1e3  # ~ 1 / eps at most, not 1 / |t_hat|
    # A true translation far below tau contributes (almost) nothing, whatever the prediction.
    tiny = torch.tensor([[1e-4, 0.0, 0.0]], dtype=F64)
    assert translation_direction_loss(-t, tiny) < 1e-5


def test_render_loss_orders_and_differentiates():
    cam = DEFAULT_CAMERA.resized(128, 128)
    T_init, T_true = poses(torch.float32)
    xi = torch.zeros(2, 6, requires_grad=True)
    near = T_true @ se3_exp(xi + torch.tensor([0.5, 0.0, 0.0, 0.0, 0.02, 0.0]))
    far = T_true @ se3_exp(torch.tensor([3.0, 0.0, 0.0, 0.0, 0.3, 0.0]))
    d_true = plane_depth(T_true, cam)
    l_near = render_loss(plane_depth(near, cam), d_true)
    l_far = render_loss(plane_depth(far, cam), d_true)
    assert l_near.shape == (2,) and torch.all(l_near < l_far) and torch.all(l_near > 0)
    l_near.sum().backward()
    assert torch.isfinite(xi.grad).all() and xi.grad.abs().sum() > 0


def test_depth_pair_normalisation_shares_one_scale():
    a = torch.tensor([[[2.0, 4.0], [0.0, 1.0]]])
    b = torch.tensor([[[8.0, 4.0], [2.0, 0.0]]])
    na, nb = normalize_depth_pair(a, b)
    assert na.shape == (1, 1, 2, 2)
    assert torch.equal(na[0, 0], torch.tensor([[0.25, 0.5], [1.0, 0.125]]))
    assert torch.equal(nb[0, 0], torch.tensor([[1.0, 0.5], [0.25, 1.0]]))


def test_ms_ssim_window_fits_the_image():
    assert ms_ssim_window(128) == 7 and ms_ssim_window(224) == 11 and ms_ssim_window(64) == 3
    with pytest.raises(ValueError, match="too small"):
        ms_ssim_window(32)


def test_sequence_weights_and_sum():
    w = sequence_weights(3)
    assert torch.allclose(w, torch.tensor([0.36, 0.6, 1.0]))
    assert sequence_weights(1).tolist() == [1.0]
    losses = torch.tensor([[1.0, 2.0], [3.0, 4.0], [5.0, 6.0]])
    assert torch.allclose(sequence_loss(losses), torch.tensor([0.36 + 1.8 + 5.0, 0.72 + 2.4 + 6.0]))
    with pytest.raises(ValueError):
        sequence_weights(0)


def test_sequence_loss_combines_steps_with_the_render_term():
    cam = DEFAULT_CAMERA.resized(64, 64)
    T_init, T_true = poses()
    steps = torch.stack([T_init @ se3_exp(torch.full((2, 6), f, dtype=F64)) for f in (0.05, 0.1, 0.2)])
    d_pred = torch.stack([plane_depth(T, cam) for T in steps])
    d_true = plane_depth(T_true, cam)
    out = pose_sequence_loss(steps, T_true, T_init, d_pred, d_true)
    manual = sum(0.6 ** (2 - i) * (pose_loss(steps[i], T_true, T_init)[0] + 0.5 * render_loss(d_pred[i], d_true))
                 for i in range(3))
    assert torch.allclose(out.per_item, manual)
    assert out.loss == pytest.approx(manual.mean().item())
    assert len(out.steps) == 3 and out.steps[1].render is not None
    no_render = pose_sequence_loss(steps, T_true, T_init)
    assert no_render.steps[0].render is None and torch.all(no_render.per_item < out.per_item)
    with pytest.raises(ValueError, match="both"):
        pose_sequence_loss(steps, T_true, T_init, d_pred, None)


def test_config_checks():
    with pytest.raises(ValueError):
        PoseLossConfig(gamma=0.0)
    with pytest.raises(ValueError, match="unknown"):
        from_dict(PoseLossConfig, {"lambda_x": 1.0})
    assert from_dict(PoseLossConfig, {"lambda_tm": 0.2}).lambda_tm == 0.2
