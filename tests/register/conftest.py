"""A small prepared phantom and helpers shared by the refiner and method tests."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from bronchopt.anatomy.phantom import PhantomConfig, generate_phantom, write_phantom
from bronchopt.case import load_case, prepare_case
from bronchopt.geometry.camera import DEFAULT_CAMERA
from bronchopt.geometry.se3 import look_along
from bronchopt.render.diff import DepthRenderer
from bronchopt.render.raycast import Raycaster


@pytest.fixture(scope="session")
def small_case_dir(tmp_path_factory):
    root = tmp_path_factory.mktemp("refiner_phantom")
    phantom = generate_phantom(3, PhantomConfig(generations=3, voxel_size_mm=0.8))
    nifti, _ = write_phantom(phantom, root / "airway.nii.gz")
    prepare_case(nifti, root / "phantom3", log=lambda *a, **k: None)
    return root / "phantom3"


@pytest.fixture(scope="session")
def small_case(small_case_dir):
    return load_case(small_case_dir)


@pytest.fixture(scope="session")
def renderer(small_case):
    return DepthRenderer(Raycaster.from_mesh(small_case.mesh))


@pytest.fixture(scope="session")
def camera():
    return DEFAULT_CAMERA.resized(100, 100)


def centerline_poses(case, n: int = 4, seed: int = 0) -> list[np.ndarray]:
    """`n` poses on the centerlines of branches of generation <= 2, looking distally, random roll."""
    rng = np.random.default_rng(seed)
    branches = [b for b in case.tree.branches if b.generation <= 2 and len(b.points) >= 12]
    poses = []
    for k in range(n):
        b = branches[k % len(branches)]
        i = int(rng.integers(3, len(b.points) - 6))
        p, q = b.points[i], b.points[i + 3]
        T = look_along(torch.tensor(p), torch.tensor(q - p), roll=float(rng.uniform(-np.pi, np.pi)))
        poses.append(T.numpy())
    return poses


def true_depth(renderer, T: np.ndarray, camera) -> np.ndarray:
    return renderer.raycaster.cast(T, camera).depth[0].numpy()
