"""OffsetNet baseline: size, shapes for both view kinds, zero offset, and one optimiser step."""

from __future__ import annotations

import pytest
import torch

from bronchopt.geometry.camera import DEFAULT_CAMERA
from bronchopt.models.offsetnet import OffsetNet, OffsetNetConfig
from bronchopt.losses.pose import pose_loss
from bronchopt.config import from_dict
from tests.models.test_pose_net import depth_as_rgb, tube_depth, tube_poses

torch.set_num_threads(1)

CAMERA = DEFAULT_CAMERA.resized(128, 128)


def net(**overrides) -> OffsetNet:
    torch.manual_seed(0)
    return OffsetNet(OffsetNetConfig(**overrides))


def test_at_most_two_million_parameters():
    n = sum(p.numel() for p in net().parameters())
    assert 0.5e6 < n <= 2e6


@pytest.mark.parametrize("view", ["depth", "rgb"])
def test_shapes_and_small_first_offsets(view):
    T_true, T_init = tube_poses(2)
    rgb = depth_as_rgb(tube_depth(T_true, CAMERA))
    d_init = tube_depth(T_init, CAMERA)
    rendered = d_init if view == "depth" else depth_as_rgb(d_init)
    out = net(view=view)(rgb, rendered, T_init)
    assert out.delta.shape == (2, 6) and out.pose.shape == (2, 4, 4)
    assert out.delta[:, :3].abs().max() < 0.5 and out.delta[:, 3:].abs().max() < 0.02
    assert net(view=view)(rgb, rendered).pose is None


def test_zero_head_returns_the_initial_pose_exactly():
    model = net()
    with torch.no_grad():
        model.head[-1].weight.zero_()
        model.head[-1].bias.zero_()
    T_true, T_init = tube_poses(2)
    out = model(depth_as_rgb(tube_depth(T_true, CAMERA)), tube_depth(T_init, CAMERA), T_init)
    assert torch.all(out.delta == 0) and torch.equal(out.pose, T_init)


def test_one_optimiser_step_lowers_the_pose_loss():
    model = net()
    cam = DEFAULT_CAMERA.resized(64, 64)
    T_true, T_init = tube_poses(4, seed=3)
    rgb, d_init = depth_as_rgb(tube_depth(T_true, cam)), tube_depth(T_init, cam)

    def loss() -> torch.Tensor:
        return pose_loss(model(rgb, d_init, T_init).pose, T_true, T_init)[0].mean()

    opt = torch.optim.Adam(model.parameters(), lr=1e-4)
    before = loss()
    opt.zero_grad()
    before.backward()
    assert all(torch.isfinite(p.grad).all() for p in model.parameters())
    opt.step()
    with torch.no_grad():
        assert loss() < 0.95 * before


def test_bad_inputs_and_config():
    model = net()
    with pytest.raises(ValueError, match="same size"):
        model(torch.rand(1, 3, 64, 64), torch.ones(1, 32, 32))
    with pytest.raises(ValueError):
        OffsetNetConfig(view="normals")
    with pytest.raises(ValueError):
        OffsetNetConfig(widths=(30, 64))
    cfg = OffsetNetConfig(view="rgb", widths=(16, 32))
    assert from_dict(OffsetNetConfig, cfg.to_dict()) == cfg
    with pytest.raises(ValueError, match="unknown"):
        from_dict(OffsetNetConfig, {"width": 3})
