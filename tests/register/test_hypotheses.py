"""Anatomy-aware hypotheses: near the tracked pose, on the centerline, along its tangent or T_init's
axis, deterministic for a seed, and the kept ones differ."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from bronchopt.geometry.se3 import rotation_angle
from bronchopt.register.hypotheses import HypothesisConfig, Hypotheses
from tests.register.conftest import centerline_poses


def test_hypotheses_are_near_proper_and_deterministic_for_a_seed(small_case):
    T0 = centerline_poses(small_case, n=1, seed=41)[0].copy()
    T0[:3, 3] += [1.5, -1.0, 0.5]
    cfg = HypothesisConfig(max_candidates=60, seed=3)
    a = Hypotheses(small_case.tree, cfg).candidates(T0)
    b = Hypotheses(small_case.tree, cfg).candidates(T0)
    np.testing.assert_array_equal(a, b)
    c = Hypotheses(small_case.tree, cfg.__class__(max_candidates=60, seed=4)).candidates(T0)
    assert a.shape == c.shape == (60, 4, 4) and not np.array_equal(a, c)
    assert (np.linalg.norm(a[:, :3, 3] - T0[:3, 3], axis=1) <= cfg.radius_mm + 1e-9).all()
    R = a[:, :3, :3]
    np.testing.assert_allclose(R.transpose(0, 2, 1) @ R, np.broadcast_to(np.eye(3), R.shape), atol=1e-9)
    np.testing.assert_allclose(np.linalg.det(R), 1.0, atol=1e-9)


def test_axes_follow_the_tangent_or_T_init(small_case):
    T0 = centerline_poses(small_case, n=1, seed=42)[0]
    hyp = Hypotheses(small_case.tree, HypothesisConfig(axes=("init",), rolls_rad=(0.0,)))
    C = hyp.candidates(T0)
    assert len(C) > 3
    np.testing.assert_allclose(C[:, :3, :3], np.broadcast_to(T0[:3, :3], C[:, :3, :3].shape), atol=1e-9)
    tan = Hypotheses(small_case.tree, HypothesisConfig(axes=("tangent",), rolls_rad=(0.0,))).candidates(T0)
    on_line = np.linalg.norm(hyp.graph.points[:, None] - tan[None, :, :3, 3], axis=-1).min(0)
    assert (on_line < 1e-9).all()


def test_select_keeps_the_best_that_differ(small_case):
    T0 = centerline_poses(small_case, n=1, seed=43)[0]
    hyp = Hypotheses(small_case.tree, HypothesisConfig(keep=3))
    C = hyp.candidates(T0)
    scores = np.linalg.norm(C[:, :3, 3] - T0[:3, 3], axis=1)  # nearest first
    kept = hyp.select(C, scores)
    assert len(kept) == 3
    np.testing.assert_array_equal(kept[0], C[int(np.argmin(scores))])
    for i in range(3):
        for j in range(i):
            far = np.linalg.norm(kept[i][:3, 3] - kept[j][:3, 3]) >= 1.0
            turned = float(rotation_angle(torch.from_numpy(kept[i]), torch.from_numpy(kept[j]))) >= 0.15
            assert far or turned
    with pytest.raises(ValueError):
        HypothesisConfig(axes=("sideways",))
    far_away = np.eye(4)
    far_away[:3, 3] = 1e4
    assert hyp.candidates(far_away).shape == (0, 4, 4)
