"""Interop (issue 12): the mesh, in world mm with `comment SPACE=RAS`, lies on the boundary of the mask
it came from when both are opened with the NIfTI's own affine (as a RAS viewer such as 3D Slicer does);
with --spacing, `airway.nii.gz` carries the corrected header. Trachea width from the cross-section area."""

from __future__ import annotations

import nibabel as nib
import numpy as np
import pytest

from bronchopt.anatomy.mesh import load_mesh, ply_space
from bronchopt.anatomy.phantom import PhantomConfig, generate_phantom
from bronchopt.anatomy.tree import AirwayTree
from bronchopt.case import load_case, prepare_case
from tests.conftest import write_nifti

TRUE_SPACING = 0.8
WRONG_SPACING = (1.0, 0.8, 0.6)


def on_boundary_fraction(vertices: np.ndarray, nifti_path) -> float:
    """Share of mesh vertices (world mm) that, mapped through the inverse of the NIfTI's affine (read by
    nibabel, independently of bronchopt), have both lumen and tissue voxels within one voxel."""
    img = nib.load(str(nifti_path))
    mask = np.asarray(img.dataobj) > 0
    ijk = vertices @ np.linalg.inv(img.affine)[:3, :3].T + np.linalg.inv(img.affine)[:3, 3]
    base = np.floor(ijk).astype(int)
    inside = np.zeros(len(ijk), bool)
    outside = np.zeros(len(ijk), bool)
    for off in np.stack(np.meshgrid(*[np.arange(-1, 3)] * 3, indexing="ij"), -1).reshape(-1, 3):
        q = base + off
        ok = np.all((q >= 0) & (q < mask.shape), axis=1)
        v = np.zeros(len(q), bool)
        v[ok] = mask[tuple(q[ok].T)]
        inside |= v
        outside |= ~v
    return float(np.mean(inside & outside))


@pytest.fixture(scope="module")
def mislabelled_phantom(tmp_path_factory):
    """A small phantom (3 generations, 0.8 mm voxels) written with a WRONG header spacing, prepared with
    --spacing 0.8 0.8 0.8: (phantom, input path, case dir, case.json info)."""
    root = tmp_path_factory.mktemp("interop")
    phantom = generate_phantom(3, PhantomConfig(generations=3, voxel_size_mm=TRUE_SPACING))
    wrong = phantom.affine.copy()
    wrong[:3, :3] = np.diag(WRONG_SPACING)
    seg = write_nifti(root / "wrong_header.nii.gz", phantom.mask.astype(np.uint8), wrong)
    info = prepare_case(seg, root / "case", spacing=(TRUE_SPACING,) * 3, log=lambda _: None)
    return phantom, seg, root / "case", info


def test_mesh_declares_ras_and_our_readers_load_it(mislabelled_phantom):
    _, _, case_dir, _ = mislabelled_phantom
    head = (case_dir / "mesh.ply").read_bytes()[:400]
    assert b"\ncomment SPACE=RAS\n" in head.split(b"end_header")[0]
    assert ply_space(case_dir / "mesh.ply") == "RAS"
    case = load_case(case_dir)
    assert len(case.mesh.faces) == case.info["counts"]["mesh_faces"]


def test_mesh_aligns_with_the_corrected_nifti_not_with_the_wrong_header(mislabelled_phantom):
    _, seg, case_dir, info = mislabelled_phantom
    assert "airway.nii.gz" in info["files"]
    corrected = nib.load(str(case_dir / "airway.nii.gz"))
    np.testing.assert_allclose(np.linalg.norm(corrected.affine[:3, :3], axis=0), [TRUE_SPACING] * 3, atol=1e-6)
    np.testing.assert_allclose(corrected.header.get_zooms()[:3], [TRUE_SPACING] * 3, atol=1e-6)
    assert corrected.header["sform_code"] > 0 and corrected.header["qform_code"] > 0
    np.testing.assert_allclose(corrected.get_qform(), corrected.get_sform(), atol=1e-5)
    verts = load_mesh(case_dir / "mesh.ply").vertices
    assert on_boundary_fraction(verts, case_dir / "airway.nii.gz") > 0.99
    # The same check fails against the input's wrong header: it can tell aligned from not aligned.
    assert on_boundary_fraction(verts, seg) < 0.5


def test_without_spacing_the_mesh_aligns_with_the_input_and_no_nifti_is_written(tmp_path):
    from tests.conftest import y_tube_mask

    mask, _ = y_tube_mask(1.0)
    affine = np.array([[-1.0, 0, 0, 40.0], [0, -1.0, 0, 20.0], [0, 0, 1.0, -50.0], [0, 0, 0, 1]])  # LPS-stored, RAS+ affine
    seg = write_nifti(tmp_path / "y.nii.gz", mask.astype(np.uint8), affine)
    info = prepare_case(seg, tmp_path / "case", log=lambda _: None)
    assert "airway.nii.gz" not in info["files"] and not (tmp_path / "case" / "airway.nii.gz").exists()
    assert on_boundary_fraction(load_mesh(tmp_path / "case" / "mesh.ply").vertices, seg) > 0.99


def test_trachea_width_matches_the_phantom_radius(mislabelled_phantom):
    phantom, _, case_dir, info = mislabelled_phantom
    truth = phantom.tree.by_id()[phantom.tree.root]
    true_width = 2.0 * float(np.median(truth.radius))
    width = info["checks"]["trachea_width_mm"]
    assert abs(width - true_width) / true_width < 0.05, (width, true_width)
    # The inscribed-sphere width (the old report) is the lower one.
    assert info["checks"]["trachea_inscribed_width_mm"] <= width


def test_atm_trachea_width_and_alignment(atm_prepared):
    out, info, _ = atm_prepared
    assert 15.0 <= info["checks"]["trachea_width_mm"] <= 22.0
    assert ply_space(out / "mesh.ply") == "RAS"
    assert on_boundary_fraction(load_mesh(out / "mesh.ply").vertices, out / "airway.nii.gz") > 0.99
