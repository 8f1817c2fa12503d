"""Sequence metrics on hand-built trajectories (DESIGN §6)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from bronchopt.anatomy.sdf import SDFGrid
from bronchopt.anatomy.tree import AirwayTree, Branch
from bronchopt.eval.sequence_metrics import (absolute_trajectory_error, branch_rate, depth_agreement,
                                             nearest_branch, relative_pose_error, rotation_error, rpe_pairs,
                                             target_distance, trajectory_metrics)


def _traj(xs, rotvecs=None) -> np.ndarray:
    T = np.tile(np.eye(4), (len(xs), 1, 1))
    T[:, :3, 3] = np.asarray(xs, dtype=np.float64)
    if rotvecs is not None:
        T[:, :3, :3] = Rotation.from_rotvec(rotvecs).as_matrix()
    return T


def test_ate_no_alignment():
    gt = _traj([[0, 0, 0], [10, 0, 0]])
    est = _traj([[3, 4, 0], [10, 0, 0]])
    a = absolute_trajectory_error(est, gt)
    assert a["rmse"] == pytest.approx(math.sqrt(12.5)) and a["mean"] == pytest.approx(2.5) and a["max"] == 5.0
    # a constant offset is an error in the CT frame: nothing is aligned away
    assert absolute_trajectory_error(gt + np.pad(np.ones((2, 3, 1)), ((0, 0), (0, 1), (3, 0))), gt)["rmse"] == \
        pytest.approx(math.sqrt(3))


def test_rotation_error():
    gt = _traj([[0, 0, 0]] * 2)
    est = _traj([[0, 0, 0]] * 2, [[0, 0, 0.1], [0.2, 0, 0]])
    r = rotation_error(est, gt)
    assert r["mean"] == pytest.approx(0.15) and r["max"] == pytest.approx(0.2)


def test_rpe_over_one_second():
    t = np.arange(21) / 10.0
    gt = _traj([[k, 0, 0] for k in range(21)])
    est = _traj([[1.1 * k, 0, 0] for k in range(21)])
    i, j = rpe_pairs(t, 1.0)
    assert list(i) == list(range(11)) and list(j) == list(range(10, 21))
    r = relative_pose_error(est, gt, t, 1.0)
    assert r["trans_rmse_mm"] == pytest.approx(1.0) and r["rot_mean_rad"] == pytest.approx(0.0, abs=1e-9)
    assert r["pairs"] == 11
    # a constant world offset leaves the relative motion exact
    assert relative_pose_error(gt + np.pad(np.full((21, 3, 1), 2.0), ((0, 0), (0, 1), (3, 0))), gt, t)["trans_rmse_mm"] \
        == pytest.approx(0.0, abs=1e-9)
    assert relative_pose_error(gt[:3], gt[:3], t[:3])["pairs"] == 0


def _tree() -> AirwayTree:
    line = lambda a, b: np.linspace(a, b, 11)  # noqa: E731
    return AirwayTree(root=0, branches=[
        Branch(0, None, 0, line([0, 0, 20], [0, 0, 0]), np.full(11, 5.0)),
        Branch(1, 0, 1, line([0, 0, 0], [-10, 0, -10]), np.full(11, 3.0)),
        Branch(2, 0, 1, line([0, 0, 0], [10, 0, -10]), np.full(11, 3.0)),
    ])


def test_branch_rate_and_target():
    tree = _tree()
    assert list(nearest_branch(tree, [[0, 1, 15], [-8, 0, -9], [9, 0, -8]])) == [0, 1, 2]
    gt = _traj([[0, 0, 15], [-8, 0, -8], [-9, 0, -9], [8, 0, -8]])
    est = _traj([[0, 1, 15], [-8, 1, -8], [9, 0, -9], [8, 0, -7]])
    assert branch_rate(tree, est, gt) == pytest.approx(0.75)
    assert target_distance(est, [8, 0, -10]) == pytest.approx(3.0)


def test_trajectory_metrics_all_keys():
    tree = _tree()
    sdf = SDFGrid(sdf=np.full((5, 5, 5), -1.0, np.float32), affine=np.diag([10.0, 10.0, 10.0, 1.0]))
    sdf.affine[:3, 3] = -20
    t = np.arange(4) / 2.0
    gt = _traj([[0, 0, 15], [0, 0, 10], [0, 0, 5], [0, 0, 1]])
    est = _traj([[1, 0, 15], [0, 3, 10], [0, 0, 5], [0, 0, 40]])  # the last one outside the SDF grid
    m = trajectory_metrics(est, gt, t, sdf, tree, target_mm=[0, 0, 0])
    assert m["in_lumen"] == pytest.approx(0.75)
    assert m["acc_2mm_0.1rad"] == pytest.approx(0.5) and m["acc_5mm_0.2rad"] == pytest.approx(0.75)
    assert m["target_distance_mm"] == pytest.approx(40.0)
    assert m["rpe"]["pairs"] == 2 and m["frames"] == 4


def test_depth_agreement_mean_skips_nan():
    d = depth_agreement([{"ds": 0.9, "nc": 0.8, "si": 0.1}, {"ds": float("nan"), "nc": 0.6, "si": 0.3}])
    assert d["ds"] == pytest.approx(0.9) and d["nc"] == pytest.approx(0.7) and d["si"] == pytest.approx(0.2)
    assert d["frames"] == 2
