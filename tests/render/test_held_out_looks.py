"""The held-out looks of benchmarks/looks.py load by path and render valid, seeded images unlike the default."""

from pathlib import Path

import pytest
import torch
import trimesh

from bronchopt.geometry.camera import DEFAULT_CAMERA
from bronchopt.geometry.se3 import look_along
from bronchopt.render.appearance import AppearanceConfig, Shader, make_shader
from bronchopt.render.raycast import Raycaster

LOOKS = Path(__file__).resolve().parents[2] / "benchmarks" / "looks.py"
CAMERA = DEFAULT_CAMERA.resized(64, 64)


@pytest.fixture(scope="module")
def tube() -> Raycaster:
    mesh = trimesh.creation.cylinder(radius=6.0, height=120.0, sections=96).subdivide().subdivide()
    mesh.invert()
    return Raycaster.from_mesh(mesh)


@pytest.mark.parametrize("name", ["two_led", "fiberscope"])
def test_held_out_look(tube, name):
    T = look_along(torch.tensor([0.5, 1.0, -20.0], dtype=torch.float64),
                   torch.tensor([0.2, 0.1, 1.0], dtype=torch.float64), roll=0.3)
    hits = tube.cast(T, CAMERA)
    shader = make_shader(tube, AppearanceConfig(), f"{LOOKS}:{name}")
    img = shader(hits, T, CAMERA, seed=3, look_seed=1)
    assert img.shape == (1, 3, 64, 64) and img.min() >= 0 and img.max() <= 1 and img.std() > 0.02
    assert torch.equal(img, shader(hits, T, CAMERA, seed=3, look_seed=2))  # one fixed style
    assert not torch.equal(img, shader(hits, T, CAMERA, seed=4))  # the noise is seeded
    default = Shader(tube)(hits, T, CAMERA, seed=3)
    assert (img - default).abs().mean() > 0.05
