"""A tiny phantom benchmark for the fault tests (built once per test process), and damage helpers.

Prefixed `ds_` where it could meet the prepare/anatomy fault tests' names."""

from __future__ import annotations

import shutil
from pathlib import Path

from bronchopt.geometry.camera import DEFAULT_CAMERA

DS_PAIRS = 20
DS_CAMERA = DEFAULT_CAMERA.resized(64, 64)
_BUILT: dict[str, Path] = {}


def ds_build(tmp_path_factory) -> dict[str, Path]:
    """{"case": prepared 3-generation phantom, "bench": its 20-pair 64 x 64 benchmark}."""
    if not _BUILT:
        from bronchopt.anatomy.phantom import PhantomConfig, generate_phantom, write_phantom
        from bronchopt.case import prepare_case
        from bronchopt.dataset.writer import make_dataset

        root = tmp_path_factory.mktemp("ds_tiny")
        nifti, _ = write_phantom(generate_phantom(2, PhantomConfig(generations=3, voxel_size_mm=0.8)),
                                 root / "ph.nii.gz")
        prepare_case(nifti, root / "ph3", log=lambda _: None)
        make_dataset([root / "ph3"], root / "bench", mode="benchmark", seed=4, camera=DS_CAMERA, workers=1,
                     progress=False, pairs_per_case=DS_PAIRS)
        _BUILT.update(case=root / "ph3", bench=root / "bench", nifti=nifti)
    return dict(_BUILT)


def ds_linked_copy(src: Path, dst: Path) -> Path:
    """A copy of a folder made of hard links (fast); damage files only through `ds_replace`."""
    shutil.copytree(src, dst, copy_function=lambda a, b: Path(b).hardlink_to(a))
    return dst


def ds_replace(path: Path, data: bytes) -> None:
    """Give `path` new content without touching the inode it may share with the original."""
    path.unlink()
    path.write_bytes(data)


def ds_case_dir(bench: Path) -> Path:
    return next(p for p in sorted(bench.iterdir()) if p.is_dir() and not p.name.startswith("."))
