"""Shared fixtures: paths to ../shared data, and small synthetic airways."""

from __future__ import annotations

from pathlib import Path

import nibabel as nib
import numpy as np
import pytest

REPO = Path(__file__).resolve().parents[1]
SHARED = REPO.parent / "shared"
ATM_PATH = SHARED / "data" / "airways" / "ATM_001_0000.nii.gz"
ATM_SPACING = (0.5, 0.8203125, 0.8203125)


@pytest.fixture(scope="session")
def atm_path() -> Path:
    if not ATM_PATH.is_file():
        pytest.skip(f"the real airway case is not available ({ATM_PATH} is missing; CI provides ../shared)")
    return ATM_PATH


@pytest.fixture(scope="session")
def atm_prepared(atm_path, tmp_path_factory):
    """ATM_001 prepared once per session with the spacing override: (case dir, case.json info, log lines)."""
    from bronchopt.case import prepare_case

    out = tmp_path_factory.mktemp("atm") / "ATM_001"
    logs: list[str] = []
    info = prepare_case(atm_path, out, spacing=ATM_SPACING, log=logs.append)
    return out, info, logs


def write_nifti(path: Path, data: np.ndarray, affine: np.ndarray | None = None) -> Path:
    img = nib.Nifti1Image(data, np.eye(4) if affine is None else affine)
    nib.save(img, str(path))
    return path


def y_tube_mask(spacing: float = 0.5) -> tuple[np.ndarray, np.ndarray]:
    """A trachea (r = 8 mm, 60 mm long, along -z) splitting into two bronchi (r = 5 mm), as a mask and
    its affine (isotropic `spacing` mm, origin at the volume corner)."""
    ext = np.array([60.0, 40.0, 110.0])
    shape = np.ceil(ext / spacing).astype(int)
    ijk = np.stack(np.meshgrid(*[np.arange(s) for s in shape], indexing="ij"), axis=-1).reshape(-1, 3)
    p = ijk * spacing
    top, carina = np.array([30.0, 20.0, 105.0]), np.array([30.0, 20.0, 45.0])
    ends = [np.array([8.0, 20.0, 8.0]), np.array([52.0, 20.0, 8.0])]
    d = _seg_dist(p, top, carina) - 8.0
    for e in ends:
        d = np.minimum(d, _seg_dist(p, carina, e) - 5.0)
    mask = (d < 0).reshape(shape)
    affine = np.diag([spacing, spacing, spacing, 1.0])
    return mask, affine


def _seg_dist(p: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    ab = b - a
    t = np.clip((p - a) @ ab / (ab @ ab), 0.0, 1.0)
    return np.linalg.norm(p - (a + t[:, None] * ab), axis=1)
