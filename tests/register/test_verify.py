"""The verifier: the true pose ranks first with the true depth, decisions keep the incumbent unless a
candidate beats it, frames with no evidence are recognised, and the DiffRend methods follow it."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from bronchopt.geometry.se3 import se3_exp
from bronchopt.register.base import Frame
from bronchopt.register.diffrend import DiffRendMethod
from bronchopt.register.refiner import Refiner, RefinerConfig
from bronchopt.register.verify import Evidence, Verifier, VerifierConfig
from tests.register.conftest import centerline_poses, true_depth

FAST = RefinerConfig(start_angles_rad=(), keep_starts=0, sizes=(24, 48), steps=(3, 2))


@pytest.fixture(scope="module")
def verifier(small_case, renderer):
    return Verifier(Refiner(renderer, small_case.sdf).scene)


def _perturbed(T: np.ndarray, n: int, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    xi = np.concatenate([rng.uniform(-2.0, 2.0, (n, 3)), rng.uniform(-0.2, 0.2, (n, 3))], axis=1)
    return T[None] @ se3_exp(torch.tensor(xi)).numpy()


def test_the_true_pose_ranks_first_among_perturbed_candidates_with_the_true_depth(small_case, renderer, camera,
                                                                                  verifier):
    for k, T_gt in enumerate(centerline_poses(small_case, n=3, seed=31)):
        d = true_depth(renderer, T_gt, camera)
        wrong = _perturbed(T_gt, 24, seed=k)
        scores = verifier.score(np.concatenate([T_gt[None], wrong]), Evidence(d, wrong[0]), camera)
        assert scores.shape == (25,) and np.isfinite(scores).all()
        assert int(np.argmin(scores)) == 0
        # one batch equals one-by-one
        np.testing.assert_allclose(verifier.score(wrong[3], Evidence(d, wrong[0]), camera), scores[4:5], rtol=1e-6)


def test_decide_keeps_the_incumbent_unless_a_candidate_scores_lower(small_case, renderer, camera, verifier):
    T_gt = centerline_poses(small_case, n=1, seed=32)[0]
    d = true_depth(renderer, T_gt, camera)
    wrong = _perturbed(T_gt, 4, seed=5)
    # the incumbent is the truth: every candidate scores worse, it stays, with no confidence
    stay = verifier.decide(np.concatenate([T_gt[None], wrong]), Evidence(d, T_gt), camera)
    assert stay.index == 0 and stay.confidence == 0.0
    np.testing.assert_array_equal(stay.pose, T_gt)
    # the incumbent is wrong and the truth is a candidate: it wins, with confidence
    move = verifier.decide(np.concatenate([wrong[:1], T_gt[None], wrong[1:]]), Evidence(d, wrong[0]), camera)
    assert move.index == 1 and 0.0 < move.confidence <= 1.0
    # a min_gain above the improvement keeps the incumbent
    strict = Verifier(verifier.scene, config=VerifierConfig(min_gain=10.0))
    assert strict.decide(np.stack([wrong[0], T_gt]), Evidence(d, wrong[0]), camera).index == 0


def test_a_depth_that_fits_no_candidate_keeps_T_init_and_a_good_one_still_moves(small_case, renderer, camera,
                                                                               verifier):
    T_gt = centerline_poses(small_case, n=1, seed=35)[0]
    wrong = _perturbed(T_gt, 4, seed=6)
    C = np.concatenate([wrong[:1], T_gt[None], wrong[1:]])
    # an estimate that is noise (no relation to the anatomy): some candidate still scores lowest, but
    # none fits well, so the gate keeps T_init with no confidence
    noise = np.exp(np.random.default_rng(2).normal(0.0, 1.0, (camera.height, camera.width)))
    bad = Evidence(noise, wrong[0])
    scores = verifier.score(C, bad, camera)
    assert scores.min() < scores[0] and scores.min() > verifier.config.max_score
    stay = verifier.decide(C, bad, camera)
    assert stay.index == 0 and stay.confidence == 0.0
    np.testing.assert_array_equal(stay.pose, wrong[0])
    # the true depth fits the true pose: the gate lets it move, with confidence
    move = verifier.decide(C, Evidence(true_depth(renderer, T_gt, camera), wrong[0]), camera)
    assert move.index == 1 and move.confidence > 0.5
    # the gate off: the noise estimate moves the pose
    ungated = Verifier(verifier.scene, config=VerifierConfig(max_score=np.inf))
    assert ungated.decide(C, bad, camera).index != 0
    with pytest.raises(ValueError):
        VerifierConfig(max_score=0.0)


def test_frames_without_evidence_are_recognised(verifier):
    d = np.ones((20, 20))
    rng = np.random.default_rng(0)
    textured = rng.integers(40, 200, (20, 20, 3), dtype=np.uint8)
    assert verifier.has_evidence(Evidence(d, np.eye(4), textured))
    assert verifier.has_evidence(Evidence(d, np.eye(4)))  # no image: the depth decides
    for value in (0, 128, 255):
        assert not verifier.has_evidence(Evidence(d, np.eye(4), np.full((20, 20, 3), value, np.uint8)))
    assert not verifier.has_evidence(Evidence(np.zeros((20, 20)), np.eye(4), textured))
    with pytest.raises(ValueError):
        VerifierConfig(noise=0.0)


@pytest.mark.parametrize("value", [0, 128, 255])
def test_a_blank_frame_returns_T_init_from_the_diffrend_methods(small_case, value):
    T = centerline_poses(small_case, n=1, seed=33)[0]
    frame = Frame("phantom3", 0, np.full((40, 40, 3), value, np.uint8))
    method = DiffRendMethod(FAST, estimator=lambda rgb: torch.ones(rgb.shape[0], *rgb.shape[2:]))
    from bronchopt.geometry.camera import DEFAULT_CAMERA

    res = method.register(frame, small_case, T, DEFAULT_CAMERA.resized(40, 40))
    np.testing.assert_array_equal(res.pose, T)
    assert res.confidence == 0.0 and len(res.trajectory) == 1


def test_diffrend_with_the_true_depth_is_judged_by_the_verifier(small_case, renderer, camera):
    T_gt = centerline_poses(small_case, n=1, seed=34)[0]
    d = true_depth(renderer, T_gt, camera)
    T0 = _perturbed(T_gt, 1, seed=9)[0]
    method = DiffRendMethod(FAST, depth="oracle")
    res = method.register(Frame("phantom3", 0, np.zeros((camera.height, camera.width, 3), np.uint8) + 1,
                                true_depth=d), small_case, T0, camera)
    # a near-black frame carries no evidence even with the true depth: T_init unchanged
    np.testing.assert_array_equal(res.pose, T0)
    rgb = np.random.default_rng(1).integers(30, 220, (camera.height, camera.width, 3), dtype=np.uint8)
    res = method.register(Frame("phantom3", 0, rgb, true_depth=d), small_case, T0, camera)
    parts, _ = method.parts_for(small_case)
    s = parts.verifier.score(np.stack([T0, res.pose]), Evidence(d, T0), camera)
    assert s[1] < s[0] and res.confidence > 0.5
    assert {"config", "weights"} == set(method.describe()) and method.describe()["weights"] == []


def test_every_builtin_method_describes_itself():
    import json

    from bronchopt.register.base import builtin_methods, make_method

    for name in builtin_methods():
        d = make_method(name).describe()
        assert set(d) == {"config", "weights"}
        json.dumps(d)  # JSON-serialisable provenance
        assert all(isinstance(w, str) for w in d["weights"])
    assert make_method("bronchopt").describe()["weights"][0].endswith("encoder.pt")
    # the depth estimate's test-time augmentation is part of the recorded settings
    from bronchopt.models.depth_net import DEFAULT_TTA

    assert make_method("bronchopt").describe()["config"]["depth_tta"] == DEFAULT_TTA
    assert make_method("diffrend-best").describe()["config"]["depth_tta"] == DEFAULT_TTA
    # the shipped depth estimate's files are recorded: the pipeline's router reads two networks
    from bronchopt.models.depth_net import LOOKS_CHECKPOINT, SHIPPED_CHECKPOINT

    assert make_method("diffrend-best").describe()["weights"] == [str(SHIPPED_CHECKPOINT)]
    assert make_method("bronchopt").describe()["weights"][-2:] == [str(SHIPPED_CHECKPOINT), str(LOOKS_CHECKPOINT)]
    assert make_method("bronchopt").describe()["config"]["depth_net"] == "looks"
    assert make_method("diffrend-oracle").describe()["config"]["depth_tta"] is None


def test_the_relative_gate_judges_the_best_candidate_against_the_frames_scale(small_case, renderer, camera,
                                                                               verifier):
    T_gt = centerline_poses(small_case, n=1, seed=33)[0]
    d = true_depth(renderer, T_gt, camera)
    wrong = _perturbed(T_gt, 1, seed=6)[0]
    C, ev = np.stack([wrong, T_gt]), Evidence(d, wrong)
    s_best = float(verifier.score(T_gt, ev, camera)[0])
    gated = Verifier(verifier.scene, config=VerifierConfig(max_score=np.inf, relative_gate=0.5))
    # the truth moves the pose when it scores below half the frame's scale, not when above
    assert gated.decide(C, ev, camera, scale=4.0 * s_best + 1e-9).index == 1
    assert gated.decide(C, ev, camera, scale=1.0 * s_best).index == 0
    # without a scale (no hypotheses scored) the gate is skipped; off (None) it ignores the scale
    assert gated.decide(C, ev, camera).index == 1
    ungated = Verifier(verifier.scene, config=VerifierConfig(max_score=np.inf))
    assert ungated.decide(C, ev, camera, scale=1e-12).index == 1
    with pytest.raises(ValueError):
        VerifierConfig(relative_gate=0.0)


def test_a_frames_evidence_check_and_targets_are_made_once_and_equal_fresh_ones(small_case, renderer, camera,
                                                                              monkeypatch):
    T_gt = centerline_poses(small_case, n=1, seed=36)[0]
    d = true_depth(renderer, T_gt, camera)
    C = np.concatenate([T_gt[None], _perturbed(T_gt, 5, seed=7)])
    rng = np.random.default_rng(1)
    ev = Evidence(d, C[1], rng.integers(40, 200, (camera.height, camera.width, 3), dtype=np.uint8))
    verifier = Verifier(Refiner(renderer, small_case.sdf).scene)
    checks, levels = [], []
    real_usable = Verifier._usable
    monkeypatch.setattr(Verifier, "_usable", lambda self, e: checks.append(e) or real_usable(self, e))
    import bronchopt.register.verify as verify_module
    real_level = verify_module.target_level
    monkeypatch.setattr(verify_module, "target_level", lambda *a, **k: levels.append(a[2]) or real_level(*a, **k))
    first = verifier.decide(C, ev, camera)
    again = verifier.decide(C, ev, camera)
    coarse = verifier.score(C, ev, camera, size=24)
    assert verifier.has_evidence(ev) and len(checks) == 1 and levels == [verifier.size, 24]
    np.testing.assert_array_equal(first.scores, again.scores)
    # the same numbers as a fresh verifier's, and a new evidence (another frame) is checked anew
    fresh = Verifier(verifier.scene)
    np.testing.assert_array_equal(fresh.score(C, ev, camera), first.scores)
    np.testing.assert_array_equal(fresh.score(C, ev, camera, size=24), coarse)
    blank = Evidence(d, C[1], np.full((camera.height, camera.width, 3), 128, np.uint8))
    assert not verifier.has_evidence(blank) and len(checks) == 2
    assert verifier.decide(C, blank, camera).index == 0


def test_no_candidate_beyond_the_trackers_bound_wins_even_with_a_known_score(small_case, renderer, camera):
    T_gt = centerline_poses(small_case, n=1, seed=9)[0]
    d = true_depth(renderer, T_gt, camera)
    T_far = T_gt.copy()
    T_far[:3, 3] += 3.0 * T_gt[:3, 0]  # T_init 3 mm off; the truth is 3 mm from it
    bounded = Verifier(Refiner(renderer, small_case.sdf).scene, RefinerConfig(max_translation_mm=2.0))
    free = Verifier(bounded.scene)
    ev = Evidence(d, T_far)
    assert np.isfinite(free.score(T_gt, ev, camera)).all()
    assert np.isinf(bounded.score(T_gt, ev, camera)).all()  # beyond 2 mm of T_init: inf
    np.testing.assert_array_equal(bounded.in_region(np.stack([T_far, T_gt]), T_far), [True, False])
    assert free.decide(np.stack([T_far, T_gt]), ev, camera).index == 1
    assert bounded.decide(np.stack([T_far, T_gt]), ev, camera).index == 0
    # a score known from elsewhere (the refiner's loss) does not get a pose past the bound either
    assert bounded.decide(np.stack([T_far, T_gt]), ev, camera, known=np.array([np.nan, 0.0])).index == 0
