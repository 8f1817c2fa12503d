"""Per-vertex shading (`Shader`): barycentric interpolation, smooth normals, agreement with the exact shade."""

import numpy as np
import torch
import trimesh

from bronchopt.geometry.camera import DEFAULT_CAMERA
from bronchopt.geometry.se3 import look_along
from bronchopt.render.appearance import AppearanceConfig, Shader, shade
from bronchopt.render.raycast import Raycaster

CAMERA = DEFAULT_CAMERA.resized(64, 64)


def _sphere_inside() -> Raycaster:
    mesh = trimesh.creation.icosphere(subdivisions=4, radius=20.0)
    mesh.invert()  # normals into the cavity
    return Raycaster.from_mesh(mesh)


def _pose() -> torch.Tensor:
    return look_along(torch.tensor([3.0, -2.0, 1.0], dtype=torch.float64),
                      torch.tensor([0.3, 0.2, 1.0], dtype=torch.float64), roll=0.4)


def test_interpolating_vertex_positions_gives_the_hit_points():
    rc = _sphere_inside()
    T = _pose()
    hits = rc.cast(T, CAMERA)
    assert hits.valid.all()
    assert torch.allclose(hits.bary.sum(-1), torch.ones(1, 64, 64), atol=1e-5)
    assert (hits.bary >= -1e-5).all()
    interpolated = hits.interpolate(torch.as_tensor(rc.vertices, dtype=torch.float32))
    assert (interpolated - hits.points_world(T, CAMERA)).norm(dim=-1).max() < 1e-3


def test_vertex_normals_point_into_the_lumen_and_are_smooth():
    rc = _sphere_inside()
    n = rc.vertex_normals
    np.testing.assert_allclose(np.linalg.norm(n, axis=1), 1.0, atol=1e-5)
    # Inside a sphere the inward normal is -p/|p| exactly; face normals only approximate it.
    expected = -rc.vertices / np.linalg.norm(rc.vertices, axis=1, keepdims=True)
    assert (n * expected).sum(1).min() > 0.999
    hits = rc.cast(_pose(), CAMERA)
    smooth = torch.nn.functional.normalize(hits.interpolate(torch.as_tensor(n)), dim=-1)
    p = hits.points_world(_pose(), CAMERA)
    radial = -torch.nn.functional.normalize(p, dim=-1)
    smooth_err = 1 - (smooth * radial).sum(-1)
    facet_err = 1 - (hits.normal_world * radial).sum(-1)
    assert smooth_err.mean() < 0.2 * facet_err.mean()  # smoother than the facets


def test_shader_matches_the_exact_per_pixel_shade():
    rc = _sphere_inside()
    config = AppearanceConfig(noise_sigma=0.0, texture_scale_mm=6.0)
    T = _pose()
    hits = rc.cast(T, CAMERA)
    fast = Shader(rc, config)(hits, T, CAMERA)
    exact = shade(hits, T, CAMERA, config)
    assert fast.shape == exact.shape == (1, 3, 64, 64)
    assert (fast - exact).abs().mean() < 0.02
    # Same seed, same image.
    assert torch.equal(Shader(rc, config)(hits, T, CAMERA, seed=3), Shader(rc, config)(hits, T, CAMERA, seed=3))
