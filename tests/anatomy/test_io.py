import numpy as np
import pytest

from bronchopt.anatomy.io import load_airway, override_spacing, voxel_to_world, world_to_voxel
from bronchopt.errors import InputError
from tests.conftest import write_nifti, y_tube_mask


def test_override_spacing_keeps_directions_and_origin():
    affine = np.array([[-0.8, 0, 0, 10.0], [0, -0.8, 0, 20.0], [0, 0, 0.5, 30.0], [0, 0, 0, 1]])
    out = override_spacing(affine, np.array([0.5, 0.82, 0.82]))
    np.testing.assert_allclose(np.diag(out)[:3], [-0.5, -0.82, 0.82])
    np.testing.assert_allclose(out[:3, 3], affine[:3, 3])


def test_voxel_world_round_trip():
    affine = np.array([[0, -0.7, 0, 1.0], [0.5, 0, 0, -2.0], [0, 0, 0.9, 3.0], [0, 0, 0, 1]])
    ijk = np.random.default_rng(0).uniform(0, 50, (10, 3))
    np.testing.assert_allclose(world_to_voxel(affine, voxel_to_world(affine, ijk)), ijk, atol=1e-9)


def test_largest_component_kept_and_dropped_reported(tmp_path):
    mask, affine = y_tube_mask(1.0)
    data = mask.astype(np.uint8)
    data[1:3, 1:3, 1:3] = 1  # a speck
    path = write_nifti(tmp_path / "y.nii.gz", data, affine)
    airway = load_airway(path)
    assert airway.report["components"] == 2
    assert airway.report["dropped_component_sizes"] == [8]
    assert airway.mask.sum() == mask.sum()
    # Cropped with a background margin on every side.
    assert not airway.mask[0].any() and not airway.mask[-1].any()
    # The crop's affine still maps the same voxels to the same world points.
    ijk = np.argwhere(airway.mask)[:5]
    world = voxel_to_world(airway.affine, ijk.astype(float))
    orig = np.round(world_to_voxel(affine, world)).astype(int)
    assert mask[tuple(orig.T)].all()


def test_label_selection(tmp_path):
    mask, affine = y_tube_mask(1.0)
    data = mask.astype(np.int16) * 3
    data[0:2, 0:2, 0:2] = 7
    path = write_nifti(tmp_path / "lab.nii.gz", data, affine)
    assert load_airway(path, labels=[3]).report["dropped_component_sizes"] == []
    with pytest.raises(InputError, match=r"label\(s\) 5 asked for"):
        load_airway(path, labels=[5])
    with pytest.raises(InputError, match=r"label\(s\) 9 asked for .*values present include 0, 3, 7"):
        load_airway(path, labels=[3, 9])


def test_spacing_override_changes_affine(tmp_path):
    mask, affine = y_tube_mask(1.0)
    path = write_nifti(tmp_path / "y.nii.gz", mask.astype(np.uint8), affine)
    airway = load_airway(path, spacing=(0.5, 1.0, 2.0))
    np.testing.assert_allclose(np.linalg.norm(airway.affine[:3, :3], axis=0), [0.5, 1.0, 2.0])
    assert airway.report["spacing_overridden"]


@pytest.mark.parametrize(
    "make, match",
    [
        (lambda p: p.write_bytes(b"not a nifti"), "not a NIfTI"),
        (lambda p: write_nifti(p, np.zeros((4, 4), np.uint8)), "3-D"),
        (lambda p: write_nifti(p, np.zeros((20, 20, 20), np.uint8)), "empty"),
        (lambda p: write_nifti(p, np.ones((20, 20, 20), np.uint8)), "fills the whole volume"),
        (lambda p: write_nifti(p, np.pad(np.ones((3, 3, 3), np.uint8), 5)), "too small"),
    ],
)
def test_bad_input_is_one_clear_error(tmp_path, make, match):
    path = tmp_path / "bad.nii.gz"
    make(path)
    with pytest.raises(InputError, match=match):
        load_airway(path)


def test_missing_file(tmp_path):
    with pytest.raises(InputError, match="no such file"):
        load_airway(tmp_path / "nope.nii.gz")


def test_bad_spacing(tmp_path):
    mask, affine = y_tube_mask(1.0)
    path = write_nifti(tmp_path / "y.nii.gz", mask.astype(np.uint8), affine)
    for bad in [(0.5, 0.0, 1.0), (50.0, 50.0, 50.0), (0.5, float("nan"), 1.0), (0.01, 1.0, 1.0)]:
        with pytest.raises(InputError, match="outside the accepted 0.05-5.0 mm"):
            load_airway(path, spacing=bad)
