"""Shared fixtures of the dataset tests: a small prepared phantom case and one benchmark dataset of it."""

from __future__ import annotations

from pathlib import Path

import pytest

from bronchopt.geometry.camera import DEFAULT_CAMERA

# The settings of the shared benchmark dataset; tests that compare bytes against it reuse them.
BENCH_SETTINGS = dict(mode="benchmark", seed=3, camera=DEFAULT_CAMERA.resized(128, 128), progress=False)


@pytest.fixture(scope="session")
def phantom_case(tmp_path_factory) -> Path:
    """A prepared 3-generation phantom at 0.8 mm (about 450 mm of centerline, ~1.5 s to build)."""
    from bronchopt.anatomy.phantom import PhantomConfig, generate_phantom, write_phantom
    from bronchopt.case import prepare_case

    root = tmp_path_factory.mktemp("phantom")
    nifti, _ = write_phantom(generate_phantom(0, PhantomConfig(generations=3, voxel_size_mm=0.8)), root / "ph.nii.gz")
    case = root / "ph3"
    prepare_case(nifti, case, log=lambda _: None)
    return case


@pytest.fixture(scope="session")
def bench_root(phantom_case, tmp_path_factory) -> Path:
    """A benchmark dataset of the phantom (every 5 mm, 128 x 128), written by two workers."""
    from bronchopt.dataset.writer import make_dataset

    root = tmp_path_factory.mktemp("bench") / "ds"
    make_dataset([phantom_case], root, workers=2, **BENCH_SETTINGS)
    return root


def tree_bytes(root: Path) -> dict[str, bytes]:
    """Every file under `root` by relative path, with its content."""
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}
