"""`RandomizedShader`: deterministic, consistent between views, in range, and every effect does something."""

from dataclasses import replace

import numpy as np
import pytest
import torch
import trimesh

from bronchopt.errors import InputError
from bronchopt.geometry.camera import DEFAULT_CAMERA, project
from bronchopt.geometry.se3 import look_along
from bronchopt.render.appearance import RandomizedShader, Shader, appearance_factory, make_shader
from bronchopt.render.raycast import Raycaster

CAMERA = DEFAULT_CAMERA.resized(64, 64)
F64 = torch.float64


@pytest.fixture(scope="module")
def tube() -> Raycaster:
    mesh = trimesh.creation.cylinder(radius=6.0, height=120.0, sections=96)
    mesh = mesh.subdivide().subdivide()
    mesh.invert()
    return Raycaster.from_mesh(mesh)


@pytest.fixture(scope="module")
def shader(tube) -> RandomizedShader:
    return RandomizedShader(tube)


def _pose(x: float = 0.0, yaw: float = 0.0) -> torch.Tensor:
    return look_along(torch.tensor([x, 1.0, -20.0], dtype=F64),
                      torch.tensor([np.sin(yaw) + 0.2, 0.1, 1.0], dtype=F64), roll=0.3)


def _plain(shader: RandomizedShader):
    """A look with every optional effect off, as the base of the one-effect-at-a-time test."""
    return replace(shader.look(3), blur_sigma_px=0.0, read_noise=0.0, shot_noise=0.0, jpeg_quality=0, fov_radius=0.0,
                   vessel_strength=0.0, spot_strength=0.0, auto_exposure=True, exposure_target=0.7,
                   tone_contrast=0.0, vignetting_strength=0.0, specular_strength=0.0,
                   light_positions_mm=((0.0, 0.0, 0.0),), light_intensities=(1.0,))


def test_shape_range_and_seeds(tube, shader):
    T = _pose()
    hits = tube.cast(T, CAMERA)
    a = shader(hits, T, CAMERA, seed=1, look_seed=5)
    assert a.shape == (1, 3, 64, 64) and a.dtype == torch.float32
    assert a.min() >= 0 and a.max() <= 1 and a.std() > 0.02
    assert torch.equal(a, RandomizedShader(tube)(hits, T, CAMERA, seed=1, look_seed=5))  # a fresh shader agrees
    assert not torch.equal(a, shader(hits, T, CAMERA, seed=1, look_seed=6))  # another look
    assert torch.equal(shader(hits, T, CAMERA, seed=4), shader(hits, T, CAMERA, seed=4, look_seed=4))


def test_looks_vary_widely(tube, shader):
    T = _pose()
    hits = tube.cast(T, CAMERA)
    means = torch.stack([shader(hits, T, CAMERA, seed=0, look_seed=k).mean(dim=(0, 2, 3)) for k in range(24)])
    assert (means.max(0).values - means.min(0).values > 0.2).all()  # each channel's brightness varies


def test_texture_is_fixed_to_the_anatomy(tube, shader):
    """The fields that colour the mucosa agree at the same wall point seen from two poses."""
    T1, T2 = _pose(0.0, 0.0), _pose(1.5, 0.15)
    h1, h2 = tube.cast(T1, CAMERA), tube.cast(T2, CAMERA)
    f1, f2 = h1.interpolate(shader.vertex_fields)[0], h2.interpolate(shader.vertex_fields)[0]
    p1 = h1.points_world(T1, CAMERA)[0].reshape(-1, 3)
    near = (h1.depth[0].reshape(-1) > 0) & (h1.depth[0].reshape(-1) < 12.0)  # the wall, not the far lumen
    # World points of view 1's near-wall pixels, projected into view 2.
    p_cam2 = (p1[near].to(F64) - T2[:3, 3]) @ T2[:3, :3]
    uv = project(p_cam2, CAMERA).round().long()
    ok = (uv[:, 0] >= 0) & (uv[:, 0] < 64) & (uv[:, 1] >= 0) & (uv[:, 1] < 64) & (p_cam2[:, 2] > 0)
    depth2 = h2.depth[0][uv[ok, 1], uv[ok, 0]]
    visible = (depth2 - p_cam2[ok, 2].float()).abs() < 0.03 * depth2
    assert visible.sum() > 50
    a = f1.reshape(-1, 5)[near][ok][visible]
    b = f2[uv[ok, 1], uv[ok, 0]][visible]
    # Rounding to the nearest pixel moves the point by up to half a pixel (~0.1-0.2 mm on the wall).
    assert (a - b).abs().mean() < 0.03
    assert (a - f1.reshape(-1, 5)[torch.randperm(64 * 64)[: len(a)]]).abs().mean() > 0.04  # not trivially equal


EFFECTS = {
    "blur": dict(blur_sigma_px=1.6),
    "noise": dict(read_noise=0.02, shot_noise=0.03),
    "jpeg": dict(jpeg_quality=20),
    "fov mask": dict(fov_radius=0.8),
    "vignetting": dict(vignetting_strength=1.0),
    "vessels": dict(vessel_strength=0.9, vessel_width=0.08),
    "spots": dict(spot_strength=1.0, spot_threshold=0.6),
    "specular": dict(specular_strength=0.8, shininess=10.0),
    "over-exposure": dict(exposure_target=1.3),
    "fixed exposure": dict(auto_exposure=False, exposure_gain=1.5),
    "gamma": dict(gamma=1.6),
    "tone curve": dict(tone_contrast=0.8),
    "colour balance": dict(white_balance=(1.2, 0.9, 0.8)),
    "three lights": dict(light_positions_mm=((1.5, 0.0, 0.0), (-0.7, 1.3, 0.0), (-0.7, -1.3, 0.0)),
                         light_intensities=(1.0, 0.5, 0.8)),
    "falloff": dict(falloff_power=1.4, reference_distance_mm=8.0, auto_exposure=False, exposure_gain=1.0),
    "texture contrast": dict(texture_contrast=4.0, texture_strength=0.9),
    "texture scale": dict(texture_fine=1.0),
    "mucosa colour": dict(mucosa_rgb=(0.9, 0.5, 0.4)),
    "wrap": dict(wrap=0.3, light_positions_mm=((1.6, 0.0, 0.3),)),
}


@pytest.mark.parametrize("name", sorted(EFFECTS))
def test_each_effect_changes_the_image(tube, shader, name):
    T = _pose()
    hits = tube.cast(T, CAMERA)
    base = _plain(shader)
    a = shader.render(hits, T, CAMERA, base, seed=2)
    b = shader.render(hits, T, CAMERA, replace(base, **EFFECTS[name]), seed=2)
    assert (a - b).abs().mean() > 1e-3, name


def test_misses_are_black_and_the_mask_is_outside_the_circle(tube, shader):
    T = _pose()
    hits = tube.cast(T, CAMERA)
    look = replace(_plain(shader), fov_radius=0.8)
    img = shader.render(hits, T, CAMERA, look)
    assert img[0, :, 0, 0].max() == 0 and img[0, :, -1, -1].max() == 0
    open_end = torch.zeros_like(hits.tri_id) - 1  # every ray a miss
    blank = shader.render(replace(hits, tri_id=open_end), T, CAMERA, _plain(shader))
    assert blank.max() == 0


def test_appearance_names(tube, tmp_path):
    assert appearance_factory("default") is Shader and appearance_factory("randomized") is RandomizedShader
    f = tmp_path / "mylook.py"
    f.write_text("from bronchopt.render.appearance import Shader\n\ndef plain(raycaster, config):\n"
                 "    return Shader(raycaster, config)\n")
    assert isinstance(make_shader(tube, appearance=f"{f}:plain"), Shader)
    for bad in ("glossy", f"{f}:nothing", f"{tmp_path}/none.py:plain"):
        with pytest.raises(InputError):
            appearance_factory(bad)
