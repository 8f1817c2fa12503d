"""Shared fixtures of the training tests: a tiny train-mode dataset of a small phantom."""

from __future__ import annotations

from pathlib import Path

import pytest

from bronchopt.geometry.camera import DEFAULT_CAMERA


@pytest.fixture(scope="session")
def tiny_depth_data(tmp_path_factory) -> Path:
    """A train-mode dataset of a 3-generation phantom (seed 0, never a training seed of the shipped net):
    24 pairs at 64 x 64, so 48 views."""
    from bronchopt.anatomy.phantom import PhantomConfig, generate_phantom, write_phantom
    from bronchopt.case import prepare_case
    from bronchopt.dataset.writer import make_dataset

    root = tmp_path_factory.mktemp("depth_data")
    nifti, _ = write_phantom(generate_phantom(0, PhantomConfig(generations=3, voxel_size_mm=0.8)), root / "ph.nii.gz")
    case = root / "ph3"
    prepare_case(nifti, case, log=lambda _: None)
    out = root / "ds"
    make_dataset([case], out, mode="train", seed=1, camera=DEFAULT_CAMERA.resized(64, 64), pairs_per_case=24,
                 workers=1, progress=False)
    return out
