"""Synthetic bronchoscope RGB: range, seeds, texture fixed to the anatomy, inverse-square light, vignetting."""

import math
from dataclasses import replace

import numpy as np
import pytest
import torch
import trimesh

from bronchopt.geometry.camera import DEFAULT_CAMERA
from bronchopt.geometry.se3 import look_along, so3_exp
from bronchopt.render.appearance import AppearanceConfig, shade
from bronchopt.render.raycast import Raycaster

F64 = torch.float64
CAMERA = DEFAULT_CAMERA.resized(64, 64)
Z_AXIS = torch.tensor([0.0, 0.0, 1.0], dtype=F64)
# Only the diffuse term, linear output, no noise: pixel values are I * falloff * albedo * cos(incidence).
LINEAR = AppearanceConfig(
    light_intensity=0.4, specular_strength=0.0, vignetting_strength=0.0, noise_sigma=0.0, gamma=1.0,
    auto_exposure=False,
)


@pytest.fixture(scope="module")
def tube() -> Raycaster:
    mesh = trimesh.creation.cylinder(radius=5.0, height=200.0, sections=64)
    mesh.invert()
    return Raycaster.from_mesh(mesh)


@pytest.fixture(scope="module")
def wall() -> Raycaster:
    """The plane z = 0 (1 m square), its normal towards -z where the cameras are."""
    vertices = np.array([[-500.0, -500.0, 0.0], [500.0, -500.0, 0.0], [500.0, 500.0, 0.0], [-500.0, 500.0, 0.0]])
    rc = Raycaster(vertices, np.array([[0, 2, 1], [0, 3, 2]]))
    assert (rc.face_normals[:, 2] < 0).all()
    return rc


def head_on(distance: float) -> torch.Tensor:
    """Camera `distance` mm in front of the wall, optical axis along its normal."""
    return look_along(torch.tensor([0.0, 0.0, -distance], dtype=F64), Z_AXIS)


def in_tube(z: float = -60.0, roll: float = 0.2) -> torch.Tensor:
    return look_along(torch.tensor([0.0, 0.0, z], dtype=F64), Z_AXIS, roll=roll)


def render(rc: Raycaster, T: torch.Tensor, config: AppearanceConfig = AppearanceConfig(), seed: int = 0):
    return shade(rc.cast(T, CAMERA), T, CAMERA, config, seed=seed)


def test_shape_dtype_and_range(tube):
    T = torch.stack([in_tube(), in_tube(z=20.0, roll=2.0)])
    image = render(tube, T)
    assert image.shape == (2, 3, 64, 64) and image.dtype == torch.float32
    assert image.min() >= 0.0 and image.max() <= 1.0
    assert image.mean() > 0.05, "a lit tube is not black"
    # Mucosa is red: the red channel dominates on average.
    assert (image[:, 0].mean() > image[:, 1].mean()) and (image[:, 0].mean() > image[:, 2].mean())


def test_misses_are_black_without_noise(wall):
    T = look_along(torch.tensor([0.0, 0.0, -10.0], dtype=F64), -Z_AXIS)  # looking away from the wall
    image = render(wall, T, replace(AppearanceConfig(), noise_sigma=0.0))
    assert torch.equal(image, torch.zeros_like(image))


def test_same_seed_same_image_other_seed_other_noise(tube):
    T = in_tube()
    a, b, c = render(tube, T, seed=3), render(tube, T, seed=3), render(tube, T, seed=4)
    assert torch.equal(a, b)
    assert not torch.equal(a, c)
    # The seeds differ by sensor noise only: about sqrt(2) sigma where nothing clips.
    sigma = AppearanceConfig().noise_sigma
    inner = (a > 0.05) & (a < 0.95) & (c > 0.05) & (c < 0.95)
    assert (a - c)[inner].std().item() == pytest.approx(math.sqrt(2) * sigma, rel=0.2)
    # Without noise the seed changes nothing: the texture belongs to the anatomy, not the frame.
    quiet = replace(AppearanceConfig(), noise_sigma=0.0)
    assert torch.equal(render(tube, T, quiet, seed=3), render(tube, T, quiet, seed=4))


def chromaticity(image: torch.Tensor, v: int, u: int) -> torch.Tensor:
    """rgb / (r + g + b) of one pixel of a (1, 3, H, W) image: independent of light and geometry."""
    rgb = image[0, :, v, u].to(F64)
    return rgb / rgb.sum()


def pose_seeing(
    point: torch.Tensor, centre: torch.Tensor, pixel: tuple[int, int], R_start: torch.Tensor
) -> torch.Tensor:
    """A pose at `centre` whose `pixel` (u, v) ray passes through the world `point`: `R_start` turned
    by the smallest rotation taking that pixel's ray onto the direction of the point."""
    u, v = pixel
    d = CAMERA.ray_directions(dtype=F64)[v, u]
    a = R_start @ (d / d.norm())
    b = (point - centre) / (point - centre).norm()
    axis = torch.linalg.cross(a, b, dim=-1)
    angle = torch.atan2(axis.norm(), a @ b)
    R = so3_exp(axis / axis.norm() * angle) @ R_start
    T = torch.eye(4, dtype=F64)
    T[:3, :3], T[:3, 3] = R, centre
    return T


@pytest.mark.parametrize(
    "p, q, shift",
    [
        ((12, 20), (40, 30), (1.5, -1.0, 4.0)),
        ((50, 50), (8, 33), (-2.0, 0.5, -6.0)),
        ((30, 5), (30, 58), (0.5, 2.0, 9.0)),
    ],
)
def test_texture_is_fixed_to_the_anatomy(tube, p, q, shift):
    """A world point seen at pixel p from pose A and at another pixel q from pose B has one colour."""
    T_a = in_tube()
    hits_a = tube.cast(T_a, CAMERA)
    point = hits_a.points_world(T_a, CAMERA)[0, p[1], p[0]].to(F64)
    T_b = pose_seeing(point, T_a[:3, 3] + torch.tensor(shift, dtype=F64), q, T_a[:3, :3])
    hits_b = tube.cast(T_b, CAMERA)
    assert torch.allclose(hits_b.points_world(T_b, CAMERA)[0, q[1], q[0]].to(F64), point, atol=1e-3)
    dim = replace(LINEAR, light_intensity=0.1)
    image_a, image_b = shade(hits_a, T_a, CAMERA, dim), shade(hits_b, T_b, CAMERA, dim)
    for image, (u, v) in ((image_a, p), (image_a, q), (image_b, q)):
        pixel = image[0, :, v, u]
        assert (pixel > 0.0).all() and (pixel < 1.0).all(), "no clipping, so channel ratios are the albedo's"
    same_point = chromaticity(image_a, p[1], p[0]) - chromaticity(image_b, q[1], q[0])
    assert same_point.abs().max() < 1e-4
    # Control: pixel q of pose A sees another part of the wall, whose colour differs — a texture in
    # screen space would pass the check above only if it gave A[q] the colour of B[q].
    other = chromaticity(image_a, q[1], q[0]) - chromaticity(image_b, q[1], q[0])
    assert other.abs().max() > 1e-3


def test_closer_walls_are_brighter_by_the_inverse_square(wall):
    no_texture = replace(LINEAR, texture_strength=0.0, falloff_epsilon_mm=0.0)
    v, u = round(CAMERA.cy), round(CAMERA.cx)
    near = render(wall, head_on(10.0), no_texture)[0, :, v, u]
    far = render(wall, head_on(20.0), no_texture)[0, :, v, u]
    assert near.max() < 1.0
    # Same pixel, same ray direction and incidence: only the distance changes, by a factor 2.
    torch.testing.assert_close(near / far, torch.full((3,), 4.0), rtol=1e-4, atol=0)
    # With the default display settings (fixed exposure) brightness still falls monotonically with distance.
    default = replace(AppearanceConfig(), noise_sigma=0.0, auto_exposure=False)
    values = [render(wall, head_on(d), default)[0, :, v, u].mean().item() for d in (8.0, 12.0, 16.0, 24.0, 40.0)]
    assert all(a > b for a, b in zip(values, values[1:]))


def test_vignetting_darkens_the_corners_of_a_flat_wall(wall):
    flat = replace(LINEAR, texture_strength=0.0)
    T = head_on(12.0)
    plain = render(wall, T, flat)
    vignetted = render(wall, T, replace(flat, vignetting_strength=0.7))
    cos_theta = 1.0 / torch.linalg.vector_norm(CAMERA.ray_directions(), dim=-1)
    expected = 1.0 - 0.7 * (1.0 - cos_theta**4)
    torch.testing.assert_close(vignetted[0] / plain[0], expected.expand(3, -1, -1), rtol=1e-4, atol=0)
    centre = vignetted[0, :, round(CAMERA.cy), round(CAMERA.cx)].mean()
    corners = vignetted[0, :, [0, 0, -1, -1], [0, -1, 0, -1]].mean(0)
    assert (corners < 0.6 * centre).all()
    # The darkening is the lens's, on top of the falloff: the corner-to-centre ratio drops with it.
    plain_centre = plain[0, :, round(CAMERA.cy), round(CAMERA.cx)].mean()
    assert corners[0] / centre < plain[0, :, 0, 0].mean() / plain_centre


def test_auto_exposure_keeps_a_near_wall_from_saturating(wall):
    config = replace(AppearanceConfig(), noise_sigma=0.0, vignetting_strength=0.0, specular_strength=0.0)
    fixed = replace(config, auto_exposure=False)
    near_fixed = render(wall, head_on(1.0), fixed)
    assert (near_fixed > 0.99).float().mean() > 0.5  # without it the wall is blown out
    for distance in (1.0, 12.0, 40.0):
        image = render(wall, head_on(distance), config)
        linear = image.pow(config.gamma).amax(1).flatten()
        metered = linear.kthvalue(round(0.95 * linear.numel())).values
        if distance < 30:  # far walls are too dark for the highest gain; they are only kept unsaturated
            assert abs(metered.item() - config.exposure_target) < 0.05
        assert (image < 0.999).float().mean() > 0.9
