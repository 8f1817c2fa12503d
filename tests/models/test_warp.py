"""Depth-based feature warping: identity, known shifts, magnification, occlusion, gradients, bad input."""

from __future__ import annotations

import math

import pytest
import torch

from bronchopt.geometry.camera import DEFAULT_CAMERA
from bronchopt.geometry.se3 import look_along, se3_exp
from bronchopt.models.warp import WarpConfig, pixel_to_grid, pool_depth, relative_pose, warp_features
from bronchopt.config import from_dict

torch.set_num_threads(1)

CAMERA = DEFAULT_CAMERA.resized(128, 128)
H_F = W_F = 16  # a patch-8 feature grid
FEAT_CAM = CAMERA.resized(W_F, H_F)


def plane_depth(z: float, B: int = 2) -> torch.Tensor:
    return torch.full((B, CAMERA.height, CAMERA.width), z)


def translation(x: float = 0.0, y: float = 0.0, z: float = 0.0) -> torch.Tensor:
    T = torch.eye(4)
    T[:3, 3] = torch.tensor([x, y, z])
    return T


def test_identity_pose_is_the_identity_warp():
    torch.manual_seed(0)
    features = torch.randn(2, 7, H_F, W_F)
    depth = 5.0 + 30.0 * torch.rand(2, CAMERA.height, CAMERA.width)  # rough, as a real depth map
    for s in (1, 2, 4):
        out = warp_features(features, depth, torch.eye(4), CAMERA, WarpConfig(supersample=s))
        assert out.features.shape == features.shape
        assert out.valid.shape == (2, 1, H_F, W_F) and out.valid.all()
        assert torch.allclose(out.features, features, atol=1e-5, rtol=0)
        assert torch.equal(out.coords, FEAT_CAM.pixel_grid().expand(2, -1, -1, -1))


def test_identity_keeps_cells_without_depth_invalid():
    features = torch.randn(1, 3, H_F, W_F)
    depth = plane_depth(20.0, B=1).clone()
    depth[:, :, :40] = 0.0  # the left 5 feature columns see no surface
    out = warp_features(features, depth, torch.eye(4), CAMERA)
    assert not out.valid[0, 0, :, :5].any() and out.valid[0, 0, :, 5:].all()
    assert (out.features[..., :5] == 0).all()
    assert torch.allclose(out.features[..., 5:], features[..., 5:], atol=1e-5)


@pytest.mark.parametrize("axis", ["x", "y"])
def test_sideways_translation_shifts_features_by_whole_cells(axis):
    # A target camera moved by +t along x sees a plane at depth Z shifted left by fx' t / Z cells.
    Z, shift = 20.0, 2
    torch.manual_seed(1)
    features = torch.randn(2, 5, H_F, W_F)
    if axis == "x":
        T = translation(x=shift * Z / FEAT_CAM.fx)
    else:
        T = translation(y=shift * Z / FEAT_CAM.fy)
    out = warp_features(features, plane_depth(Z), T, CAMERA)
    if axis == "x":
        assert torch.allclose(out.features[..., :-shift], features[..., shift:], atol=1e-4)
        assert out.valid[..., :-shift].all() and not out.valid[..., -shift:].any()
    else:
        assert torch.allclose(out.features[..., :-shift, :], features[..., shift:, :], atol=1e-4)
        assert out.valid[..., :-shift, :].all() and not out.valid[..., -shift:, :].any()


def test_batched_poses_warp_each_item_by_its_own():
    Z = 20.0
    features = torch.randn(2, 4, H_F, W_F)
    T = torch.stack([torch.eye(4), translation(x=Z / FEAT_CAM.fx)])
    out = warp_features(features, plane_depth(Z), T, CAMERA)
    assert torch.allclose(out.features[0], features[0], atol=1e-5)
    assert torch.allclose(out.features[1, :, :, :-1], features[1, :, :, 1:], atol=1e-4)


def test_moving_forward_magnifies_about_the_principal_point():
    # Halving the distance to a fronto-parallel plane doubles the image: the target cell u samples the
    # source at c + (u - c) / 2, and cells that map outside the source are invalid.
    Z = 20.0
    features = torch.randn(1, 3, H_F, W_F)
    out = warp_features(features, plane_depth(Z, B=1), translation(z=Z / 2), CAMERA)
    c = torch.tensor([FEAT_CAM.cx, FEAT_CAM.cy])
    expected = c + (FEAT_CAM.pixel_grid() - c) / 2
    inner = out.valid[0, 0]
    assert inner.float().mean() > 0.9  # about 4 points per target cell at s = 2: no holes
    assert (out.coords[0][inner] - expected[inner]).abs().max() < 0.3
    assert out.coverage[0, 0][inner].mean() == pytest.approx(0.25, abs=0.05)


def test_a_near_surface_hides_a_far_one():
    # A near square (10 mm) in front of a far wall (40 mm); the camera moves so that the square shifts by
    # 4 cells and the wall by 1: where they land together, the square's features must win.
    depth = torch.full((1, CAMERA.height, CAMERA.width), 40.0)
    depth[:, 48:80, 48:80] = 10.0  # feature cells 6..9 in both axes
    features = torch.zeros(1, 1, H_F, W_F)
    features[..., 6:10, 6:10] = 1.0
    out = warp_features(features, depth, translation(x=4 * 10.0 / FEAT_CAM.fx), CAMERA)
    landed = out.features[0, 0, 7:9, 2:6]  # the square's interior, 4 cells to the left
    assert (landed > 0.9).all()
    assert out.features[0, 0, 7:9, 11:14].abs().max() < 0.1  # the wall beyond the square's old place


def test_rotation_about_the_optical_axis_rotates_sampling_coordinates():
    features = torch.randn(1, 2, H_F, W_F)
    xi = torch.tensor([0.0, 0.0, 0.0, 0.0, 0.0, math.pi / 2])
    out = warp_features(features, plane_depth(20.0, B=1), se3_exp(xi), CAMERA)
    # A camera rolled by +90 deg about +z sees the image point at camera (x, y) at (y, -x).
    c = torch.tensor([FEAT_CAM.cx, FEAT_CAM.cy])
    uv = FEAT_CAM.pixel_grid() - c
    expected = c + torch.stack([-uv[..., 1], uv[..., 0]], dim=-1)
    valid = out.valid[0, 0]
    assert valid.float().mean() > 0.7
    # Away from the borders the splatted inverse flow is exact to a few hundredths of a cell; a border
    # cell, reached from one side only, is off by up to half a cell (the warp's first-order averaging).
    inner = valid.clone()
    inner[[0, -1], :] = inner[:, [0, -1]] = False
    inner &= ((expected >= 1) & (expected <= W_F - 2)).all(-1)
    assert inner.sum() > 100
    assert (out.coords[0][inner] - expected[inner]).abs().max() < 0.05
    assert (out.coords[0][valid] - expected[valid]).abs().max() < 0.5


def test_low_precision_features_keep_float32_geometry():
    features = torch.randn(1, 4, H_F, W_F)
    T = translation(x=2 * 20.0 / FEAT_CAM.fx)
    out = warp_features(features.to(torch.bfloat16), plane_depth(20.0, B=1), T, CAMERA)
    assert out.features.dtype == torch.bfloat16 and out.coords.dtype == torch.float32
    assert torch.allclose(out.coords[0, :, :-2, 0], FEAT_CAM.pixel_grid()[:, :-2, 0] + 2, atol=1e-4)


def test_relative_pose_of_world_poses():
    T_src = look_along(torch.tensor([1.0, 2.0, 3.0]), torch.tensor([0.2, -0.1, 1.0]), roll=0.3)
    T_rel = se3_exp(torch.tensor([0.5, -0.2, 1.0, 0.05, -0.02, 0.1]))
    assert torch.allclose(relative_pose(T_src, T_src @ T_rel), T_rel, atol=1e-5)


def test_gradients_reach_features_and_pose():
    torch.manual_seed(2)
    features = torch.randn(1, 3, H_F, W_F, dtype=torch.float64, requires_grad=True)
    xi = torch.tensor([0.3, -0.2, 0.5, 0.01, -0.02, 0.03], dtype=torch.float64, requires_grad=True)
    depth = 15.0 + 10.0 * torch.rand(1, CAMERA.height, CAMERA.width, dtype=torch.float64)
    out = warp_features(features, depth, se3_exp(xi), CAMERA)
    (out.features ** 2).sum().backward()
    assert torch.isfinite(features.grad).all() and features.grad.abs().sum() > 0
    assert torch.isfinite(xi.grad).all() and xi.grad.abs().sum() > 0


def test_pixel_to_grid_maps_pixel_centres_and_edges():
    uv = torch.tensor([[0.0, 0.0], [15.0, 7.0], [-0.5, -0.5]])
    g = pixel_to_grid(uv, 16, 8)
    assert torch.allclose(g, torch.tensor([[-15 / 16, -7 / 8], [15 / 16, 7 / 8], [-1.0, -1.0]]))


def test_pool_depth_averages_valid_pixels_only():
    depth = torch.tensor([[[2.0, 0.0, 0.0, 0.0], [4.0, 0.0, 0.0, 0.0]]])  # (1, 2, 4)
    d, v = pool_depth(depth, 1, 2)
    assert torch.equal(v, torch.tensor([[[True, False]]]))
    assert torch.allclose(d, torch.tensor([[[3.0, 0.0]]]))


def test_bad_inputs_raise():
    f = torch.randn(2, 3, H_F, W_F)
    with pytest.raises(ValueError, match="depth"):
        warp_features(f, torch.ones(2, 64, 64), torch.eye(4), CAMERA)
    with pytest.raises(ValueError, match="T_src_tgt"):
        warp_features(f, plane_depth(10.0), torch.eye(4).expand(3, 4, 4), CAMERA)
    with pytest.raises(ValueError, match="features"):
        warp_features(f[0], plane_depth(10.0), torch.eye(4), CAMERA)
    with pytest.raises(ValueError):
        WarpConfig(supersample=0)
    with pytest.raises(ValueError, match="unknown"):
        from_dict(WarpConfig, {"supersampling": 2})
