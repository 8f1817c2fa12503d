"""The polish (`register/polish.py`): a pattern search on the verifier's own score that never scores
higher than its start, and in the pipeline runs only on a pose the verifier accepted."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from bronchopt.geometry.se3 import rotation_angle, se3_exp, translation_distance
from bronchopt.register.pipeline import BronchOptPipeline, PipelineConfig
from bronchopt.register.polish import PolishConfig, moves, polish
from bronchopt.register.refiner import Refiner
from bronchopt.register.verify import Evidence, Verifier, registration_verifier
from tests.register.conftest import centerline_poses, true_depth
from tests.register.test_diffrend import shading_depth
from tests.register.test_pipeline import FAST_REFINER, _frames, _oracle_frame, _random, bench  # noqa: F401
from tests.register.test_verify_shading import _frame


@pytest.fixture(scope="module")
def setting(small_case, renderer, camera):
    """A training-look frame at a centerline pose, its true depth, and a start 0.06 rad and 0.4 mm off."""
    T_gt = centerline_poses(small_case, n=1, seed=7)[0]
    xi = torch.tensor([[0.3, -0.25, 0.1, 0.04, -0.035, 0.03]], dtype=torch.float64)
    start = T_gt @ se3_exp(xi)[0].numpy()
    verifier = Verifier(Refiner(renderer, small_case.sdf).scene, config=registration_verifier(max_score=np.inf))
    evidence = Evidence(true_depth(renderer, T_gt, camera), start, _frame(renderer, T_gt, camera))
    return T_gt, start, verifier, evidence


def _errors(T: np.ndarray, T_gt: np.ndarray) -> tuple[float, float]:
    a, b = torch.from_numpy(T)[None], torch.from_numpy(T_gt)[None]
    return float(translation_distance(a, b)[0]), float(rotation_angle(a[:, :3, :3], b[:, :3, :3])[0])


def test_the_polish_scores_lower_within_its_reach_and_turns_toward_the_truth(setting, camera):
    T_gt, start, verifier, evidence = setting
    config = PolishConfig()
    s0 = float(verifier.score(start, evidence, camera)[0])
    T, s = polish(verifier, start, float("nan"), evidence, camera, config)
    assert s < s0
    np.testing.assert_allclose(s, verifier.score(T, evidence, camera)[0], rtol=1e-9)
    # each step moves by one shift along or one turn about one axis (a turn about a point d mm ahead
    # moves the camera by at most d * rot_rad), and the steps only shrink
    moved_mm, turned_rad = _errors(T, start)
    reach_mm = max([config.trans_mm] + [d * config.rot_rad for d in config.pivots_mm])
    assert moved_mm <= config.steps * reach_mm + 1e-9 and turned_rad <= config.steps * config.rot_rad + 1e-9
    # with the true depth both errors fall (0.40 mm / 0.061 rad -> 0.11 / 0.0045 here; with session 18's
    # 6 single-axis steps the shift grew, 0.40 -> 0.96 mm, and the turn fell to 0.037 rad only)
    assert _errors(T, T_gt)[1] < 0.25 * _errors(start, T_gt)[1]
    assert _errors(T, T_gt)[0] < 0.5 * _errors(start, T_gt)[0]


def test_the_polish_with_no_steps_or_at_the_minimum_returns_its_start(setting, camera):
    T_gt, start, verifier, evidence = setting
    s0 = float(verifier.score(start, evidence, camera)[0])
    T, s = polish(verifier, start, s0, evidence, camera, PolishConfig(steps=0))
    np.testing.assert_array_equal(T, start)
    assert s == s0
    # a start no neighbour beats (its given score is below every neighbour's) stays where it is
    T, s = polish(verifier, start, -1e9, evidence, camera, PolishConfig(steps=3))
    np.testing.assert_array_equal(T, start)


def test_the_moves_are_single_axis_shifts_and_turns_then_turns_about_points_ahead():
    M = moves(0.04, 0.3)
    assert M.shape == (12, 4, 4)
    xi = np.concatenate([np.eye(6), -np.eye(6)]) * np.array([0.3] * 3 + [0.04] * 3)
    np.testing.assert_array_equal(M, se3_exp(torch.from_numpy(xi)).numpy())
    P = moves(0.04, 0.3, (4.0, 12.0))
    assert P.shape == (20, 4, 4)
    np.testing.assert_array_equal(P[:12], M)
    for k, d in enumerate((4.0, 12.0)):
        ahead = np.array([0.0, 0.0, d, 1.0])
        for m in P[12 + 4 * k: 16 + 4 * k]:
            # the point `d` mm ahead keeps its camera coordinates (same pixel, same depth) ...
            np.testing.assert_allclose(np.linalg.solve(m, ahead), ahead, atol=1e-12)
            # ... while the camera turns by rot_rad about an axis across the optical axis and moves sideways
            assert abs(np.degrees(np.arccos((np.trace(m[:3, :3]) - 1) / 2)) - np.degrees(0.04)) < 1e-9
            assert abs(m[2, 2] - np.cos(0.04)) < 1e-12 and np.linalg.norm(m[:2, 3]) > 0.9 * d * 0.04


def test_turns_about_a_point_ahead_follow_the_valley_single_axis_moves_stall_in(setting, renderer, camera):
    """A start off the truth by a turn about a point 8 mm ahead (a sideways shift and a tilt that leave
    the view ahead in place): with the true depth, the pivot moves get closer in the same steps."""
    T_gt, _, verifier, _ = setting
    start = T_gt @ moves(0.05, 0.3, (8.0,))[12]
    evidence = Evidence(true_depth(renderer, T_gt, camera), start, _frame(renderer, T_gt, camera))
    plain, s_plain = polish(verifier, start, float("nan"), evidence, camera, PolishConfig(steps=6, pivots_mm=()))
    pivot, s_pivot = polish(verifier, start, float("nan"), evidence, camera, PolishConfig(steps=6, pivots_mm=(8.0,)))
    assert s_pivot < s_plain
    assert _errors(pivot, T_gt)[1] < _errors(plain, T_gt)[1] and _errors(pivot, T_gt)[0] < _errors(plain, T_gt)[0]


@pytest.mark.parametrize("bad", [dict(steps=-1), dict(rot_rad=0.0), dict(trans_mm=-0.1), dict(pivots_mm=(0.0,)),
                                 dict(pivots_mm=(5.0, float("nan")))])
def test_bad_polish_settings_are_refused(bad):
    with pytest.raises(ValueError):
        PolishConfig(**bad)


def test_the_pipeline_does_not_polish_a_kept_T_init(bench):  # noqa: F811
    """A gate no candidate passes keeps T_init, and the polish does not run (it would move it by a hair)."""
    enc, head = _random("poseopt", seed=0)
    pipe = BronchOptPipeline(enc, head, 32, PipelineConfig(refiner=FAST_REFINER, polish=PolishConfig(),
                                                           verifier=registration_verifier(max_score=1e-12)),
                             estimator=shading_depth)
    frame, case, pair = next(_frames(bench))
    res = pipe.register(frame, case.anatomy(), pair.T_init, case.camera)
    np.testing.assert_array_equal(res.pose, pair.T_init)
    assert "polish_s" not in res.timings


def test_the_polish_is_on_in_bronchopt_and_off_without_the_refiner_and_in_the_papers_loop(bench):  # noqa: F811
    from bronchopt.register.pipeline import VARIANTS

    assert PipelineConfig().polish == PolishConfig() and PipelineConfig.paper().polish is None
    assert VARIANTS["bronchopt"]["refine"] and not VARIANTS["bronchopt-no-diffrend"]["refine"]
    # without the refiner (Table 3's "no DiffRend" rows) an accepted head step is not polished
    enc, head = _random("poseopt", seed=1)
    frame, case, pair = _oracle_frame(bench)
    pipe = BronchOptPipeline(enc, head, 32, PipelineConfig(refine=False, depth="oracle", polish=PolishConfig(),
                                                           verifier=registration_verifier(max_score=np.inf)))
    res = pipe.register(frame, case.anatomy(), pair.T_init, case.camera)
    assert not np.array_equal(res.pose, pair.T_init)  # the head's step was accepted
    assert "polish_s" not in res.timings


def test_the_pipeline_polishes_an_accepted_pose_and_its_score_falls(bench):  # noqa: F811
    enc, head = _random("poseopt", seed=0)
    verifier = registration_verifier(max_score=np.inf)
    runs = {}
    for name, p in (("off", None), ("on", PolishConfig())):
        pipe = BronchOptPipeline(enc, head, 32, PipelineConfig(refiner=FAST_REFINER, verifier=verifier, polish=p),
                                 estimator=shading_depth)
        runs[name] = [pipe.register(frame, case.anatomy(), pair.T_init, case.camera)
                      for frame, case, pair in _frames(bench)]
    moved = 0
    for off, on in zip(runs["off"], runs["on"]):
        if np.array_equal(off.pose, off.trajectory[0]):  # kept T_init: nothing to polish
            continue
        moved += 1
        assert "polish_s" in on.timings
        assert on.score <= off.score
        np.testing.assert_array_equal(on.trajectory[-1], on.pose)
    assert moved > 0
