"""PoseOpt network: presets, shapes, small first steps, exact zero update, the iterate loop (rendering,
warping, detaching), a paper-preset smoke run, and one optimiser step that lowers the sequence loss."""

from __future__ import annotations

import time

import pytest
import torch
import trimesh

from bronchopt.errors import InputError
from bronchopt.geometry.camera import DEFAULT_CAMERA, Camera
from bronchopt.geometry.se3 import look_along, se3_exp
from bronchopt.models.encoder import BronchoEncoder, EncoderConfig
from bronchopt.models.pose_net import (
    POSE_NET_PRESETS,
    LoFTRLayer,
    PoseIterations,
    PoseNet,
    PoseNetConfig,
    sine_position_encoding,
)
from bronchopt.models.warp import WarpConfig
from bronchopt.render.diff import DepthRenderer
from bronchopt.losses.pose import pose_sequence_loss
from bronchopt.config import from_dict

torch.set_num_threads(1)

TUBE_RADIUS, TUBE_END = 6.0, 60.0


def tube_depth(T_world_cam: torch.Tensor, camera: Camera) -> torch.Tensor:
    """z-depth (B, H, W) mm inside a tube `x^2 + y^2 = r^2` along world +z, closed at `z = TUBE_END`;
    analytic and differentiable w.r.t. the pose (an airway-like stand-in for `DepthRenderer`)."""
    rays = camera.ray_directions(T_world_cam.dtype).reshape(1, -1, 3)
    d = rays @ T_world_cam[:, :3, :3].transpose(1, 2)  # world directions scaled so that s = z-depth
    o = T_world_cam[:, None, :3, 3]
    a = d[..., 0] ** 2 + d[..., 1] ** 2
    b = 2.0 * (o[..., 0] * d[..., 0] + o[..., 1] * d[..., 1])
    c = o[..., 0] ** 2 + o[..., 1] ** 2 - TUBE_RADIUS**2
    radial = a > 1e-9
    a_safe = torch.where(radial, a, torch.ones_like(a))
    s_wall = (-b + torch.sqrt((b * b - 4.0 * a_safe * c).clamp_min(0.0))) / (2.0 * a_safe)
    s_wall = torch.where(radial, s_wall, torch.full_like(s_wall, 1e9))
    axial = d[..., 2] > 1e-9
    s_cap = torch.where(axial, (TUBE_END - o[..., 2]) / torch.where(axial, d[..., 2], torch.ones_like(a)),
                        torch.full_like(a, 1e9))
    s = torch.minimum(s_wall, s_cap)
    s = torch.where(s < 1e8, s, torch.zeros_like(s))
    return s.reshape(-1, camera.height, camera.width)


def depth_as_rgb(depth: torch.Tensor) -> torch.Tensor:
    """A stand-in bronchoscope frame (B, 3, H, W) in [0, 1]: brighter where the wall is near."""
    g = (3.0 / depth.clamp_min(1.0)).clamp(0.0, 1.0)
    return g[:, None].expand(-1, 3, -1, -1).contiguous()


def tube_poses(B: int, seed: int = 0) -> tuple[torch.Tensor, torch.Tensor]:
    """(T_true, T_init) (B, 4, 4): cameras in the tube looking roughly distally, and their perturbations
    (about 2 mm, 0.1 rad)."""
    g = torch.Generator().manual_seed(seed)
    pos = torch.cat([2.0 * torch.rand(B, 2, generator=g) - 1.0, 10.0 + 5.0 * torch.rand(B, 1, generator=g)], -1)
    fwd = torch.cat([0.3 * torch.randn(B, 2, generator=g), torch.ones(B, 1)], -1)
    T_true = look_along(pos, fwd, roll=torch.rand(B, generator=g) * 6.0)
    xi = torch.cat([1.2 * torch.randn(B, 3, generator=g), 0.06 * torch.randn(B, 3, generator=g)], -1)
    return T_true, T_true @ se3_exp(xi)


@pytest.fixture(scope="module")
def cpu_encoder() -> BronchoEncoder:
    torch.manual_seed(0)
    return BronchoEncoder(EncoderConfig.preset("cpu")).eval()


def cpu_net(**overrides) -> PoseNet:
    torch.manual_seed(1)
    return PoseNet(PoseNetConfig.preset("cpu", **overrides))


def test_presets_and_config_round_trip():
    assert set(POSE_NET_PRESETS) == {"cpu", "paper"}
    paper = PoseNetConfig.preset("paper")
    assert (paper.feature_dim, paper.dim, paper.fuser_layers, paper.head_layers, paper.steps) == (384, 256, 4, 2, 3)
    assert PoseNetConfig.preset("cpu").feature_dim == EncoderConfig.preset("cpu").dim
    assert paper.feature_dim == EncoderConfig.preset("vits16").dim
    cfg = PoseNetConfig.preset("cpu", depth_source="render", warp=WarpConfig(supersample=3))
    assert from_dict(PoseNetConfig, cfg.to_dict()) == cfg
    with pytest.raises(InputError):
        PoseNetConfig.preset("large")
    with pytest.raises(ValueError, match="unknown"):
        from_dict(PoseNetConfig, {"dims": 3})
    with pytest.raises(ValueError):
        PoseNetConfig(dim=90, heads=4)
    with pytest.raises(ValueError):
        PoseNetConfig(depth_source="splat")


def test_forward_shapes_and_small_first_updates(cpu_encoder):
    net = cpu_net()
    F = cpu_encoder(torch.randn(2, 3, 128, 128)).features
    assert F.shape == (2, 192, 16, 16)
    out = net(F, torch.flip(F, dims=[-1]))
    assert out.delta.shape == (2, 6) and out.confidence.shape == (2, 2)
    assert torch.allclose(out.confidence, torch.full((2, 2), 0.5))
    assert out.delta[:, :3].abs().max() < 0.5  # mm
    assert out.delta[:, 3:].abs().max() < 0.02  # rad
    assert torch.allclose(net.scales, torch.tensor([5.0, 0.25]))
    valid = torch.zeros(2, 1, 16, 16, dtype=torch.bool)
    assert torch.isfinite(net(F, F, valid).delta).all()
    with pytest.raises(ValueError, match="F_I and F_d"):
        net(F, F[:, :, :8])


def test_zero_head_returns_the_input_pose_exactly(cpu_encoder):
    net = cpu_net()
    with torch.no_grad():
        net.delta_head.weight.zero_()
        net.delta_head.bias.zero_()
    cam = DEFAULT_CAMERA.resized(128, 128)
    T_true, T_init = tube_poses(2)
    rgb = depth_as_rgb(tube_depth(T_true, cam))
    with torch.no_grad():
        it = net.iterate(cpu_encoder, rgb, T_init, tube_depth, cam, steps=3)
    assert torch.all(it.deltas == 0)
    for T in it.poses:
        assert torch.equal(T, T_init)


@pytest.mark.parametrize("depth_source", ["warp", "render"])
def test_iterate_shapes_and_render_calls(cpu_encoder, depth_source):
    net = cpu_net(depth_source=depth_source)
    cam = DEFAULT_CAMERA.resized(128, 128)
    T_true, T_init = tube_poses(2)
    rgb = depth_as_rgb(tube_depth(T_true, cam))
    calls = []

    def render(T, camera):
        calls.append(T.clone())
        assert not T.requires_grad
        return tube_depth(T, camera)

    with torch.no_grad():
        it = net.iterate(cpu_encoder, rgb, T_init, render, cam, steps=3)
    assert isinstance(it, PoseIterations)
    assert it.poses.shape == (3, 2, 4, 4) and it.deltas.shape == (3, 2, 6)
    assert it.confidences.shape == (3, 2, 2) and it.valid_fraction.shape == (3, 2)
    assert torch.equal(it.pose, it.poses[-1])
    assert (it.valid_fraction > 0.9).all()  # small steps: the warped depth still covers the view
    # T_{i+1} = T_i exp(delta_i)
    T = T_init
    for i in range(3):
        T = T @ se3_exp(it.deltas[i])
        assert torch.allclose(it.poses[i], T, atol=1e-5)
    assert len(calls) == (1 if depth_source == "warp" else 3)
    assert torch.equal(calls[0], T_init)
    if depth_source == "render":
        assert torch.equal(calls[1], it.poses[0]) and torch.equal(calls[2], it.poses[1])


def test_pose_is_detached_between_steps(cpu_encoder):
    net = cpu_net()
    cam = DEFAULT_CAMERA.resized(64, 64)
    T_true, T_init = tube_poses(1)
    step_deltas = []  # the tensors each step's update was built from
    net.register_forward_hook(lambda module, args, out: step_deltas.append(out.delta))
    it = net.iterate(cpu_encoder, depth_as_rgb(tube_depth(T_true, cam)), T_init, tube_depth, cam, steps=2)
    assert it.poses.requires_grad and len(step_deltas) == 2
    grads = torch.autograd.grad(it.poses[1].sum(), step_deltas, allow_unused=True)
    # No gradient through the chain of poses (zero, not None: `poses` is one stacked tensor).
    assert grads[0] is None or torch.all(grads[0] == 0)
    assert grads[1] is not None and grads[1].abs().sum() > 0


def test_iterate_accepts_a_depth_renderer(cpu_encoder):
    # An inverted, capped cylinder mesh stands in for an airway; DepthRenderer returns a DepthResult.
    mesh = trimesh.creation.cylinder(radius=TUBE_RADIUS, height=120.0, sections=48)
    mesh.invert()
    renderer = DepthRenderer(mesh)
    cam = DEFAULT_CAMERA.resized(64, 64)
    T_true, T_init = tube_poses(2)
    with torch.no_grad():
        rgb = depth_as_rgb(renderer(T_true, cam).depth)
        it = cpu_net().iterate(cpu_encoder, rgb, T_init, renderer, cam)
    assert it.poses.shape == (3, 2, 4, 4) and torch.isfinite(it.poses).all()


def test_paper_preset_smoke_with_the_vits16_encoder():
    torch.manual_seed(0)
    encoder = BronchoEncoder(EncoderConfig.preset("vits16")).eval()
    net = PoseNet(PoseNetConfig.preset("paper"))
    cam = DEFAULT_CAMERA.resized(224, 224)
    T_true, T_init = tube_poses(1)
    start = time.perf_counter()
    with torch.no_grad():
        it = net.iterate(encoder, depth_as_rgb(tube_depth(T_true, cam)), T_init, tube_depth, cam)
    elapsed = time.perf_counter() - start
    assert it.poses.shape == (3, 1, 4, 4) and torch.isfinite(it.deltas).all()
    assert it.deltas.abs().max() < 0.5
    assert elapsed < 10.0


def test_one_optimiser_step_lowers_the_sequence_loss():
    torch.manual_seed(0)
    encoder = BronchoEncoder(EncoderConfig.preset("cpu")).eval().requires_grad_(False)  # frozen here
    net = cpu_net()
    cam = DEFAULT_CAMERA.resized(64, 64)
    T_true, T_init = tube_poses(4, seed=3)
    d_true = tube_depth(T_true, cam)
    rgb = depth_as_rgb(d_true)

    def loss() -> torch.Tensor:
        it = net.iterate(encoder, rgb, T_init, tube_depth, cam, steps=2)
        d_pred = torch.stack([tube_depth(T, cam) for T in it.poses])
        return pose_sequence_loss(it.poses, T_true, T_init, d_pred, d_true).loss

    opt = torch.optim.Adam(net.parameters(), lr=1e-4)  # the paper's learning rate
    before = loss()
    opt.zero_grad()
    before.backward()
    assert all(torch.isfinite(p.grad).all() for p in net.parameters() if p.grad is not None)
    assert net.delta_head.weight.grad.abs().sum() > 0 and net.log_scale.grad.abs().sum() > 0
    opt.step()
    with torch.no_grad():
        after = loss()
    assert after < 0.95 * before


def test_position_encoding_and_loftr_layer():
    pe = sine_position_encoding(16, 12, 96)
    assert pe.shape == (16 * 12, 96) and pe.abs().max() <= 1.0
    assert torch.cdist(pe, pe).add(torch.eye(16 * 12) * 10).min() > 0.1  # every cell distinct
    layer = LoFTRLayer(32, 4)
    x, src = torch.randn(2, 10, 32), torch.randn(2, 7, 32)
    assert layer(x, src).shape == (2, 10, 32)
    with pytest.raises(ValueError):
        sine_position_encoding(4, 4, 30)


def test_shared_frame_tokens_give_the_same_steps_to_the_bit(cpu_encoder):
    # a loop computes the frame's part of a step once (`frame_tokens`); every step must be what it
    # would be with each step computing it itself (a head without `frame_tokens` gets no sharing)
    from bronchopt.images import depth_to_input, rgb_to_input
    from bronchopt.models.pose_net import iterate_features

    net = cpu_net().eval()
    cam = DEFAULT_CAMERA.resized(128, 128)
    T_true, T_init = tube_poses(2, seed=3)
    with torch.no_grad():
        F_I = cpu_encoder(rgb_to_input(depth_as_rgb(tube_depth(T_true, cam)))).features
        depth = tube_depth(T_init, cam)
        F_d = cpu_encoder(depth_to_input(depth)).features

        class Plain:  # the same network without the shared tokens
            config = net.config

            def __call__(self, F_I, F_d, valid=None):
                return net(F_I, F_d, valid)

        shared = net.iterate_features(F_I, F_d, depth, T_init, cam, steps=3)
        plain = iterate_features(Plain(), F_I, F_d, depth, T_init, cam, steps=3)
        assert torch.equal(shared.poses, plain.poses) and torch.equal(shared.deltas, plain.deltas)
        assert not torch.equal(shared.poses[0], shared.poses[2])  # the steps moved: the check has teeth
        valid = torch.rand(2, 1, 16, 16, generator=torch.Generator().manual_seed(0)) > 0.3
        one = net(F_I, F_d, valid, frame=net.frame_tokens(F_I))
        assert torch.equal(one.delta, net(F_I, F_d, valid).delta)
        with pytest.raises(ValueError, match="frame tokens"):
            net(F_I[:1], F_d[:1], frame=net.frame_tokens(F_I))
