"""Pose sampling on centerlines, perturbation, quantisation, co-visibility and levels."""

import numpy as np
import pytest
import torch

from bronchopt.case import load_case
from bronchopt.dataset.sampling import (LEVELS, SamplingConfig, apply_perturbation, centerline_poses,
                                        covisible_fraction, draw_perturbations, grid_pixels, grid_surface_points,
                                        level_of, pose_distance_np, pose_fields, pose_on_branch, quantize_pose,
                                        sample_initial_pose, spread_evenly)
from bronchopt.geometry.camera import DEFAULT_CAMERA
from bronchopt.geometry.se3 import make_pose, so3_exp
from bronchopt.geometry.tum import read_tum, write_tum
from bronchopt.render.raycast import Raycaster


@pytest.fixture(scope="module")
def case(phantom_case):
    return load_case(phantom_case)


@pytest.fixture(scope="module")
def raycaster(case):
    return Raycaster.from_mesh(case.mesh)


def test_level_bounds():
    assert [level_of(d) for d in (0.0, 0.3999, 0.4, 0.7999, 0.8, 1.5999, 1.6, 3.0)] == \
        ["easy", "easy", "medium", "medium", "hard", "hard", None, None]


def test_quantised_poses_are_what_tum_files_give_back(tmp_path):
    rng = np.random.default_rng(0)
    T = [make_pose(so3_exp(torch.as_tensor(rng.normal(size=3) * 2)), torch.as_tensor(rng.uniform(-300, 300, 3))).numpy()
         for _ in range(300)]
    quantised = [quantize_pose(Ti) for Ti in T]
    for Ti, (Tq, fields) in zip(T, quantised):
        assert np.abs(Tq - Ti).max() < 1e-5
        assert pose_fields(Tq) == fields  # a fixed point: writing it again gives the same text
    write_tum(tmp_path / "p.txt", list(range(len(T))), np.stack([q[0] for q in quantised]))
    _, back = read_tum(tmp_path / "p.txt")
    assert np.array_equal(back.numpy(), np.stack([q[0] for q in quantised]))  # bit for bit


def test_benchmark_poses_follow_the_centerline_distally(case):
    cfg = SamplingConfig.for_mode("benchmark")
    samples = centerline_poses(case.tree, cfg, np.random.default_rng(0))
    branches = case.tree.by_id()
    assert len(samples) > 50
    rolls = []
    for s in samples:
        b = branches[s.branch_id]
        T = s.T_world_cam
        assert np.allclose(T[:3, :3].T @ T[:3, :3], np.eye(3), atol=1e-9) and np.linalg.det(T[:3, :3]) > 0.999
        # On the polyline, and looking along it towards the distal end.
        assert np.linalg.norm(b.points - T[:3, 3], axis=1).min() < 0.3
        i = int(np.argmin(np.linalg.norm(b.points - T[:3, 3], axis=1)))
        ahead = b.points[min(i + 3, len(b.points) - 1)] - b.points[max(i - 3, 0)]
        assert T[:3, 2] @ ahead / np.linalg.norm(ahead) > 0.95
        rolls.append(np.arctan2(T[:3, 0] @ np.cross(T[:3, 2], [0, 0, 1.0]), T[:3, 1] @ np.cross(T[:3, 2], [0, 0, 1.0])))
    # Every 5 mm along a branch, starting half a step in.
    first = [s for s in samples if s.branch_id == samples[0].branch_id]
    assert np.allclose(np.diff([s.arclength_mm for s in first]), 5.0) and first[0].arclength_mm == 2.5
    assert np.std(rolls) > 1.0  # random roll, not a fixed one


def test_wall_clearance_filter(case):
    all_ = centerline_poses(case.tree, SamplingConfig(step_mm=1.0), np.random.default_rng(0))
    clearance = float(np.median(-case.sdf.sample(np.stack([s.T_world_cam[:3, 3] for s in all_]))))
    cfg = SamplingConfig(step_mm=1.0, min_wall_clearance_mm=clearance)
    kept = centerline_poses(case.tree, cfg, np.random.default_rng(0), sdf=case.sdf)
    assert 0.3 * len(all_) < len(kept) < 0.7 * len(all_)
    assert (case.sdf.sample(np.stack([s.T_world_cam[:3, 3] for s in kept])) <= -clearance).all()


def test_train_poses_are_uniform_along_the_centerlines(case):
    cfg = SamplingConfig.for_mode("train")
    samples = centerline_poses(case.tree, cfg, np.random.default_rng(1), n_train=4000, sdf=case.sdf)
    assert len(samples) == 4000
    lengths = {b.id: b.length for b in case.tree.branches}
    total = sum(lengths.values())
    counts = {k: 0 for k in lengths}
    for s in samples:
        counts[s.branch_id] += 1
        assert 0 <= s.arclength_mm <= lengths[s.branch_id]
    long = [k for k in lengths if lengths[k] > 0.1 * total]
    for k in long:
        assert abs(counts[k] / 4000 - lengths[k] / total) < 0.03
    default = centerline_poses(case.tree, cfg, np.random.default_rng(1))
    assert len(default) == round(total / cfg.step_mm)


def test_spread_evenly():
    assert spread_evenly(list(range(10)), None) == list(range(10))
    assert spread_evenly(list(range(10)), 3) == [0, 4, 9]
    assert spread_evenly(list(range(3)), 5) == [0, 1, 2]


def test_perturbations_stay_in_their_box_and_give_d():
    cfg = SamplingConfig.for_mode("benchmark")
    omega, dt = draw_perturbations(cfg, np.random.default_rng(0), 2000)
    assert np.abs(omega).max() <= cfg.max_rot_rad and np.abs(dt).max() <= cfg.max_trans_mm
    assert np.abs(omega).max() > 0.95 * cfg.max_rot_rad  # uses the whole box
    T = make_pose(so3_exp(torch.tensor([0.3, -1.0, 2.0], dtype=torch.float64)),
                  torch.tensor([10.0, 20.0, 30.0], dtype=torch.float64)).numpy()
    for w, t in zip(omega[:50], dt[:50]):
        Ti = apply_perturbation(T, w, t)
        assert pose_distance_np(T, Ti) == pytest.approx(np.linalg.norm(w) + 0.1 * np.linalg.norm(t), abs=1e-9)
        # The shift is in the camera frame.
        assert np.allclose(Ti[:3, 3], T[:3, 3] + T[:3, :3] @ t)


def _gt_view(case, raycaster, k=10, size=64):
    cam = DEFAULT_CAMERA.resized(size, size)
    s = centerline_poses(case.tree, SamplingConfig(), np.random.default_rng(0), sdf=case.sdf)[k]
    T, _ = quantize_pose(s.T_world_cam)
    pts = grid_surface_points(raycaster.cast(T, cam).depth[0].numpy(), T, cam, 32)
    return T, pts, cam


def test_grid_surface_points_are_the_ray_hits(case, raycaster):
    T, pts, cam = _gt_view(case, raycaster)
    hits = raycaster.cast(T, cam)
    rows, cols = grid_pixels(cam, 32)
    assert len(rows) == len(cols) == 32 and rows[0] == 0 and rows[-1] == cam.height - 1
    expected = hits.points_world(T, cam)[0][rows][:, cols].numpy().reshape(-1, 3)
    assert np.abs(pts - expected).max() < 1e-3
    assert abs(case.sdf.sample(pts)).max() < 0.5  # on the wall


def test_covisibility_of_the_same_and_of_a_reversed_view(case, raycaster):
    T, pts, cam = _gt_view(case, raycaster)
    assert len(pts) == 32 * 32  # a closed airway: every ray hits
    assert covisible_fraction(raycaster, pts, T, cam) > 0.99
    back = T.copy()
    back[:3, :3] = T[:3, :3] @ np.diag([-1.0, 1.0, -1.0])  # turned 180 degrees about its y axis
    assert covisible_fraction(raycaster, pts, back, cam) == 0.0
    # Pushed 10 mm backwards along the axis: the points are still in front, but a share is hidden or out
    # of the image.
    behind = T.copy()
    behind[:3, 3] -= 10.0 * T[:3, 2]
    assert covisible_fraction(raycaster, pts, behind, cam) < 0.99
    assert covisible_fraction(raycaster, pts[:0], T, cam) == 0.0


@pytest.mark.parametrize("target", [None, *LEVELS])
def test_initial_poses_meet_every_condition(case, raycaster, target):
    cfg = SamplingConfig.for_mode("benchmark")
    T, pts, cam = _gt_view(case, raycaster)
    for seed in range(4):
        init = sample_initial_pose(T, pts, raycaster, case.sdf, cam, cfg, np.random.default_rng(seed),
                                   target_level=target)
        assert init is not None
        assert init.level == (target or init.level) and level_of(init.distance) == init.level
        assert init.distance == pose_distance_np(T, init.T_world_cam)
        assert case.sdf.sample(init.T_world_cam[:3, 3]) < 0
        assert init.covisible >= cfg.min_covisible
        assert init.covisible == covisible_fraction(raycaster, pts, init.T_world_cam, cam)
        assert quantize_pose(init.T_world_cam)[1] == init.fields
        again = sample_initial_pose(T, pts, raycaster, case.sdf, cam, cfg, np.random.default_rng(seed),
                                    target_level=target)
        assert np.array_equal(again.T_world_cam, init.T_world_cam)


def test_no_usable_pose_gives_none(case, raycaster):
    T, pts, cam = _gt_view(case, raycaster)
    # Perturbations of at most 0.01 rad and 0 mm are all easy: a hard one is never found.
    cfg = SamplingConfig.for_mode("benchmark", max_trans_mm=0.0, max_rot_rad=0.01, max_draws=1000)
    rng = np.random.default_rng(0)
    assert sample_initial_pose(T, pts, raycaster, case.sdf, cam, cfg, rng, target_level="hard") is None
    # Nor is a view that must see more than everything.
    cfg = SamplingConfig.for_mode("benchmark", min_covisible=1.0, max_tries=3)
    far = cfg.__class__(**{**cfg.__dict__, "max_trans_mm": 5.0})
    assert sample_initial_pose(T, pts[:0], raycaster, case.sdf, cam, far, rng) is None


def test_pose_on_branch_matches_the_sampler(case):
    samples = centerline_poses(case.tree, SamplingConfig(), np.random.default_rng(0))
    branches = case.tree.by_id()
    s = samples[7]
    T0 = pose_on_branch(branches[s.branch_id], s.arclength_mm)
    x = s.T_world_cam[:3, 0]
    T = pose_on_branch(branches[s.branch_id], s.arclength_mm, roll=np.arctan2(x @ T0[:3, 1], x @ T0[:3, 0]))
    assert np.allclose(T, s.T_world_cam, atol=1e-9)
