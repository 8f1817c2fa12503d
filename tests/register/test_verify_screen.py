"""The verifier's coarse screen (`VerifierConfig.screen_size`, `screen_keep`): a decision with many
candidates scores them all at a coarse width, and only the best few (and always the incumbent) at full
size; with the true depth it still moves to the truth."""

from __future__ import annotations

import numpy as np
import pytest

from bronchopt.register.refiner import Refiner
from bronchopt.register.verify import Evidence, Verifier, VerifierConfig
from tests.register.conftest import centerline_poses, true_depth
from tests.register.test_verify_shading import _frame, _turned


@pytest.fixture(scope="module")
def scene(small_case, renderer):
    return Refiner(renderer, small_case.sdf).scene


def test_the_screen_keeps_the_best_few_and_scores_only_them_at_full_size(small_case, renderer, camera, scene,
                                                                        monkeypatch):
    T_gt = centerline_poses(small_case, n=1, seed=45)[0]
    T_init = _turned(T_gt, [0.3])[0]
    evidence = Evidence(true_depth(renderer, T_gt, camera), T_init, _frame(renderer, T_gt, camera))
    C = np.concatenate([T_init[None], _turned(T_gt, [-0.2, -0.1, 0.1, 0.2]), T_gt[None]])  # 14 candidates
    config = VerifierConfig(shading=0.3, screen_size=16, screen_keep=3)
    verifier = Verifier(scene, config=config)
    calls = []
    score = verifier.score
    monkeypatch.setattr(verifier, "score", lambda P, e, c, size=None: calls.append((len(P), size)) or score(P, e, c, size))
    decision = verifier.decide(C, evidence, camera)
    # all but the incumbent at the screen's width, then the incumbent and the 3 kept at full size
    assert calls == [(len(C) - 1, 16), (4, None)]
    coarse = Verifier(scene, config=config).score(C[1:], evidence, camera, size=16)
    kept = 1 + np.argsort(coarse, kind="stable")[:3]
    full = Verifier(scene, config=VerifierConfig(shading=0.3)).score(C, evidence, camera)
    expected = np.full(len(C), np.inf)
    expected[0], expected[kept] = full[0], full[kept]
    np.testing.assert_allclose(decision.scores, expected, rtol=1e-9)
    # the true depth still leads to the truth
    assert decision.index == len(C) - 1


def test_without_the_screen_or_with_few_candidates_every_candidate_is_scored_at_full_size(small_case, renderer,
                                                                                         camera, scene):
    T_gt = centerline_poses(small_case, n=1, seed=46)[0]
    T_init = _turned(T_gt, [0.2])[0]
    evidence = Evidence(true_depth(renderer, T_gt, camera), T_init, _frame(renderer, T_gt, camera))
    C = np.stack([T_init, T_gt, _turned(T_gt, [0.1])[0]])
    full = Verifier(scene, config=VerifierConfig(shading=0.3)).decide(C, evidence, camera).scores
    few = Verifier(scene, config=VerifierConfig(shading=0.3, screen_size=16, screen_keep=2)).decide(C, evidence, camera)
    np.testing.assert_allclose(few.scores, full, rtol=1e-9)
    assert np.isfinite(full).all()


@pytest.mark.parametrize("bad", [dict(screen_size=4), dict(screen_size=24, screen_keep=0)])
def test_bad_screen_settings_are_refused(bad):
    with pytest.raises(ValueError):
        VerifierConfig(**bad)
