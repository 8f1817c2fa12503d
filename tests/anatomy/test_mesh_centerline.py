import numpy as np
import pytest

from bronchopt.anatomy.centerline import extract_centerline
from bronchopt.anatomy.mesh import extract_mesh, inward_normal_fraction
from bronchopt.anatomy.sdf import compute_sdf
from tests.conftest import y_tube_mask


@pytest.fixture(scope="module")
def y_case():
    mask, affine = y_tube_mask(0.5)
    mask = np.pad(mask, 3)
    affine = affine.copy()
    affine[:3, 3] -= 3 * 0.5
    sdf = compute_sdf(mask, affine)
    return mask, affine, sdf


def test_mesh_is_closed_and_faces_into_the_lumen(y_case):
    mask, affine, sdf = y_case
    mesh = extract_mesh(mask, affine)
    assert mesh.is_watertight
    assert mesh.volume < 0  # inward normals give a negative signed volume
    assert inward_normal_fraction(mesh, sdf.sample) > 0.99
    # Stored vertex normals agree with the winding.
    vn = mesh.vertex_normals[mesh.faces].mean(axis=1)
    assert np.mean((vn * mesh.face_normals).sum(1) > 0) > 0.99
    # Smoothing does not shrink the tube: the trachea's radius stays ~8 mm.
    mid = np.abs(mesh.vertices[:, 2] - 80.0) < 5
    r = np.linalg.norm(mesh.vertices[mid][:, :2] - [30.0, 20.0], axis=1)
    assert abs(np.median(r) - 8.0) < 0.4


def test_centerline_of_a_y(y_case):
    mask, affine, sdf = y_case
    tree = extract_centerline(mask, sdf)
    assert len(tree.branches) == 3
    trachea = tree.by_id()[tree.root]
    assert trachea.parent is None and trachea.generation == 0
    # Rooted at the trachea's open (top) end, running proximal -> distal.
    assert trachea.points[0, 2] > trachea.points[-1, 2] + 40
    np.testing.assert_allclose(np.median(trachea.radius), 8.0, atol=0.6)
    kids = tree.children(tree.root)
    assert sorted(b.generation for b in kids) == [1, 1]
    for b in kids:
        np.testing.assert_allclose(b.points[0], trachea.points[-1])  # polylines join at the bifurcation
        np.testing.assert_allclose(np.median(b.radius), 5.0, atol=0.6)
    # Axis points lie on the trachea's axis (x=30, y=20) away from its ends.
    body = trachea.points[(trachea.points[:, 2] < 95) & (trachea.points[:, 2] > 60)]
    assert np.abs(body[:, :2] - [30.0, 20.0]).max() < 0.5
    assert (sdf.sample(tree.all_points()) < 0).all()


def test_unit_tangents_of_a_polyline():
    from bronchopt.anatomy.tree import unit_tangents

    arc = np.array([[0.0, 0, 0], [1, 0, 0], [2, 1, 0], [2, 2, 0]])
    t = unit_tangents(arc)
    np.testing.assert_allclose(np.linalg.norm(t, axis=1), 1.0)
    np.testing.assert_allclose(t[0], [1, 0, 0])
    np.testing.assert_allclose(t[-1], [0, 1, 0])
    np.testing.assert_allclose(t[1], np.array([1, 0.5, 0]) / np.linalg.norm([1, 0.5, 0]))
    assert np.all(unit_tangents(np.zeros((3, 3))) == 0)  # no motion: no direction, and no NaN
