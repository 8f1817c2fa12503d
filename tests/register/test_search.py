"""The search of `diffrend-oracle` (hypotheses + refiner + verifier) recovers a far initial pose with the
true depth; the refiner's `select="final"` and the verifier's reuse of known scores change nothing
but the cost."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
import torch

from bronchopt.eval.metrics import rotation_error_rad, translation_error_mm
from bronchopt.geometry.se3 import se3_exp
from bronchopt.register.base import Frame
from bronchopt.register.diffrend import VARIANTS, DiffRendMethod
from bronchopt.register.refiner import Refiner, RefinerConfig
from bronchopt.register.verify import Evidence, Verifier
from tests.register.conftest import centerline_poses, true_depth


def _far(T: np.ndarray, trans_mm: float, rot_rad: float, seed: int) -> np.ndarray:
    """`T` moved by `trans_mm` across its optical axis and turned by `rot_rad` about a random axis."""
    rng = np.random.default_rng(seed)
    a = rng.uniform(0, 2 * np.pi)
    w = rng.normal(size=3)
    xi = np.r_[trans_mm * np.cos(a), trans_mm * np.sin(a), 0.0, rot_rad * w / np.linalg.norm(w)]
    return T @ se3_exp(torch.tensor(xi)).numpy()


def _rgb(shape, seed=0) -> np.ndarray:
    return np.random.default_rng(seed).integers(40, 200, (*shape, 3)).astype(np.uint8)


def test_the_search_recovers_a_far_pose_with_the_true_depth(small_case, camera):
    method = DiffRendMethod(**VARIANTS["diffrend-oracle"])
    for k, T_gt in enumerate(centerline_poses(small_case, n=3, seed=45)):
        d = true_depth(method.parts_for(small_case)[0].refiner.renderer, T_gt, camera)
        T0 = _far(T_gt, 3.0, 0.4, seed=k)
        frame = Frame(case=small_case.name, frame_id=k, rgb=_rgb(d.shape, k), true_depth=d)
        res = method.register(frame, small_case, T0, camera)
        assert translation_error_mm(res.pose, T_gt) <= 1.0 and rotation_error_rad(res.pose, T_gt) <= 0.05, k
        assert res.confidence > 0


def test_select_final_picks_among_T_init_and_the_finest_iterates(small_case, renderer, camera):
    cfg = RefinerConfig.search()
    assert cfg.select == "final"
    ref = Refiner(renderer, small_case.sdf, cfg)
    T_gt = centerline_poses(small_case, n=1, seed=42)[0]
    d = true_depth(renderer, T_gt, camera)
    T0 = _far(T_gt, 1.5, 0.1, seed=3)
    res = ref.refine(T0, d, camera)
    np.testing.assert_array_equal(res.trajectory[0], T0)
    np.testing.assert_allclose(res.losses[[0, -1]], ref.loss(np.stack([T0, res.pose]), d, camera), rtol=1e-5)
    known = np.isfinite(res.losses)
    assert res.losses[-1] == np.min(res.losses[known]) and res.losses[-1] < res.losses[0]
    assert translation_error_mm(res.pose, T_gt) < 0.3


def test_decide_renders_only_the_unknown_scores(small_case, renderer, camera):
    verifier = Verifier(Refiner(renderer, small_case.sdf).scene)
    T_gt = centerline_poses(small_case, n=1, seed=43)[0]
    d = true_depth(renderer, T_gt, camera)
    C = np.stack([_far(T_gt, 2.0, 0.1, seed=1), T_gt, _far(T_gt, 1.0, 0.05, seed=2)])
    ev = Evidence(d, C[0])
    full = verifier.decide(C, ev, camera)
    part = verifier.decide(C, ev, camera, known=np.array([full.scores[0], np.nan, full.scores[2]]))
    np.testing.assert_allclose(part.scores, full.scores, rtol=1e-6)
    assert part.index == full.index == 1
    # a known score is trusted as given (it is not rendered again)
    fake = verifier.decide(C, ev, camera, known=np.array([full.scores[0], np.nan, -1.0]))
    assert fake.index == 2


@pytest.mark.parametrize("name", ["diffrend-best", "diffrend-oracle"])
def test_the_hypothesis_methods_use_the_search_refiner(name):
    # the oracle keeps everything of the search but the contrast fit (the true depth has no power law)
    assert replace(VARIANTS[name]["config"], contrast_fit=0.0) == RefinerConfig.search(contrast_fit=0.0)
    assert (VARIANTS[name]["config"].contrast_fit > 0) == (name == "diffrend-best")
    assert RefinerConfig.search().prior_rot < RefinerConfig().prior_rot


def test_centerline_points_without_a_tangent_give_no_hypothesis(small_case):
    from bronchopt.register.hypotheses import Hypotheses

    hyp = Hypotheses(small_case.tree)
    T0 = centerline_poses(small_case, n=1, seed=47)[0]
    before = hyp.candidates(T0)
    hyp.graph.tangents[:] = 0.0  # as repeated points give (ATM_001 has some)
    assert np.isfinite(before).all() and len(before) > 0
    assert len(hyp.candidates(T0)) == 0


def test_the_refiner_losses_reused_as_scores_are_the_verifiers_scores(small_case, camera):
    """`CaseParts.scores_are_losses` lets the methods pass the refiner's losses of T_init and of its
    result to the verifier as known scores: they must be what the verifier would compute."""
    method = DiffRendMethod(**VARIANTS["diffrend-oracle"])
    parts = method.parts_for(small_case)[0]
    assert parts.scores_are_losses
    T_gt = centerline_poses(small_case, n=1, seed=44)[0]
    d = true_depth(parts.refiner.renderer, T_gt, camera)
    T0 = _far(T_gt, 2.0, 0.2, seed=5)
    ev = Evidence(d, T0)
    result = parts.refine(ev, camera)
    scores = parts.verifier.score(np.stack([T0, result.pose]), ev, camera)
    np.testing.assert_allclose(result.losses[[0, -1]], scores, rtol=1e-5)


def test_the_frames_scale_is_the_median_coarse_score_of_its_hypotheses(small_case, camera):
    method = DiffRendMethod(**VARIANTS["diffrend-oracle"])
    parts = method.parts_for(small_case)[0]
    T_gt = centerline_poses(small_case, n=1, seed=45)[0]
    ev = Evidence(true_depth(parts.refiner.renderer, T_gt, camera), _far(T_gt, 2.0, 0.2, seed=6))
    C = parts.hypotheses.candidates(ev.T_init)
    coarse = parts.verifier.score(C, ev, camera, size=parts.hypotheses.config.coarse_size)
    kept, scale = parts.starts(ev, camera)
    assert len(C) > 0 and kept is not None
    assert scale == pytest.approx(float(np.median(coarse[np.isfinite(coarse)])))
    assert parts.refine(ev, camera).scale == pytest.approx(scale)
    assert np.isnan(parts.refine(ev, camera, hypotheses=False).scale)


def test_the_methods_pass_the_frames_scale_to_the_relative_gate(small_case, camera):
    from bronchopt.register.verify import VerifierConfig

    T_gt = centerline_poses(small_case, n=1, seed=46)[0]
    T0 = _far(T_gt, 2.0, 0.2, seed=7)
    depth = true_depth(DiffRendMethod(**VARIANTS["diffrend-oracle"]).parts_for(small_case)[0].refiner.renderer,
                       T_gt, camera)
    frame = Frame(small_case.name, 0, _rgb(depth.shape), true_depth=depth)
    # no candidate can score below a billionth of the frame's scale: T_init stays
    strict = DiffRendMethod(**VARIANTS["diffrend-oracle"], verifier=VerifierConfig(relative_gate=1e-9))
    kept = strict.register(frame, small_case, T0, camera)
    np.testing.assert_array_equal(kept.pose, T0)
    assert kept.confidence == 0.0
    loose = DiffRendMethod(**VARIANTS["diffrend-oracle"], verifier=VerifierConfig(relative_gate=10.0))
    moved = loose.register(frame, small_case, T0, camera)
    assert translation_error_mm(moved.pose, T_gt) < translation_error_mm(T0, T_gt)
