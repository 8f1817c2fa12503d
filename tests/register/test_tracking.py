"""The track loop: the prior composition, acceptance gates, re-anchoring and smoothing, with fake methods."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from bronchopt.errors import InputError
from bronchopt.eval.metrics import rotation_error_rad
from bronchopt.geometry.se3 import look_along
from bronchopt.register.base import RegistrationResult
from bronchopt.register.tracking import TrackingConfig, blend_toward, prior_pose, track_frames


def _pose(rotvec, t) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = Rotation.from_rotvec(rotvec).as_matrix()
    T[:3, 3] = t
    return T


def test_prior_composition_on_known_poses():
    E_prev, E_cur = _pose([0.1, 0.2, -0.3], [5, 1, 2]), _pose([0.15, 0.1, -0.2], [6, 2, 1])
    # with no correction so far the prior is the tracker pose itself
    assert np.allclose(prior_pose(E_prev, E_prev, E_cur), E_cur)
    # a rigid world correction C of the previous pose carries over: T_prev = C E_prev -> prior = C E_cur
    C = _pose([0.0, 0.05, 0.02], [-2, 0.5, 1])
    assert np.allclose(prior_pose(C @ E_prev, E_prev, E_cur), C @ E_cur)
    # the explicit formula T_prev (E_prev^-1 E_cur)
    T_prev = _pose([0.3, 0, 0], [1, 1, 1])
    assert np.allclose(prior_pose(T_prev, E_prev, E_cur), T_prev @ np.linalg.inv(E_prev) @ E_cur)


def test_blend_toward_is_the_geodesic():
    A, B = _pose([0, 0, 0], [0, 0, 0]), _pose([0, 0, 0.4], [2, 0, 0])
    assert np.allclose(blend_toward(A, B, 0.0), A) and np.allclose(blend_toward(A, B, 1.0), B)
    M = blend_toward(A, B, 0.5)
    assert np.allclose(Rotation.from_matrix(M[:3, :3]).as_rotvec(), [0, 0, 0.2])


class _Shift:
    """Moves the prior by `shift` mm along world x and reports `confidence`."""

    def __init__(self, shift=0.0, confidence=float("nan"), direction=(1.0, 0.0, 0.0)):
        self.shift, self.confidence, self.inits = shift, confidence, []
        self.direction = np.asarray(direction, dtype=np.float64)

    def register(self, frame, case, T_init, camera):
        self.inits.append(T_init.copy())
        T = T_init.copy()
        T[:3, 3] += self.shift * self.direction
        return RegistrationResult(pose=T, trajectory=np.stack([T_init, T]), confidence=self.confidence)


def _line(case, n):
    b = max(case.tree.branches, key=lambda b: b.length)
    p = b.points[2:2 + n] if len(b.points) >= n + 2 else np.repeat(b.points[2:3], n, 0)
    fwd = torch.tensor(b.points[-1] - b.points[0])
    return np.stack([look_along(torch.tensor(q), fwd).numpy() for q in p])


def _run(case, camera, method, n=12,
         config=TrackingConfig(smoothing="none", anchor_axial_gain=1.0, tracker_pull=0.0, axial_pull=0.0)):
    E = _line(case, n)
    rgb = np.zeros((camera.height, camera.width, 3), np.uint8)
    return E, track_frames(lambda k: rgb, np.arange(n) / 10.0, E, case, camera, method, "fake", config)


def test_first_frame_from_the_tracker_then_the_prior(small_case, camera):
    m = _Shift(shift=0.2)
    E, recs = _run(small_case, camera, m)
    assert np.allclose(m.inits[0], E[0]) and recs[0].anchored
    for k in range(1, len(E)):  # each prior is the last corrected pose moved by the tracker's motion
        assert np.allclose(m.inits[k], prior_pose(recs[k - 1].pose, E[k - 1], E[k]))
        assert recs[k].accepted and not recs[k].anchored
    assert np.allclose(recs[-1].pose[0, 3] - E[-1][0, 3], 0.2 * len(E))  # corrections accumulate


def test_low_confidence_keeps_the_prior_and_reanchors(small_case, camera):
    m = _Shift(shift=0.5, confidence=0.01)  # below min_confidence
    E, recs = _run(small_case, camera, m, n=12, config=TrackingConfig(reanchor_after=4, min_confidence=0.1,
                                                                      anchor_axial_gain=1.0))
    assert not any(r.accepted for r in recs) and all(r.reason == "low confidence" for r in recs)
    assert [k for k, r in enumerate(recs) if r.anchored] == [0, 4, 8]
    assert all(np.allclose(r.pose, E[k]) for k, r in enumerate(recs))  # the tracker's motion only


def test_large_steps_are_refused(small_case, camera):
    _, recs = _run(small_case, camera, _Shift(shift=5.0), n=4, config=TrackingConfig(max_anchor_mm=6.0, max_step_mm=3.0))
    assert recs[0].accepted and [r.reason for r in recs[1:]] == ["step too large"] * 3


def test_smoothing_pulls_towards_the_prior(small_case, camera):
    _, recs = _run(small_case, camera, _Shift(shift=1.0), n=3, config=TrackingConfig(smoothing="blend",
                                                                                     smoothing_gain=0.5,
                                                                                     tracker_pull=0.0,
                                                                                     axial_pull=0.0))
    assert np.allclose(recs[1].pose[0, 3] - recs[1].prior[0, 3], 0.5)


def test_oracle_methods_are_refused(small_case, camera):
    m = _Shift()
    m.needs_true_depth = True
    with pytest.raises(InputError):
        _run(small_case, camera, m, n=2)


def test_corrections_beyond_the_tracker_budget_are_refused(small_case, camera):
    # 0.4 mm per frame accumulates past a 1 mm budget: rejected, then the carried prior re-anchors
    cfg = TrackingConfig(smoothing="none", max_correction_mm=1.0, reanchor_after=100)
    E, recs = _run(small_case, camera, _Shift(shift=0.4), n=8, config=cfg)
    assert [r.accepted for r in recs[:3]] == [True, True, False] and recs[2].reason == "far from the tracker"
    assert all(np.linalg.norm(r.pose[:3, 3] - e[:3, 3]) <= 1.0 + 1e-9 for r, e in zip(recs, E))


def test_track_refiner_is_a_builtin_method():
    from bronchopt.register.base import available_methods, make_method
    from bronchopt.register.diffrend import DiffRendMethod

    assert "track-refiner" in available_methods()
    m = make_method("track-refiner")
    assert isinstance(m, DiffRendMethod) and m.config.start_angles_rad == ()


def test_into_lumen_moves_the_centre_inside_and_keeps_the_rotation(small_case):
    from bronchopt.register.tracking import into_lumen

    b = max(small_case.tree.branches, key=lambda b: b.length)
    i = len(b.points) // 2
    tangent = b.points[i + 1] - b.points[i - 1]
    normal = np.cross(tangent, [0.3, 0.5, 0.8])
    normal /= np.linalg.norm(normal)
    T = _pose([0.2, -0.1, 0.3], b.points[i] + (b.radius[i] + 1.5) * normal)  # 1.5 mm outside the wall
    assert small_case.sdf.sample(T[:3, 3]) > 0
    margin = min(1.0, 0.5 * b.radius[i])
    M = into_lumen(T, small_case.sdf, margin)
    assert small_case.sdf.sample(M[:3, 3]) <= -margin + 0.1
    assert np.allclose(M[:3, :3], T[:3, :3]) and np.linalg.norm(M[:3, 3] - T[:3, 3]) < b.radius[i] + 1.5
    inside = _pose([0, 0, 0], b.points[i])  # already deep enough: unchanged
    assert np.array_equal(into_lumen(inside, small_case.sdf, margin), inside)


def test_kept_poses_are_projected_into_the_lumen(small_case, camera):
    # a method that pushes the pose across the airway, 1 mm a frame, walks it to the wall
    b = max(small_case.tree.branches, key=lambda b: b.length)
    side = np.cross(b.points[-1] - b.points[0], [0.3, 0.5, 0.8])
    side /= np.linalg.norm(side)
    cfg = dict(smoothing="none", max_step_mm=5.0, max_correction_mm=100.0, reanchor_after=100)
    n = int(b.radius.max()) + 4
    _, off = _run(small_case, camera, _Shift(shift=1.0, direction=side), n=n,
                  config=TrackingConfig(lumen_margin_mm=None, **cfg))
    assert max(small_case.sdf.sample(r.pose[:3, 3]) for r in off) > -1.0  # without it: within 1 mm of the wall
    _, recs = _run(small_case, camera, _Shift(shift=1.0, direction=side), n=n,
                   config=TrackingConfig(lumen_margin_mm=1.0, **cfg))
    assert all(small_case.sdf.sample(r.pose[:3, 3]) <= -1.0 + 0.05 for r in recs)


def test_damp_axial_scales_only_the_axial_correction():
    from bronchopt.register.tracking import damp_axial

    prior, reg = _pose([0, 0, 0], [0, 0, 0]), _pose([0, 0, 0.1], [1.0, 2.0, 3.0])
    axis = np.array([0.0, 0.0, 1.0])
    D = damp_axial(reg, prior, axis, 0.25)
    assert np.allclose(D[:3, 3], [1.0, 2.0, 0.75]) and np.allclose(D[:3, :3], reg[:3, :3])
    assert np.allclose(damp_axial(reg, prior, -axis, 0.25), D)  # the tangent's sign does not matter
    assert np.allclose(damp_axial(reg, prior, axis, 1.0), reg)


def test_anchored_frames_drop_the_axial_correction(small_case, camera):
    from bronchopt.register.tracking import CenterlineAxes

    E = _line(small_case, 3)
    axis = CenterlineAxes(small_case.tree).tangent(E[0][:3, 3])
    side = np.cross(axis, [0.3, 0.5, 0.8])
    side /= np.linalg.norm(side)
    direction = (axis + side) / np.sqrt(2)  # half along the airway, half across it
    _, recs = _run(small_case, camera, _Shift(shift=1.0, direction=direction), n=3,
                   config=TrackingConfig(smoothing="none", tracker_pull=0.0, axial_pull=0.0))
    step0 = recs[0].pose[:3, 3] - recs[0].prior[:3, 3]
    assert abs(step0 @ axis) < 1e-9 and np.isclose(step0 @ side, 1 / np.sqrt(2))  # anchor: across only
    step1 = recs[1].pose[:3, 3] - recs[1].prior[:3, 3]
    assert np.allclose(step1, direction)  # later frames keep the whole correction


def test_register_hz_registers_every_other_frame_and_carries_the_prior(small_case, camera):
    m = _Shift(shift=0.2)  # frames at 10 fps, registration at most 5 times a second
    E, recs = _run(small_case, camera, m, n=8, config=TrackingConfig(smoothing="none", anchor_axial_gain=1.0,
                                                                     register_hz=5.0))
    assert len(m.inits) == 4 and [r.reason for r in recs[1::2]] == ["not registered"] * 4
    for k in range(1, 8, 2):  # a skipped frame is its prior: the last pose moved by the tracker's motion
        assert np.allclose(recs[k].pose, prior_pose(recs[k - 1].pose, E[k - 1], E[k]))
    assert not any(r.anchored for r in recs[1:])  # skipped frames do not count towards re-anchoring


def test_damp_rotation_keeps_the_centre_and_part_of_the_turn():
    from bronchopt.register.tracking import damp_rotation

    prior, reg = _pose([0, 0, 0], [0, 0, 0]), _pose([0, 0, 0.4], [1.0, -2.0, 0.5])
    D = damp_rotation(reg, prior, 0.5)
    assert np.allclose(D[:3, 3], reg[:3, 3])
    assert np.allclose(Rotation.from_matrix(D[:3, :3]).as_rotvec(), [0, 0, 0.2])
    assert np.allclose(damp_rotation(reg, prior, 1.0), reg)
    assert np.allclose(damp_rotation(reg, prior, 0.0)[:3, :3], prior[:3, :3])


def test_cli_leaves_the_tracking_defaults_to_the_config():
    from bronchopt.cli import build_parser

    args = build_parser().parse_args(["track", "SEQ", "--out", "OUT"])
    assert args.min_confidence is None and args.reanchor_after is None and args.smoothing is None


def _translation_judge(target):
    """A hand-built verifier that observes only the camera centre: score = 1e-3 + |c - target|^2 / 100."""
    return lambda P: 1e-3 + np.square(np.asarray(P)[:, :3, 3] - target).sum(-1) / 100.0


def test_the_gate_keeps_the_priors_rotation_when_the_evidence_does_not_observe_it():
    from bronchopt.register.tracking import gate_correction

    prior, reg = _pose([0, 0, 0], [0, 0, 0]), _pose([0, 0.05, 0], [1.0, 0.0, 0.0])
    judge = _translation_judge(reg[:3, 3])  # the rotation changes no score: unobserved
    T, keep_rot, keep_ax = gate_correction(reg, prior, judge, None, 0.5, None)
    assert not keep_rot and keep_ax
    assert np.allclose(T[:3, :3], prior[:3, :3]) and np.allclose(T[:3, 3], reg[:3, 3])

    def observing(P):  # the same, plus the rotation away from the result's: observed
        P = np.asarray(P)
        return judge(P) + np.array([rotation_error_rad(p, reg) for p in P])
    T, keep_rot, _ = gate_correction(reg, prior, observing, None, 0.5, None)
    assert keep_rot and np.allclose(T, reg)
    # None keeps, inf never keeps, whatever the evidence
    assert gate_correction(reg, prior, judge, None, None, None)[1]
    assert not gate_correction(reg, prior, observing, None, float("inf"), None)[1]


def test_the_gate_undoes_an_unobserved_axial_step():
    from bronchopt.register.tracking import gate_correction

    axis = np.array([0.0, 0.0, 1.0])
    prior, reg = _pose([0, 0, 0], [0, 0, 0]), _pose([0, 0, 0], [1.0, 0.0, 2.0])

    def flat_along_axis(P):  # observes x and y only: a tube along z
        c = np.asarray(P)[:, :3, 3]
        return 1e-3 + np.square(c[:, :2] - reg[:2, 3]).sum(-1) / 100.0
    T, _, keep_ax = gate_correction(reg, prior, flat_along_axis, axis, None, 0.1)
    assert not keep_ax and np.allclose(T[:3, 3], [1.0, 0.0, 0.0])
    T, _, keep_ax = gate_correction(reg, prior, _translation_judge(reg[:3, 3]), axis, None, 0.1)
    assert keep_ax and np.allclose(T, reg)


class _TurnWithJudge(_Shift):
    """Moves the prior 0.3 mm along x and turns it 0.05 rad; its verifier sees only the centre."""

    def register(self, frame, case, T_init, camera):
        r = super().register(frame, case, T_init, camera)
        r.pose[:3, :3] = r.pose[:3, :3] @ Rotation.from_rotvec([0, 0.05, 0]).as_matrix()
        self._target = r.pose[:3, 3].copy()
        return r

    def judge(self):
        return _translation_judge(self._target)


def test_the_loop_with_the_rotation_gate_keeps_the_trackers_rotation(small_case, camera):
    cfg = dict(smoothing="none", anchor_axial_gain=1.0, rotation_gain=1.0, rotation_mean=None, tracker_pull=0.0,
               axial_pull=0.0)
    E, off = _run(small_case, camera, _TurnWithJudge(shift=0.3), n=4,
                  config=TrackingConfig(rotation_gate=None, **cfg))
    assert rotation_error_rad(off[-1].pose, E[-1]) > 0.1  # without the gate the turns accumulate
    E, recs = _run(small_case, camera, _TurnWithJudge(shift=0.3), n=4,
                   config=TrackingConfig(rotation_gate=0.5, **cfg))
    assert all(r.accepted for r in recs)
    assert all(rotation_error_rad(r.pose, e) < 1e-9 for r, e in zip(recs, E))  # the tracker's rotation
    assert np.allclose(recs[-1].pose[0, 3] - E[-1][0, 3], 0.3 * 4)  # the translation corrections stay
    # the default (session 4) keeps the tracker's rotation whatever the verifier says
    E, dflt = _run(small_case, camera, _TurnWithJudge(shift=0.3), n=4,
                   config=TrackingConfig(smoothing="none", anchor_axial_gain=1.0, tracker_pull=0.0, axial_pull=0.0))
    assert all(rotation_error_rad(r.pose, e) < 1e-9 for r, e in zip(dflt, E))


class _NoisyTurn(_Shift):
    """Returns the tracker's rotation turned by `angles[k]` about world y (a noisy measurement of a
    fixed offset), the centre moved 0.1 mm along x."""

    def __init__(self, E, angles):
        super().__init__(shift=0.1)
        self.E, self.angles = E, angles

    def register(self, frame, case, T_init, camera):
        r = super().register(frame, case, T_init, camera)
        turn = Rotation.from_rotvec([0, self.angles[frame.frame_id], 0]).as_matrix()
        r.pose[:3, :3] = turn @ self.E[frame.frame_id][:3, :3]
        return r


def test_rotation_mean_averages_the_measured_rotations(small_case, camera):
    n, offset = 4, 0.05
    angles = offset + 0.04 * np.array([1, -1, 1, -1])  # the mean of the four is the offset
    E = _line(small_case, n)
    cfg = dict(smoothing="none", anchor_axial_gain=1.0, tracker_pull=0.0)
    _, recs = _run(small_case, camera, _NoisyTurn(E, angles), n=n, config=TrackingConfig(rotation_mean=100, **cfg))
    for k in range(n):  # each pose's rotation is the mean of the measurements so far
        mean = Rotation.from_rotvec([0, angles[:k + 1].mean(), 0]).as_matrix() @ E[k][:3, :3]
        assert rotation_error_rad(recs[k].pose, np.block([[mean, E[k][:3, 3:]], [0, 0, 0, 1]])) < 1e-6
    _, gain = _run(small_case, camera, _NoisyTurn(E, angles), n=n,
                   config=TrackingConfig(rotation_mean=None, **cfg))  # rotation_gain 0.5 instead
    true = np.block([[Rotation.from_rotvec([0, offset, 0]).as_matrix() @ E[-1][:3, :3], E[-1][:3, 3:]], [0, 0, 0, 1]])
    assert rotation_error_rad(recs[-1].pose, true) < 1e-6 < 0.01 < rotation_error_rad(gain[-1].pose, true)
    # a memory of 1 keeps each frame's own measurement
    _, last = _run(small_case, camera, _NoisyTurn(E, angles), n=n, config=TrackingConfig(rotation_mean=1, **cfg))
    assert abs(rotation_error_rad(last[-1].pose, E[-1]) - abs(angles[-1])) < 1e-6


class _AxialWithJudge(_Shift):
    """Moves the prior 1 mm along the airway's axis at the prior (`CenterlineAxes`); its verifier sees
    the centre only across that axis (or wholly, `observes_axis`), with the result's centre the best."""

    def __init__(self, case, observes_axis):
        from bronchopt.register.tracking import CenterlineAxes

        super().__init__(shift=1.0)
        self.axes, self.observes_axis = CenterlineAxes(case.tree), observes_axis

    def register(self, frame, case, T_init, camera):
        self.direction = self.axis = self.axes.tangent(T_init[:3, 3])
        r = super().register(frame, case, T_init, camera)
        self._target = r.pose[:3, 3].copy()
        return r

    def judge(self):
        def score(P):
            d = np.asarray(P)[:, :3, 3] - self._target
            if not self.observes_axis:
                d = d - (d @ self.axis)[:, None] * self.axis
            return np.round(1e-3 + np.square(d).sum(-1) / 100.0, 12)  # no rounding noise along the axis
        return score


def test_the_default_loop_undoes_an_axial_step_the_verifier_does_not_see(small_case, camera):
    cfg = TrackingConfig(smoothing="none", anchor_axial_gain=1.0, tracker_pull=0.0,  # the default axial gate (0)
                         axial_pull=0.0)
    m = _AxialWithJudge(small_case, observes_axis=False)
    _, blind = _run(small_case, camera, m, n=3, config=cfg)
    assert np.allclose(blind[0].pose[:3, 3] - blind[0].prior[:3, 3], m.axes.tangent(blind[0].prior[:3, 3]))
    assert np.allclose(blind[1].pose[:3, 3], blind[1].prior[:3, 3])  # anchors are not gated, later frames are
    m = _AxialWithJudge(small_case, observes_axis=True)
    _, seen = _run(small_case, camera, m, n=3, config=cfg)
    assert np.allclose(seen[1].pose[:3, 3] - seen[1].prior[:3, 3], m.axes.tangent(seen[1].prior[:3, 3]))


def test_tracker_pull_bounds_the_carried_correction(small_case, camera):
    # a method that moves every prior by 0.5 mm: without the pull the corrections pile up (0.5 mm a
    # frame); with a pull p towards the tracker the offset o_k = (1 - p)(o_{k-1} + s) settles at (1 - p) s / p
    cfg = dict(smoothing="none", anchor_axial_gain=1.0, lumen_margin_mm=None, max_correction_mm=100.0,
               axial_pull=0.0)
    E, free = _run(small_case, camera, _Shift(shift=0.5), n=14, config=TrackingConfig(tracker_pull=0.0, **cfg))
    assert np.isclose(free[-1].pose[0, 3] - E[-1][0, 3], 0.5 * 14)
    E, pulled = _run(small_case, camera, _Shift(shift=0.5), n=14, config=TrackingConfig(tracker_pull=0.5, **cfg))
    assert np.isclose(pulled[-1].pose[0, 3] - E[-1][0, 3], 0.5, atol=1e-3)
    with pytest.raises(ValueError):
        TrackingConfig(tracker_pull=1.5)


def test_axial_pull_bounds_only_the_carried_correction_along_the_airway(small_case, camera):
    # a method that moves every prior 0.1 mm along the airway and 0.1 mm across it: with `axial_pull` p
    # the axial offset o_k = (1 - p)(o_{k-1} + s) settles at (1 - p) s / p; the offset across the axis
    # still piles up (only `tracker_pull` bounds that)
    from bronchopt.register.tracking import CenterlineAxes

    E = _line(small_case, 14)
    axes = CenterlineAxes(small_case.tree)
    axis = axes.tangent(E[-1][:3, 3])                                   # where the offsets are compared
    side = np.cross(axis, axes.tangent(E[0][:3, 3]))                   # across every tangent on the way
    side = side / np.linalg.norm(side) if np.linalg.norm(side) > 1e-6 else np.cross(axis, [0.3, 0.5, 0.8])
    side /= np.linalg.norm(side)
    cfg = dict(smoothing="none", anchor_axial_gain=1.0, lumen_margin_mm=None, max_correction_mm=100.0,
               tracker_pull=0.0)
    for p, axial_end in ((0.0, 0.1 * 14), (0.5, 0.1)):
        E, recs = _run(small_case, camera, _Shift(shift=0.1, direction=axis + side), n=14,
                       config=TrackingConfig(axial_pull=p, **cfg))
        offset = recs[-1].pose[:3, 3] - E[-1][:3, 3]
        assert abs(axes.tangent(recs[-1].pose[:3, 3]) @ axis) > 0.999      # still the same airway
        assert np.isclose(offset @ axis, axial_end, atol=0.01)
        assert np.isclose(offset @ side, 0.1 * 14, atol=0.01)
    assert TrackingConfig().axial_pull == 0.05                          # the default (session 7)


def test_unmeasured_lumen_projections_are_not_carried(small_case, camera):
    # the tracker swings out through the wall and back; a method that never moves the pose measures
    # nothing. Carried (sessions 2-3), each projection becomes part of the correction and the pose ends
    # away from the tracker; not carried, the output is the projected tracker pose and ends on it
    b = max(small_case.tree.branches, key=lambda b: b.length)
    i = len(b.points) // 2
    side = np.cross(b.points[i + 1] - b.points[i - 1], [0.3, 0.5, 0.8])
    side /= np.linalg.norm(side)
    swing = np.concatenate([np.linspace(0, b.radius[i] + 2.0, 8), np.linspace(b.radius[i] + 2.0, 0, 8)])
    E = np.stack([_pose([0, 0, 0], b.points[i] + s * side) for s in swing])
    rgb = np.zeros((camera.height, camera.width, 3), np.uint8)
    cfg = dict(smoothing="none", anchor_axial_gain=1.0, lumen_margin_mm=0.5, max_correction_mm=100.0,
               max_step_mm=100.0)
    runs = {carry: track_frames(lambda k: rgb, np.arange(len(E)) / 10.0, E, small_case, camera, _Shift(0.0),
                                "fake", TrackingConfig(lumen_carry=carry, **cfg)) for carry in (True, False)}
    for recs in runs.values():  # the output is in the lumen either way
        assert all(small_case.sdf.sample(r.pose[:3, 3]) <= -0.5 + 0.05 for r in recs)
    assert np.linalg.norm(runs[True][-1].pose[:3, 3] - E[-1][:3, 3]) > 0.5
    assert np.allclose(runs[False][-1].pose, E[-1])


def test_the_two_sided_axial_test_keeps_only_a_pinned_position():
    from bronchopt.register.tracking import gate_correction

    axis = np.array([0.0, 0.0, 1.0])
    prior, reg = _pose([0, 0, 0], [0, 0, 0]), _pose([0, 0, 0], [1.0, 0.0, 2.0])

    def slope_along_axis(P):  # the score keeps falling along +z past the result: a biased pull, no minimum
        c = np.asarray(P)[:, :3, 3]
        return 1.0 + np.square(c[:, :2] - reg[:2, 3]).sum(-1) / 100.0 - 0.01 * c[:, 2]

    # the one-sided test keeps the step (the result scores better than without it); the two-sided does not
    assert gate_correction(reg, prior, slope_along_axis, axis, None, 0.0)[2]
    T, _, keep_ax = gate_correction(reg, prior, slope_along_axis, axis, None, 0.0, axial_probe_mm=1.0)
    assert not keep_ax and np.allclose(T[:3, 3], [1.0, 0.0, 0.0])
    # a minimum at the result pins it: kept, whether the rotation is gated or forced to the prior's
    for rotation_gate in (None, 0.5, float("inf")):
        T, _, keep_ax = gate_correction(reg, prior, _translation_judge(reg[:3, 3]), axis, rotation_gate, 0.0,
                                        axial_probe_mm=1.0)
        assert keep_ax and np.allclose(T[:3, 3], reg[:3, 3])
    # a minimum 0.8 mm past the result: the probe 1 mm back scores worse, the probe 1 mm on better
    T, _, keep_ax = gate_correction(reg, prior, _translation_judge(reg[:3, 3] + [0, 0, 0.8]), axis, None, 0.0,
                                    axial_probe_mm=1.0)
    assert not keep_ax
    with pytest.raises(ValueError):
        TrackingConfig(axial_probe_mm=0.0)


def test_score_hessian_of_a_quadratic_score():
    from bronchopt.register.tracking import score_hessian

    A = np.array([[2.0, 0.5, 0.0], [0.5, 1.0, -0.3], [0.0, -0.3, 0.2]])
    c0 = np.array([1.0, -2.0, 0.5])
    T = _pose([0.1, 0.2, 0.0], c0 + [0.3, 0.0, -0.2])

    def judge(P):
        d = np.asarray(P)[:, :3, 3] - c0
        return 0.01 + 0.5 * np.einsum("ni,ij,nj->n", d, A, d)

    H, s = score_hessian(T, judge)
    assert np.allclose(H, A, atol=1e-9) and np.isclose(s, judge(T[None])[0])


def test_fusion_keeps_the_observed_directions_and_the_priors_elsewhere():
    from bronchopt.register.tracking import fuse_translation

    prior, reg = _pose([0, 0, 0], [0, 0, 0]), _pose([0, 0.05, 0], [1.0, 1.0, 1.0])
    H = np.diag([1e6, 0.0, -3.0])  # x sharply observed, y flat, z curved the wrong way (not observed)
    T = fuse_translation(reg, prior, H, residual=0.01, sigma_mm=2.0)
    assert np.allclose(T[:3, 3], [1.0, 0.0, 0.0], atol=1e-4) and np.allclose(T[:3, :3], reg[:3, :3])
    # equal information: half-way; a larger prior sigma leans to the registration
    half = fuse_translation(reg, prior, np.eye(3) * 0.25 * 0.01, residual=0.01, sigma_mm=2.0)
    assert np.allclose(half[:3, 3], [0.5, 0.5, 0.5])
    loose = fuse_translation(reg, prior, np.eye(3) * 0.25 * 0.01, residual=0.01, sigma_mm=20.0)
    assert np.all(loose[:3, 3] > 0.99)
    assert np.allclose(fuse_translation(reg, prior, np.full((3, 3), np.nan), 0.01, 2.0)[:3, 3], 0.0)
    with pytest.raises(ValueError):
        TrackingConfig(fusion_sigma_mm=0.0)


def test_the_loop_with_fusion_damps_an_unobserved_step(small_case, camera):
    class FlatJudge(_Shift):  # moves every prior 0.5 mm; its verifier's score does not see the step
        def judge(self):
            return lambda P: np.full(len(P), 0.01)

    cfg = dict(smoothing="none", anchor_axial_gain=1.0, lumen_margin_mm=None, max_correction_mm=100.0,
               tracker_pull=0.0, axial_pull=0.0, axial_gate=None, rotation_gate=None, register_hz=None)
    E, free = _run(small_case, camera, FlatJudge(shift=0.5), n=6, config=TrackingConfig(**cfg))
    assert np.isclose(free[-1].pose[0, 3] - E[-1][0, 3], 0.5 * 6)
    # with fusion a flat score is no measurement: only the anchor's step stays
    E, fused = _run(small_case, camera, FlatJudge(shift=0.5), n=6, config=TrackingConfig(fusion_sigma_mm=2.0, **cfg))
    assert np.isclose(fused[-1].pose[0, 3] - E[-1][0, 3], 0.5, atol=1e-6)
