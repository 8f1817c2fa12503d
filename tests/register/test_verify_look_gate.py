"""The gate that knows the look (`VerifierConfig.look_max_score`): a frame whose brightness is what the
training look's light produces at the best pose takes a looser depth-fit gate; any other frame keeps
the strict one."""

from __future__ import annotations

import numpy as np
import pytest

from bronchopt.register.refiner import Refiner
from bronchopt.register.verify import Evidence, Verifier, VerifierConfig
from tests.register.conftest import centerline_poses, true_depth
from tests.register.test_verify_shading import _frame, _shading_only, _turned


@pytest.fixture(scope="module")
def scene(small_case, renderer):
    return Refiner(renderer, small_case.sdf).scene


@pytest.fixture(scope="module")
def setting(small_case, renderer, camera):
    T_gt = centerline_poses(small_case, n=1, seed=44)[0]
    T_init = _turned(T_gt, [0.3])[0]
    rgb = _frame(renderer, T_gt, camera)
    return T_gt, T_init, rgb, true_depth(renderer, T_gt, camera)


def test_gate_terms_are_the_depth_fit_and_the_unweighted_shading_term(scene, camera, setting):
    T_gt, T_init, rgb, depth = setting
    evidence = Evidence(depth, T_init, rgb)
    # whatever the shading's weight in the score, the term the gate reads is unweighted
    for weight in (0.0, 0.3):
        verifier = Verifier(scene, config=VerifierConfig(shading=weight, look_max_score=0.01))
        fit, term = verifier.gate_terms(T_gt, evidence, camera)
        np.testing.assert_allclose(fit, verifier.depth_fit(T_gt, evidence, camera), rtol=1e-9)
        reference = _shading_only(scene, VerifierConfig(shading=1.0), T_gt[None], evidence, camera)[0]
        np.testing.assert_allclose(term, reference, rtol=1e-5, atol=1e-7)
    # a frame without RGB never takes the looser gate
    assert Verifier(scene).gate_terms(T_gt, Evidence(depth, T_init, None), camera)[1] == np.inf


def test_a_training_look_frame_fits_the_light_and_a_relit_one_does_not(scene, camera, setting):
    T_gt, T_init, rgb, depth = setting
    verifier = Verifier(scene, config=VerifierConfig(look_max_score=0.01))
    term = verifier.gate_terms(T_gt, Evidence(depth, T_init, rgb), camera)[1]
    assert term <= verifier.config.look_max_shading
    # the same frame lit from the other side (its brightness turned upside down)
    relit = np.ascontiguousarray(rgb[::-1, ::-1])
    assert verifier.gate_terms(T_gt, Evidence(depth, T_init, relit), camera)[1] > verifier.config.look_max_shading


@pytest.mark.parametrize("fit, term, look, moves", [
    (0.004, 1.0, 0.01, True),     # the strict gate passes, whatever the light
    (0.008, 0.02, 0.01, True),    # looser gate, the light fits
    (0.008, 0.05, 0.01, False),   # looser gate, the light does not fit
    (0.012, 0.0, 0.01, False),    # beyond the looser gate
    (0.008, 0.0, None, False),    # the looser gate is off
])
def test_the_decision_takes_the_looser_gate_only_where_the_light_fits(scene, camera, setting, monkeypatch,
                                                                       fit, term, look, moves):
    T_gt, T_init, rgb, depth = setting
    verifier = Verifier(scene, config=VerifierConfig(shading=0.3, look_max_score=look))
    monkeypatch.setattr(verifier, "gate_terms", lambda *a: (fit, term))
    monkeypatch.setattr(verifier, "depth_fit", lambda *a: fit)
    decision = verifier.decide(np.stack([T_init, T_gt]), Evidence(depth, T_init, rgb), camera)
    assert decision.index == (1 if moves else 0)
    assert (decision.confidence > 0) == moves


@pytest.mark.parametrize("bad", [dict(look_max_score=0.0), dict(look_max_score=0.01, look_max_shading=-1.0)])
def test_bad_look_gate_settings_are_refused(bad):
    with pytest.raises(ValueError):
        VerifierConfig(**bad)


def test_the_gates_judge_arrays_as_the_decision_judges_one_pose():
    """`VerifierConfig.passes_gates` is the decision's own gate (the cases above), for arrays too."""
    fit = np.array([0.004, 0.008, 0.008, 0.012, np.nan])
    term = np.array([1.0, 0.02, 0.05, 0.0, 0.0])
    looks = VerifierConfig(look_max_score=0.01)
    np.testing.assert_array_equal(looks.passes_gates(fit, term), [True, True, False, False, False])
    np.testing.assert_array_equal(VerifierConfig().passes_gates(fit, term), [True, False, False, False, False])
    assert looks.passes_gates(0.008, 0.02) is True and looks.passes_gates(0.008, 0.02, max_score=0.001) is True
    assert VerifierConfig().passes_gates(0.008, 0.0, max_score=0.01) is True  # the gate in force
