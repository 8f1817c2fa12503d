"""The evidence gate scaled to the case's anatomy (`register/gate.py`): seeded views in the lumen,
the threshold's arithmetic, a calibration that runs once per camera and only where it is on, and a
decision that follows the gate in force."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from bronchopt.register.diffrend import CaseParts, DepthSource
from bronchopt.register.gate import calibration_views, case_threshold, true_pose_scores
from bronchopt.register.refiner import RefinerConfig
from bronchopt.register.verify import Evidence, VerifierConfig
from tests.register.conftest import centerline_poses, true_depth

FAST = RefinerConfig(start_angles_rad=(), keep_starts=0, sizes=(24, 48), steps=(3, 2))


def _brightness_depth(rgb: torch.Tensor) -> torch.Tensor:
    """A stand-in depth estimator: darker is farther (a point light at the tip)."""
    return 1.0 / (rgb.mean(1) + 0.05)


def _parts(case, **verifier) -> CaseParts:
    return CaseParts.build(case, FAST, VerifierConfig(**verifier), None)


def test_calibration_views_are_seeded_and_inside_the_lumen(small_case, camera):
    parts = _parts(small_case)
    a = calibration_views(small_case, parts.raycaster, camera, n=5, seed=3)
    b = calibration_views(small_case, parts.raycaster, camera, n=5, seed=3)
    c = calibration_views(small_case, parts.raycaster, camera, n=5, seed=4)
    assert a.poses.shape == (5, 4, 4) and a.rgb.shape == (5, camera.height, camera.width, 3)
    assert a.rgb.dtype == np.uint8 and a.rgb.std() > 5  # real images, not blank
    np.testing.assert_array_equal(a.poses, b.poses)
    np.testing.assert_array_equal(a.rgb, b.rgb)
    assert not np.array_equal(a.poses, c.poses)
    assert (small_case.sdf.sample(a.poses[:, :3, 3]) < 0).all()
    with pytest.raises(ValueError, match="n must be"):
        calibration_views(small_case, parts.raycaster, camera, n=0)


def test_the_case_threshold_scales_a_quantile_and_never_drops_below_the_base():
    s = np.array([0.001, 0.002, 0.003, 0.004, np.nan, np.inf])
    q = np.quantile([0.001, 0.002, 0.003, 0.004], 0.5)
    assert case_threshold(s, base=0.001, factor=2.0, quantile=0.5) == pytest.approx(2.0 * q)
    assert case_threshold(s, base=0.05, factor=2.0, quantile=0.5) == 0.05
    assert case_threshold(np.array([np.nan, np.inf]), base=0.005, factor=2.0) == 0.005


def test_with_the_true_depth_the_true_poses_score_near_zero(small_case, renderer, camera):
    parts = _parts(small_case)
    views = calibration_views(small_case, parts.raycaster, camera, n=4, seed=0)
    depths = {k: true_depth(renderer, T, camera) for k, T in enumerate(views.poses)}
    scores = true_pose_scores(views, parts.verifier, lambda frame, cam: depths[frame.frame_id], camera)
    assert scores.shape == (4,) and np.isfinite(scores).all()
    assert scores.max() < 1e-3  # the refiner's loss at the truth, against the truth's own depth


def test_the_case_gate_is_set_once_per_camera_and_only_where_it_is_on(small_case, camera):
    depth = DepthSource("estimate", _brightness_depth)
    on = _parts(small_case, case_gate=1.5, case_gate_views=6)
    assert on.calibrate_gate(small_case, depth, camera) > 0.0
    assert on.gate_scores.shape == (6,) and np.isfinite(on.gate_scores).any()
    assert on.verifier.max_score == case_threshold(on.gate_scores, 0.005, 1.5, 0.9)
    assert on.verifier.max_score >= on.verifier.config.max_score
    gate = on.verifier.max_score
    assert on.calibrate_gate(small_case, depth, camera) == 0.0 and on.verifier.max_score == gate  # done once
    other = camera.resized(80, 80)
    assert on.calibrate_gate(small_case, depth, other) > 0.0 and on.gate_camera == other  # a new camera
    off = _parts(small_case)
    assert off.calibrate_gate(small_case, depth, camera) == 0.0
    assert off.verifier.max_score == 0.005 and off.gate_scores is None
    oracle = _parts(small_case, case_gate=1.5)
    assert oracle.calibrate_gate(small_case, DepthSource("oracle"), camera) == 0.0
    assert oracle.verifier.max_score == 0.005


def test_a_decision_follows_the_gate_in_force(small_case, renderer, camera):
    T_gt = centerline_poses(small_case, n=1, seed=8)[0]
    d = true_depth(renderer, T_gt, camera)
    T_off = T_gt.copy()
    T_off[:3, 3] += 1.5 * T_gt[:3, 0]
    parts = _parts(small_case)
    ev = Evidence(d, T_off)
    scores = parts.verifier.score(np.stack([T_off, T_gt]), ev, camera)
    assert scores[1] < scores[0]
    parts.verifier.max_score = 0.5 * scores[1]  # a gate below the truth's score: T_init stays
    assert parts.verifier.decide(np.stack([T_off, T_gt]), ev, camera).index == 0
    parts.verifier.max_score = 2.0 * scores[1] + 1e-9  # a case gate above it: the truth wins
    assert parts.verifier.decide(np.stack([T_off, T_gt]), ev, camera).index == 1
