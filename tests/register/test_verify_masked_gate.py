"""The gate of a frame with a field-of-view mask (`VerifierConfig.masked_max_score`): such a frame's
best candidate moves only if its depth fit is at most that gate, whatever the other gates; a frame
without a mask keeps the other gates."""

from __future__ import annotations

import numpy as np
import pytest

from bronchopt.images import fov_disc
from bronchopt.register.verify import Evidence, Verifier, VerifierConfig
from tests.register.test_verify_look_gate import scene, setting  # noqa: F401 (fixtures)


def _disc(rgb: np.ndarray) -> np.ndarray:
    """(H, W) bool, a centred field of view a little smaller than the frame."""
    h, w = rgb.shape[:2]
    return fov_disc(h, w, (w - 1) / 2, (h - 1) / 2, 0.45 * min(h, w))


@pytest.fixture(scope="module")
def masked_setting(setting):
    """`test_verify_look_gate`'s frame, and the same frame behind a fiberscope's black surround."""
    T_gt, T_init, rgb, depth = setting
    scoped = rgb.copy()
    scoped[~_disc(rgb)] = 0
    return T_gt, T_init, rgb, scoped, depth


def test_a_black_surround_or_a_partial_mask_makes_a_frame_masked(scene, masked_setting):
    _, T_init, rgb, scoped, depth = masked_setting
    verifier = Verifier(scene)
    assert not verifier.masked(Evidence(depth, T_init, rgb))
    assert verifier.masked(Evidence(depth, T_init, scoped))  # detected whatever `fov`
    assert not verifier.masked(Evidence(depth, T_init, None))
    inside = _disc(rgb)
    assert verifier.masked(Evidence(depth, T_init, rgb, mask=inside))  # a sequence's calibrated disc
    assert not verifier.masked(Evidence(depth, T_init, rgb, mask=np.ones_like(inside)))  # it excludes nothing


@pytest.mark.parametrize("fit, term, frame, gate, moves", [
    (0.004, 0.0, "scoped", None, True),     # off: the shipped gate passes it
    (0.004, 0.0, "scoped", 0.002, False),   # on: a masked frame needs a fit within the stricter gate
    (0.0015, 0.0, "scoped", 0.002, True),
    (0.008, 0.0, "scoped", 0.02, True),     # and only that gate applies (not max_score 0.005)
    (0.004, 0.0, "plain", 0.002, True),     # a frame without a mask keeps the other gates
    (0.008, 0.02, "plain", 0.002, True),    # the look-aware gate included
    (0.008, 0.05, "plain", 0.002, False),
])
def test_the_masked_gate_decides_masked_frames_only(scene, camera, masked_setting, monkeypatch, fit, term, frame,
                                                     gate, moves):
    T_gt, T_init, rgb, scoped, depth = masked_setting
    verifier = Verifier(scene, config=VerifierConfig(shading=0.3, look_max_score=0.01, masked_max_score=gate))
    monkeypatch.setattr(verifier, "gate_terms", lambda *a: (fit, term))
    monkeypatch.setattr(verifier, "depth_fit", lambda *a: fit)
    evidence = Evidence(depth, T_init, scoped if frame == "scoped" else rgb)
    decision = verifier.decide(np.stack([T_init, T_gt]), evidence, camera)
    assert decision.index == (1 if moves else 0)
    assert (decision.confidence > 0) == moves


def test_the_masked_gate_judges_arrays_and_refuses_bad_values():
    cfg = VerifierConfig(look_max_score=0.01, masked_max_score=0.002)
    fit, term = np.array([0.001, 0.004, 0.008, np.nan]), np.array([0.0, 0.0, 0.0, 0.0])
    np.testing.assert_array_equal(cfg.passes_gates(fit, term, masked=True), [True, False, False, False])
    np.testing.assert_array_equal(cfg.passes_gates(fit, term), [True, True, True, False])
    for bad in (0.0, -1.0, float("nan")):
        with pytest.raises(ValueError):
            VerifierConfig(masked_max_score=bad)
