"""Acceptance on the real ATM'22 case 001 (needs ../shared; skipped with a reason otherwise)."""

import numpy as np
import pytest

from bronchopt.case import load_case, prepare_case


@pytest.fixture(scope="module")
def atm_case(atm_prepared):
    out, info, logs = atm_prepared
    return load_case(out), info, logs


def test_one_main_component(atm_case):
    _, info, logs = atm_case
    assert info["loading"]["voxels_kept"] == 152506
    assert info["loading"]["dropped_component_sizes"] == [29, 20, 10, 8]
    assert any("dropped 4" in l for l in logs)


def test_trachea_width_and_branches(atm_case):
    case, info, _ = atm_case
    trachea = case.tree.by_id()[case.tree.root]
    width = 2 * float(np.median(trachea.radius))
    assert 12.0 <= width <= 24.0
    assert len(case.tree.branches) >= 20
    assert info["checks"]["trachea_roundness_ok"]
    assert not info["warnings"]


def test_centerline_inside_the_lumen(atm_case):
    case, _, _ = atm_case
    assert (case.sdf.sample(case.tree.all_points()) < 0).all()


def test_mesh_normals_point_into_the_lumen(atm_case):
    case, info, _ = atm_case
    c = case.mesh.triangles_center
    n = case.mesh.face_normals
    inward = case.sdf.sample(c + 0.3 * n) < case.sdf.sample(c - 0.3 * n)
    assert inward.mean() > 0.99
    # The stored vertex normals (read back from the PLY) agree with the face winding.
    vn = case.mesh.vertex_normals[case.mesh.faces].mean(axis=1)
    assert np.mean((vn * n).sum(1) > 0) > 0.99
    assert info["checks"]["mesh_watertight"]


def test_header_spacing_triggers_roundness_warning(atm_path, tmp_path):
    logs: list[str] = []
    info = prepare_case(atm_path, tmp_path / "bad", log=logs.append)
    assert not info["checks"]["trachea_roundness_ok"]
    assert any("far from round" in l for l in logs)
