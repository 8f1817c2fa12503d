"""Tiny hostile inputs for the prepare/phantom fault tests (fixtures prefixed `prep_`)."""

from __future__ import annotations

import numpy as np
import pytest

from tests.conftest import write_nifti, y_tube_mask


def tube() -> np.ndarray:
    """A small Y airway: 60 x 40 x 110 voxels, trachea r = 8 voxels, bronchi r = 5 (1 mm voxels)."""
    return y_tube_mask(1.0)[0]


@pytest.fixture(scope="session")
def prep_tube(tmp_path_factory):
    """The small Y airway as a uint8 .nii.gz with an identity affine (1 mm voxels)."""
    return write_nifti(tmp_path_factory.mktemp("prep") / "tube.nii.gz", tube().astype(np.uint8), np.eye(4))


@pytest.fixture(scope="session")
def prep_case(prep_tube, tmp_path_factory):
    """The tube prepared once: its case folder."""
    from bronchopt.case import prepare_case

    out = tmp_path_factory.mktemp("prep_case") / "tube"
    prepare_case(prep_tube, out, log=lambda _: None)
    return out
