import math

import pytest
import torch

from bronchopt.geometry.camera import DEFAULT_CAMERA, Camera, backproject, project

F64 = torch.float64


def test_default_camera_matches_design():
    cam = DEFAULT_CAMERA
    values = (cam.width, cam.height, cam.fx, cam.fy, cam.cx, cam.cy)
    assert values == (200, 200, 110.21, 110.31, 100.58, 103.69)
    assert math.degrees(cam.fov_x) == pytest.approx(84.4, abs=0.5)
    torch.testing.assert_close(
        cam.K, torch.tensor([[110.21, 0.0, 100.58], [0.0, 110.31, 103.69], [0.0, 0.0, 1.0]], dtype=F64)
    )


def test_project_backproject_round_trip():
    g = torch.Generator().manual_seed(0)
    uv = torch.rand(4, 50, 2, generator=g, dtype=F64) * 200.0
    depth = 1.0 + 50.0 * torch.rand(4, 50, generator=g, dtype=F64)
    points = backproject(uv, depth, DEFAULT_CAMERA)
    assert points.shape == (4, 50, 3)
    torch.testing.assert_close(points[..., 2], depth)  # z-depth, not ray length
    torch.testing.assert_close(project(points, DEFAULT_CAMERA), uv)
    again = backproject(project(points, DEFAULT_CAMERA), points[..., 2], DEFAULT_CAMERA)
    torch.testing.assert_close(again, points)


def test_principal_point_is_on_the_optical_axis():
    cam = DEFAULT_CAMERA
    p = torch.tensor([0.0, 0.0, 7.0], dtype=F64)
    torch.testing.assert_close(project(p, cam), torch.tensor([cam.cx, cam.cy], dtype=F64))
    # +x right, +y down in the image.
    u, v = project(torch.tensor([1.0, 2.0, 10.0], dtype=F64), cam)
    assert u > cam.cx and v > cam.cy


def test_scaled_follows_pixel_centre_rule():
    cam = DEFAULT_CAMERA.scaled(0.5)
    assert (cam.width, cam.height) == (100, 100)
    assert cam.fx == pytest.approx(0.5 * 110.21) and cam.fy == pytest.approx(0.5 * 110.31)
    assert cam.cx == pytest.approx(0.5 * (100.58 + 0.5) - 0.5)
    assert cam.cy == pytest.approx(0.5 * (103.69 + 0.5) - 0.5)


def test_resized_maps_pixels_by_the_same_rule():
    # A 3-D point lands at u' = s (u + 0.5) - 0.5 in the resized image, per axis.
    cam = DEFAULT_CAMERA
    small = cam.resized(64, 48)
    sx, sy = 64 / 200, 48 / 200
    point = torch.tensor([3.0, -2.0, 25.0], dtype=F64)
    u, v = project(point, cam)
    u2, v2 = project(point, small)
    assert u2.item() == pytest.approx(sx * (u.item() + 0.5) - 0.5)
    assert v2.item() == pytest.approx(sy * (v.item() + 0.5) - 0.5)
    # The image corners (pixel edges at -0.5 and W - 0.5) map onto each other.
    assert small.fx * (-0.5 - cam.cx) / cam.fx == pytest.approx(-0.5 - small.cx)


def test_ray_directions_have_unit_z_and_hit_their_pixels():
    cam = Camera(width=8, height=6, fx=5.0, fy=6.0, cx=3.2, cy=2.9)
    rays = cam.ray_directions(dtype=F64)
    assert rays.shape == (6, 8, 3)
    assert (rays[..., 2] == 1.0).all()
    torch.testing.assert_close(project(rays, cam), cam.pixel_grid(dtype=F64))
    assert cam.ray_directions().dtype == torch.float32


def test_camera_validation_and_dict_round_trip():
    with pytest.raises(ValueError):
        Camera(width=0, height=10, fx=1.0, fy=1.0, cx=0.0, cy=0.0)
    with pytest.raises(ValueError):
        Camera(width=10, height=10, fx=-1.0, fy=1.0, cx=0.0, cy=0.0)
    assert Camera.from_dict(DEFAULT_CAMERA.to_dict()) == DEFAULT_CAMERA
