"""Frame-to-frame tracking along a bronchoscopy sequence (`bronchopt track`, DESIGN §5 "Tracking").

Every frame is registered from a prior, the last corrected pose moved by the tracker's relative motion:

    T_prior_k = T_{k-1} · (E_{k-1}^-1 · E_k)                                  (`prior_pose`)

The first frame and every re-anchor start from the tracker pose itself (`T_prior = E_k`). A result is
*accepted* when the method's confidence is NaN (the method does not judge itself) or at least
`min_confidence`, its camera centre is inside the lumen (CT SDF < 0), and it moved the pose no more than
`max_step_mm` / `max_step_rad` from the prior (`max_anchor_mm` / `max_anchor_rad` on anchored frames,
where the tracker's whole registration error may have to be undone), and it lies within the tracker's
error budget (`max_correction_mm` / `max_correction_rad` from the tracker pose). A rejected frame keeps
its prior; `reanchor_after` rejected frames in a row, or a prior outside the tracker's error budget,
make the frame start from the tracker again. On an anchored frame the correction along the airway's
axis is not trusted (`anchor_axial_gain`): in a tube the depth does not fix it. Every prior and every
kept pose is moved into the lumen, `lumen_margin_mm` from the wall (`into_lumen`). The tracking refiner
fits the estimate's depth contrast (a power law) per pose and also starts along the optical axis
(`TRACK_REFINER`), because a wide tube fixes the position along it only by its far end. On later
frames the step along the axis is kept only where the verifier prefers it (`axial_gate`, `gate_correction`: the
method's own verifier, `judge()`, scores the result with and without it). The rotation is the
tracker's (`rotation_gate` inf): one frame's depth does not observe it, and the running mean of many
frames' rotations (`rotation_mean`, for methods without a verifier) is only as good as their bias,
which on a poor depth estimate is worse than the tracker. The loop carries the unprojected state
(`lumen_carry` False: a frame that nothing measured keeps the offset from the tracker the last
measurement set) and pulls it a little towards the tracker on every registered frame (`tracker_pull`),
so that biased corrections cannot carry the trajectory far from the tracker. Frames closer than `1 / register_hz`
to the last registered one keep their prior without being registered (throughput).

Smoothing (`smoothing="blend"`, the default) pulls each accepted pose towards its prior on SE(3),
`T = T_reg · exp(gain · log(T_reg^-1 · T_prior))`: a first-order filter whose motion model is the
tracker's relative motion (which a constant-velocity model would throw away).

The method sees the frame's RGB, the case (CT anatomy) and the prior; the loop never reads the
sequence's `depths/` or `gt.txt` (`Sequence.gt` is used only by the evaluation, after the loop).

`track-refiner` (the default method) is the DiffRend refiner with a single start: a good prior makes the
extra starts of `diffrend-best`, which exist to escape wrong basins at large initial errors, unneeded
(phantom sequences: ATE 1.13 / 1.19 mm from one start against 1.15 / 1.04 mm from nine, at 2.4x the
speed; `benchmarks/bench_tracking.py`).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, replace
from typing import Callable, Literal

import numpy as np
import torch

from bronchopt.anatomy.tree import unit_tangents
from bronchopt.config import check_literals
from bronchopt.errors import InputError
from bronchopt.eval.metrics import rotation_error_rad, translation_error_mm
from bronchopt.geometry.se3 import compose, inverse, se3_exp, se3_log
from bronchopt.register.base import Frame, Method, check_result

DEFAULT_METHOD = "track-refiner"


@dataclass(frozen=True)
class TrackingConfig:
    """Settings of the track loop (module docstring). Chosen on phantom sequences only."""

    min_confidence: float = 0.0
    """a result with confidence below this keeps the prior (NaN confidence is accepted). The verifier's
    confidence is 0 when it keeps the prior (the result is then the prior itself) and
    `1 - exp(-gain / noise)` otherwise. Session 1 chose 0.1 on three phantom sequences (ph100 seeds 1
    and 7, the demo's phantom 0; `benchmarks/results/track_confidence.txt`): at 0 or 0.05 the demo's bad
    trachea anchor (see `anchor_axial_gain`) was kept, and 0.1 let the frames after it re-anchor. With
    the anchor's axial step damped, 0 pays on all five phantom sequences of session 2 (mean ATE 1.16 mm
    against 1.45): a small gain is no sign that the prior drifted, and re-anchoring to the tracker after
    `reanchor_after` such frames threw the correction away (BENCHMARKS.md "Tracking, session 2")."""
    reanchor_after: int = 5
    """this many rejected frames in a row re-anchor the next frame to the tracker."""
    max_step_mm: float = 6.0
    """largest accepted correction of the prior's camera centre (mm) on a non-anchored frame. 6 (3
    until session 11) so that a start moved 6 mm along the axis (`TRACK_REFINER`'s `start_axial_mm`)
    can be kept; chosen with it (BENCHMARKS.md "Session 11")."""
    max_step_rad: float = 0.15
    """largest accepted rotation of the prior (rad) on a non-anchored frame."""
    max_anchor_mm: float = 15.0
    """largest accepted correction on an anchored frame (first frame, re-anchor)."""
    max_anchor_rad: float = 0.4
    """largest accepted rotation on an anchored frame."""
    max_correction_mm: float = 10.0
    """largest plausible distance (mm) between a corrected camera centre and the tracker's: the error
    budget of the tracker presets (registration up to ~4 mm, breathing 2.5 mm, drift, jitter) plus 3 mm
    of CT-to-body divergence. A result beyond it is rejected, and a prior beyond it re-anchors: vision
    that drifts along a featureless tube (where depth does not fix the position along the axis) is
    held within the tracker's error instead of running away."""
    max_correction_rad: float = 0.2
    """largest plausible rotation (rad) between a corrected pose and the tracker's (the presets' rotation
    errors are below 0.06 rad)."""
    smoothing: Literal["none", "blend"] = "blend"
    """`blend`: pull the accepted pose towards the prior by `smoothing_gain` on SE(3). It pays on the
    phantom sequences (`benchmarks/bench_tracking.py`, ph100 seeds 1 and 7 at 15 fps: ATE 1.13 -> 1.09
    and 1.19 -> 1.10 mm, max 3.81 -> 3.66 and 3.23 -> 2.73 mm, rotation 0.040 -> 0.038 and 0.054 ->
    0.049 rad), so it is the default."""
    smoothing_gain: float = 0.3
    """0 = no smoothing, 1 = the prior only."""
    anchor_axial_gain: float = 0.0
    """share of an anchored frame's correction along the airway's axis (the tangent of the centerline
    nearest the prior's camera centre) that is kept; the correction across the axis and the rotation
    are kept whole. In a tube the depth hardly fixes the position along the axis, and an anchor's
    large step can run along it (the demo's trachea: 5 -> 10 mm); the following frames then correct
    the axial error in small, blended steps where the anatomy shows it (near carinas). 1: off
    (session 1). Chosen on five phantom sequences (BENCHMARKS.md "Tracking, session 2"): 0 gave mean
    ATE 1.16 mm against 1.45 (session 1); damping every frame's axial correction (0.3) was worse."""
    rotation_gain: float = 0.5
    """(when `rotation_mean` is None, session 2) share of a result's rotation correction of the prior
    that is kept (before the gates; the translation is the result's): the tracker's rotation error is
    small (0.03-0.045 rad on the phantom sequences) and the loop's full rotation corrections were
    noisier than that (0.036-0.052 rad). On five
    phantom sequences (`benchmarks/results/track_prior_rotation.txt`) 0.5 lowered the mean rotation error
    0.044 -> 0.039 rad at the same ATE (1.17 mm); 0 (the tracker's rotation) gave 0.037 rad but 1.19 mm.
    1: off (session 1)."""
    register_hz: float | None = 15.0
    """register at most this often (per second of the sequence's time): a frame that comes sooner after
    the last registered one keeps its prior (reason `not registered`; it does not count towards
    re-anchoring). Anchored frames are always registered. None: every frame. A throughput setting: at
    30 fps 15 Hz registers every other frame, 2-3x the frames/s; on four 30-fps phantom sequences it
    cost 0.03-0.07 mm of ATE RMSE (1.00 -> 1.06, 1.16 -> 1.19, 1.20 -> 1.27, 1.25 -> 1.30 mm) and
    lowered the rotation error on three (`benchmarks/results/track_prior_rate.txt`); sequences at
    15 fps or less are registered on every frame."""
    rotation_mean: int | None = 20
    """the rotation as a running mean of the frames' rotation measurements (replaces `rotation_gain`):
    the n-th registered frame since the last anchor whose result moved the pose keeps `1 / min(n,
    rotation_mean)` of its rotation correction (the anchor its whole, n = 1), so that the rotation is
    the mean of the n results' rotations, and beyond `rotation_mean` frames an exponential mean over
    about that many (which follows slow drift). The tracker's rotation error is mostly fixed (the
    CT-to-patient registration) plus slow drift; one frame's rotation from the depth is noisier than
    that error (0.034-0.050 rad against the tracker's 0.027-0.045 on the phantom sequences), but the
    mean of many is not. On five phantom sequences (BENCHMARKS.md "Tracking, session 3") 20 with the
    axial gate gave a mean rotation error of 0.026 rad (tracker 0.037, session 2 0.039) at a mean ATE
    RMSE of 1.13 mm (session 2 1.17); no limit (a pure mean) 0.027 rad, 50 0.026. None: off (session 2:
    `rotation_gain`). A rejected result is no measurement."""
    rotation_gate: float | None = math.inf
    """the per-frame observability gate on the rotation (`gate_correction`): a result's rotation
    correction of the prior is kept only if undoing it (the result's camera centre with the prior's
    rotation) raises the verifier's score by more than this share of the result's own score (the
    frame's residual: the noise floor of the score on that frame); otherwise the prior's rotation is
    kept. `inf`: never (the tracker's rotation since the last anchor). None: off. Needs a method that
    offers its verifier (`judge()`, e.g. `track-refiner`); other methods keep every correction. Off:
    on five phantom sequences the score gain of a frame's rotation correction did not predict whether
    it was right (right on 26-71 % of the frames whatever the threshold, and the sum of the
    improvements negative on four of five; `benchmarks/bench_track_observability.py`), and the gates
    at 0 / 0.5 / 1 left the rotation above the tracker's on two to five of five sequences; `inf`
    equals the tracker's rotation (mean ATE 1.19 mm, rotation 0.037 rad). Session 4 made `inf` the
    default: with a depth estimate as biased as on real anatomy (phantom sequences under
    `benchmarks/noisy_depth.py`, SI 0.01) the running mean of the frames' rotations (`rotation_mean`)
    ended 1.7-4x above the tracker's rotation error (0.075-0.148 rad against 0.027-0.045), as it did
    on ATM_001 in session 3, and only the tracker's rotation was never worse than the tracker on all
    15 selection cells (BENCHMARKS.md "Tracking, session 4"). `rotation_mean` then applies only to
    methods without a verifier (`judge()`)."""
    axial_gate: float | None = 0.0
    """the same gate on the step along the airway's axis (the tangent of the centerline nearest the
    prior's camera centre) on non-anchored frames: the step is kept only if undoing it raises the score
    by more than this share of the result's score; at 0, only if the verifier prefers the pose with the
    step to the pose without it. Anchored frames follow `anchor_axial_gain`. Needs the method's
    `judge()`, as `rotation_gate`; two poses more are scored per registered frame (~3-4 ms). On the
    five phantom sequences 0 lowered the mean ATE RMSE (with `rotation_mean` 20: 1.172 -> 1.132 mm, with
    `rotation_gain` 0.5: 1.168 -> 1.148); 0.1 and 0.25 were worse on three of five. None: off."""
    axial_probe_mm: float | None = None
    """(with `axial_gate`) test the step along the axis two-sidedly (`gate_correction`): it is kept only
    if the pose moved this far forwards and backwards along the axis both score worse than the pose by
    the gate's margin (the verifier pins the position along the axis), instead of whenever the pose
    scores better than the pose without the step. None: the one-sided test."""
    tracker_pull: float = 0.05
    """on every registered frame the kept pose is pulled this share of the way towards the tracker's
    pose on SE(3) (`blend_toward`): a leak that bounds how far biased corrections can carry the
    trajectory from the tracker (0: off). Chosen in session 4 on five phantom sequences, each clean and
    under a biased depth estimate (`benchmarks/noisy_depth.py`, SI 0.01 and 0.03), by "never worse
    than the tracker on any of the 15, then the lowest mean ATE" (BENCHMARKS.md "Tracking, session
    4"): 0.05 with `lumen_carry` False and the tracker's rotation, mean ATE RMSE 2.48 mm over the 15
    (0.1: 2.59); at SI 0.01 it bounds the wrong corrections (ph100 s5: 3.23 -> 2.21 mm, max 8.84 ->
    4.12), on clean sequences it costs 0.03 mm (mean 1.13 -> 1.17 mm with the tracker's rotation)."""
    axial_pull: float = 0.05
    """on every registered frame, after `tracker_pull`, the carried state's offset from the tracker
    along the airway's axis (the tangent of the centerline nearest the state's camera centre) shrinks
    by this share more: a leak where a tube leaves the position least fixed by the depth, so that
    biased steps along a tube cannot pile up there (0: off, the default until session 6). 0.05 chosen
    in session 7's round 4 (BENCHMARKS.md), the rule putting "never worse than the tracker" first: on 25
    new phantom cells it was worse than the tracker on none (0: one) at +0.06 mm on the clean cells."""
    fusion_sigma_mm: float | None = None
    """information-weighted fusion of a frame's camera centre with its prior (`fuse_translation`),
    on registered frames that are not anchored, after the gates: the prior's centre is taken as
    known to this standard deviation (mm) along every axis, and the frame's measurement to the
    inverse of its score's curvature (`fusion_temperature`); each direction keeps the share of the
    step that its information supports, so that a depth estimate biased along a direction the
    frame hardly observes (along and across a straight, wide tube) moves the centre little. None: off."""
    fusion_temperature: float = 1.0
    """(with `fusion_sigma_mm`) the score's noise, as a multiple of the frame's residual (the score of
    the registered pose): the measurement's information is `H / (temperature * residual)`, H the
    score's Hessian in the camera centre."""
    lumen_carry: bool = False
    """True (sessions 2-3): the pose moved into the lumen (`lumen_margin_mm`) is what the next frame's
    prior is composed from, so every projection of a frame that nothing measured becomes part of the
    correction and is carried on. False: the loop carries the unprojected state — a frame whose
    registration did not move the pose (or was rejected, or not registered) keeps the offset from the
    tracker that the last measurement set, and the lumen projection shapes only the output and the
    method's start. Session 4: with a poor depth estimate the projections alone carried a phantom
    trajectory from 4.4 to 9.5 mm off while the tracker was 2-3 mm off (BENCHMARKS.md "Tracking,
    session 4"); chosen with `tracker_pull` (see there)."""
    lumen_margin_mm: float | None = 1.0
    """keep the estimate in the lumen: a prior (carried or the tracker's) or a kept pose whose camera
    centre is not at least this far inside the wall (CT SDF <= -margin) is moved along the SDF's
    gradient until it is (`into_lumen`; orientation kept). None: off (session 1)."""

    def __post_init__(self) -> None:
        check_literals(self)
        if not 0.0 <= self.smoothing_gain <= 1.0:
            raise ValueError(f"smoothing_gain must be in [0, 1], got {self.smoothing_gain}")
        if not 0.0 <= self.axial_pull <= 1.0:
            raise ValueError(f"axial_pull must be in [0, 1], got {self.axial_pull}")
        if not 0.0 <= self.tracker_pull <= 1.0:
            raise ValueError(f"tracker_pull must be in [0, 1], got {self.tracker_pull}")
        if self.reanchor_after < 1:
            raise ValueError("reanchor_after must be at least 1")
        if not 0.0 <= self.rotation_gain <= 1.0:
            raise ValueError(f"rotation_gain must be in [0, 1], got {self.rotation_gain}")
        if self.register_hz is not None and not self.register_hz > 0:
            raise ValueError(f"register_hz must be > 0 or None, got {self.register_hz}")
        if not 0.0 <= self.anchor_axial_gain <= 1.0:
            raise ValueError(f"anchor_axial_gain must be in [0, 1], got {self.anchor_axial_gain}")
        if self.lumen_margin_mm is not None and not self.lumen_margin_mm >= 0:
            raise ValueError(f"lumen_margin_mm must be >= 0 or None, got {self.lumen_margin_mm}")
        if self.rotation_mean is not None and self.rotation_mean < 1:
            raise ValueError(f"rotation_mean must be >= 1 or None, got {self.rotation_mean}")
        if self.axial_probe_mm is not None and not self.axial_probe_mm > 0:
            raise ValueError(f"axial_probe_mm must be > 0 or None, got {self.axial_probe_mm}")
        if self.fusion_sigma_mm is not None and not self.fusion_sigma_mm > 0:
            raise ValueError(f"fusion_sigma_mm must be > 0 or None, got {self.fusion_sigma_mm}")
        if not self.fusion_temperature > 0:
            raise ValueError(f"fusion_temperature must be > 0, got {self.fusion_temperature}")
        for name in ("rotation_gate", "axial_gate"):
            v = getattr(self, name)
            if v is not None and not v >= 0:
                raise ValueError(f"{name} must be >= 0 (inf: never) or None, got {v}")


def prior_pose(T_prev: np.ndarray, E_prev: np.ndarray, E_cur: np.ndarray) -> np.ndarray:
    """`T_prev · (E_prev^-1 · E_cur)` (4, 4): the last corrected pose moved by the tracker's motion."""
    T = [torch.as_tensor(np.asarray(a, dtype=np.float64)) for a in (T_prev, E_prev, E_cur)]
    return compose(T[0], compose(inverse(T[1]), T[2])).numpy()


def blend_toward(T: np.ndarray, T_target: np.ndarray, gain: float) -> np.ndarray:
    """`T · exp(gain · log(T^-1 · T_target))` (4, 4): the SE(3) geodesic from T (gain 0) to T_target (1)."""
    Tt, Tg = torch.as_tensor(T, dtype=torch.float64), torch.as_tensor(T_target, dtype=torch.float64)
    return compose(Tt, se3_exp(gain * se3_log(compose(inverse(Tt), Tg)))).numpy()


def into_lumen(T: np.ndarray, sdf, margin_mm: float, iterations: int = 4, h_mm: float = 0.25) -> np.ndarray:
    """Pose T (4, 4) with its camera centre moved into the lumen to at least `margin_mm` from the wall.

    A centre c with `s = SDF(c) > -margin_mm` steps along the SDF's unit gradient g (central
    differences, `h_mm`) by `c <- c - (s + margin_mm) g`, at most `iterations` times; the rotation is
    kept. A centre already deep enough, or one where the gradient vanishes, is returned unchanged.
    `sdf`: the case's `SDFGrid` (mm, negative inside)."""
    T = np.array(T, dtype=np.float64)
    c = T[:3, 3].copy()
    offsets = h_mm * np.concatenate([np.eye(3), -np.eye(3)])
    for _ in range(iterations):
        s = float(sdf.sample(c))
        if s <= -margin_mm:
            break
        v = sdf.sample(c + offsets)
        g = (v[:3] - v[3:]) / (2 * h_mm)
        n = float(np.linalg.norm(g))
        if not n > 1e-6:
            break
        c = c - (s + margin_mm) * g / n
    T[:3, 3] = c
    return T


class CenterlineAxes:
    """Unit tangents of a case's centerline, looked up at the nearest centerline point.

    Args:
        tree: the case's `AirwayTree` (world mm).
    """

    def __init__(self, tree) -> None:
        from scipy.spatial import cKDTree

        pts, tangents = [], []
        for b in tree.branches:
            if len(b.points) < 2:
                continue
            pts.append(b.points)
            tangents.append(unit_tangents(b.points))
        self._kd = cKDTree(np.concatenate(pts))
        self._tangents = np.concatenate(tangents)

    def tangent(self, position: np.ndarray) -> np.ndarray:
        """(3,) unit tangent of the centerline point nearest `position (3,)` mm (its sign is arbitrary)."""
        return self._tangents[self._kd.query(np.asarray(position, dtype=np.float64))[1]]


def damp_axial(T_reg: np.ndarray, T_prior: np.ndarray, axis: np.ndarray, gain: float) -> np.ndarray:
    """T_reg (4, 4) whose camera-centre correction from T_prior along the unit `axis (3,)` is scaled by
    `gain` (the correction across the axis and the rotation are T_reg's)."""
    T = np.array(T_reg, dtype=np.float64)
    a = float(np.dot(T[:3, 3] - T_prior[:3, 3], axis))
    T[:3, 3] -= (1.0 - gain) * a * axis
    return T


def damp_rotation(T_reg: np.ndarray, T_prior: np.ndarray, gain: float) -> np.ndarray:
    """T_reg (4, 4) with only `gain` of its rotation away from T_prior (the SE(3) geodesic from T_prior,
    `blend_toward`), and T_reg's own camera centre."""
    T = blend_toward(T_reg, T_prior, 1.0 - gain)
    T[:3, 3] = np.asarray(T_reg, dtype=np.float64)[:3, 3]
    return T


def gate_correction(T_reg: np.ndarray, T_prior: np.ndarray, judge: Callable[[np.ndarray], np.ndarray],
                    axis: np.ndarray | None, rotation_gate: float | None,
                    axial_gate: float | None, axial_probe_mm: float | None = None) -> tuple[np.ndarray, bool, bool]:
    """The per-axis observability gate: T_reg (4, 4) with each part of its correction of T_prior kept
    only where the frame's evidence observes it.

    `judge(poses (B, 4, 4)) -> (B,)` is the verifier's score of the frame (lower is better). The
    rotation correction is kept if T_reg scores more than `rotation_gate * s` below T_reg with
    T_prior's rotation, `s` the score of T_reg itself (the frame's residual, the scale of the score's
    noise); else T_prior's rotation is taken. Then the step along the unit `axis (3,)` is kept if the
    pose so far scores more than `axial_gate * s` below the same pose with T_prior's position along the
    axis; else that part is undone (`damp_axial` with gain 0). A gate that is None (or an axis that is
    None) keeps its part; `inf` never keeps it, unscored: the rotation is T_prior's and the axial gate
    judges that pose, its score the noise scale. One batch of at most four poses is scored (two with
    one gate).

    `axial_probe_mm` (mm) replaces the axial test by a two-sided one: the step is kept only if the pose
    is *pinned* along the axis, i.e. the same pose moved `axial_probe_mm` forwards and backwards along
    it both score more than `axial_gate * s` above it. A score that is flat along the axis (a straight
    tube) or that keeps falling past the pose (a biased estimate pulling the pose along the tube a
    little further on every frame) pins nothing, where the one-sided test would keep the step whenever
    the verifier prefers it. At most six poses are scored.
    Returns the gated pose and whether the rotation and the axial step were kept."""
    T_reg, T_prior = np.asarray(T_reg, dtype=np.float64), np.asarray(T_prior, dtype=np.float64)
    if axis is None:
        axial_gate = None
    # a rotation gate at inf never keeps the rotation: T_prior's is taken without scoring, and the
    # axial gate judges (and takes its noise scale from) that pose
    forced = rotation_gate == math.inf
    if forced:
        T_reg = T_reg.copy()
        T_reg[:3, :3] = T_prior[:3, :3]
        rotation_gate = None
    C = [T_reg]
    if rotation_gate is not None:
        rot_kept = T_reg.copy()
        rot_kept[:3, :3] = T_prior[:3, :3]
        C.append(rot_kept)
    n = len(C)
    if axial_gate is not None:
        C += [damp_axial(T, T_prior, axis, 0.0) for T in C]
    probing = axial_gate is not None and axial_probe_mm is not None and math.isfinite(axial_gate)
    if probing:
        for sign in (1.0, -1.0):
            for T in C[:n]:
                P = T.copy()
                P[:3, 3] += sign * axial_probe_mm * np.asarray(axis, dtype=np.float64)
                C.append(P)
    finite = [g for g in (rotation_gate, axial_gate) if g is not None and math.isfinite(g)]
    s = np.asarray(judge(np.stack(C)), dtype=np.float64) if finite else np.full(len(C), np.nan)
    noise = float(s[0])

    def observed(gate: float | None, s_with: float, s_without: float) -> bool:
        if gate is None:
            return True
        if not (math.isfinite(gate) and math.isfinite(noise) and math.isfinite(s_with)):
            return False
        return s_without - s_with > gate * max(noise, 0.0)

    keep_rot = observed(rotation_gate, s[0], s[1]) if n == 2 else True
    i = 0 if keep_rot else 1
    if probing:  # pinned: both probes along the axis score worse than the pose by the margin
        keep_ax = observed(axial_gate, s[i], s[2 * n + i]) and observed(axial_gate, s[i], s[3 * n + i])
    else:
        keep_ax = observed(axial_gate, s[i], s[n + i]) if axial_gate is not None else True
    pose = C[i] if keep_ax else C[n + i]
    return pose.copy(), keep_rot and not forced, keep_ax


def score_hessian(T: np.ndarray, judge: Callable[[np.ndarray], np.ndarray], h_mm: float = 1.0) -> tuple[np.ndarray, float]:
    """The verifier's score at pose T (4, 4) and its Hessian (3, 3) in the camera centre (world mm,
    per mm^2), by central differences of step `h_mm` along the world axes (one batch of 19 poses;
    the rotation is T's). Returns (H, score at T)."""
    T = np.asarray(T, dtype=np.float64)
    E = np.eye(3)
    offsets = [np.zeros(3)] + [s * h_mm * E[i] for i in range(3) for s in (1.0, -1.0)]
    pairs = [(i, j) for i in range(3) for j in range(i + 1, 3)]
    offsets += [h_mm * (a * E[i] + b * E[j]) for i, j in pairs for a, b in ((1, 1), (1, -1), (-1, 1), (-1, -1))]
    C = np.repeat(T[None], len(offsets), 0)
    C[:, :3, 3] += np.stack(offsets)
    s = np.asarray(judge(C), dtype=np.float64)
    H = np.zeros((3, 3))
    for i in range(3):
        H[i, i] = (s[1 + 2 * i] + s[2 + 2 * i] - 2 * s[0]) / h_mm ** 2
    for n, (i, j) in enumerate(pairs):
        pp, pm, mp, mm = s[7 + 4 * n: 11 + 4 * n]
        H[i, j] = H[j, i] = (pp - pm - mp + mm) / (4 * h_mm ** 2)
    return H, float(s[0])


def fuse_translation(T_reg: np.ndarray, T_prior: np.ndarray, H: np.ndarray, residual: float,
                     sigma_mm: float, temperature: float = 1.0) -> np.ndarray:
    """T_reg (4, 4) whose camera centre is the information-weighted fusion of its own and T_prior's:

        c = c_prior + (I_v + I_p)^-1 I_v (c_reg - c_prior),   I_v = H+ / (temperature * residual),
        I_p = I / sigma_mm^2

    H (3, 3): the score's Hessian at T_reg in the camera centre (`score_hessian`), made positive
    semi-definite (H+: negative curvatures set to 0); `residual`: T_reg's score (the scale of the
    score's noise). A direction the score does not curve along keeps the prior's position; one it
    curves along sharply keeps the registration's. A non-finite H or residual keeps the prior's centre."""
    T = np.array(T_reg, dtype=np.float64)
    c_p = np.asarray(T_prior, dtype=np.float64)[:3, 3]
    H = np.asarray(H, dtype=np.float64)
    if not (np.isfinite(H).all() and math.isfinite(residual)):
        T[:3, 3] = c_p
        return T
    w, V = np.linalg.eigh(0.5 * (H + H.T))
    I_v = (V * np.clip(w, 0.0, None)) @ V.T / (temperature * max(residual, 1e-9))
    I_p = np.eye(3) / sigma_mm ** 2
    T[:3, 3] = c_p + np.linalg.solve(I_v + I_p, I_v @ (T[:3, 3] - c_p))
    return T


def _implausible(T: np.ndarray, E: np.ndarray, config: TrackingConfig) -> bool:
    """Whether pose T is further from the tracker pose E than the tracker's error budget allows."""
    return translation_error_mm(T, E) > config.max_correction_mm or rotation_error_rad(T, E) > config.max_correction_rad


@dataclass
class TrackRecord:
    """One frame of a track: its prior, the method's answer, what the loop kept."""

    t: float
    prior: np.ndarray
    registered: np.ndarray
    pose: np.ndarray
    confidence: float
    accepted: bool
    anchored: bool
    reason: str
    ms: float
    timings: dict


def track_frames(frames: Callable[[int], np.ndarray], times: np.ndarray, tracker: np.ndarray, case, camera,
                 method: Method, method_name: str, config: TrackingConfig = TrackingConfig(),
                 progress: Callable[[int], None] | None = None) -> list[TrackRecord]:
    """Run the track loop.

    Args:
        frames: k -> (H, W, 3) uint8 RGB of frame k.
        times: (N,) s.
        tracker: (N, 4, 4) tracked T_world_cam (mm).
        case: the `Case` (CT anatomy) the method registers to.
        camera: the frames' intrinsics.
        method: a registration method (`base.Method`); an oracle method is refused.
    Returns:
        one `TrackRecord` per frame.
    """
    if getattr(method, "needs_true_depth", False):
        raise InputError(f"The method {method_name!r} needs the true depth, which tracking never gives a method.")
    records: list[TrackRecord] = []
    rejected_run = 0
    measured = 0  # rotation measurements since the last anchor (`rotation_mean`)
    axes = (CenterlineAxes(case.tree) if config.anchor_axial_gain < 1.0 or config.axial_gate is not None
            or config.axial_pull > 0 else None)
    last_registered = -math.inf
    state = tracker[0]  # the pose the next prior is composed from (`lumen_carry`)
    for k in range(len(times)):
        anchored = k == 0 or rejected_run >= config.reanchor_after
        if anchored:
            rejected_run = 0
        prior = tracker[k].copy() if anchored else prior_pose(state, tracker[k - 1], tracker[k])
        if not anchored and _implausible(prior, tracker[k], config):
            anchored, prior, rejected_run = True, tracker[k].copy(), 0
        prior_state = prior  # what the loop carries when nothing measures this frame (`lumen_carry`)
        if config.lumen_margin_mm is not None:
            prior = into_lumen(prior, case.sdf, config.lumen_margin_mm)
        if config.lumen_carry:
            prior_state = prior
        t0 = time.perf_counter()
        rgb = frames(k)
        t1 = time.perf_counter()
        too_soon = config.register_hz is not None and times[k] - last_registered < (1.0 - 1e-3) / config.register_hz
        if too_soon and not anchored:
            state = prior_state
            records.append(TrackRecord(t=float(times[k]), prior=prior, registered=prior, pose=prior,
                                       confidence=math.nan, accepted=False, anchored=False, reason="not registered",
                                       ms=1000.0 * (time.perf_counter() - t0), timings={"read_s": t1 - t0}))
            if progress is not None:
                progress(k)
            continue
        last_registered = float(times[k])
        result = check_result(method.register(Frame(case=case.name, frame_id=k, rgb=rgb), case, prior, camera),
                              method_name)
        t2 = time.perf_counter()
        judge = getattr(method, "judge", None)
        judge = judge() if callable(judge) else None
        gated = config.rotation_gate is not None or (config.axial_gate is not None and not anchored)
        if gated and judge is not None and not np.array_equal(result.pose, prior):
            axis = axes.tangent(prior[:3, 3]) if config.axial_gate is not None and not anchored else None
            pose, _, _ = gate_correction(result.pose, prior, judge, axis, config.rotation_gate,
                                         config.axial_gate if axis is not None else None, config.axial_probe_mm)
            result = replace(result, pose=pose)
        if (config.fusion_sigma_mm is not None and judge is not None and not anchored
                and not np.array_equal(result.pose, prior)):
            H, residual = score_hessian(result.pose, judge)
            result = replace(result, pose=fuse_translation(result.pose, prior, H, residual, config.fusion_sigma_mm,
                                                           config.fusion_temperature))
        t3 = time.perf_counter()
        if anchored:
            measured = 0
        counted = config.rotation_mean is not None and not np.array_equal(result.pose, prior)
        if counted:
            measured += 1
            result = replace(result, pose=damp_rotation(result.pose, prior, 1.0 / min(measured, config.rotation_mean)))
        elif config.rotation_mean is None and config.rotation_gain < 1.0:
            result = replace(result, pose=damp_rotation(result.pose, prior, config.rotation_gain))
        dt, dr = translation_error_mm(prior, result.pose), rotation_error_rad(prior, result.pose)
        lim_t, lim_r = ((config.max_anchor_mm, config.max_anchor_rad) if anchored
                        else (config.max_step_mm, config.max_step_rad))
        conf = float(result.confidence)
        if not (math.isnan(conf) or conf >= config.min_confidence):
            reason = "low confidence"
        elif float(case.sdf.sample(result.pose[:3, 3])) >= 0:
            reason = "outside the lumen"
        elif dt > lim_t or dr > lim_r:
            reason = "step too large"
        elif _implausible(result.pose, tracker[k], config):
            reason = "far from the tracker"
        else:
            reason = ""
        accepted = not reason
        if accepted:
            pose = result.pose
            if anchored and axes is not None and config.anchor_axial_gain < 1.0:
                pose = damp_axial(pose, prior, axes.tangent(prior[:3, 3]), config.anchor_axial_gain)
            if config.smoothing == "blend" and not anchored:
                pose = blend_toward(pose, prior, config.smoothing_gain)
            rejected_run = 0
        else:
            pose = prior
            rejected_run += 1
            measured -= counted  # a rejected result is no measurement
        measured_frame = accepted and not np.array_equal(result.pose, prior)
        state = pose if (config.lumen_carry or measured_frame) else prior_state
        if config.tracker_pull > 0 and not anchored:
            state = blend_toward(state, tracker[k], config.tracker_pull)
        if config.axial_pull > 0 and not anchored:
            state = damp_axial(state, tracker[k], axes.tangent(state[:3, 3]), 1.0 - config.axial_pull)
        pose = state
        if config.lumen_margin_mm is not None:
            pose = into_lumen(pose, case.sdf, config.lumen_margin_mm)
        if config.lumen_carry or measured_frame:
            state = pose
        timings = {"read_s": t1 - t0, **result.timings, "register_s": t2 - t1, "gate_s": t3 - t2}
        records.append(TrackRecord(t=float(times[k]), prior=prior, registered=result.pose, pose=pose,
                                   confidence=conf, accepted=accepted, anchored=anchored, reason=reason,
                                   ms=1000.0 * (time.perf_counter() - t0), timings=timings))
        if progress is not None:
            progress(k)
    return records


TRACK_REFINER = dict(start_angles_rad=(), sizes=(24, 64), steps=(4, 4), contrast_fit=0.25, start_axial_mm=(3.0, 6.0))
"""`RefinerConfig` settings of `track-refiner` (the rest are the refiner's defaults). Session 11
(BENCHMARKS.md "Session 11: the trachea walk …"): the estimate's log-depth exponent is fitted and
removed per pose up to ±0.25 (`contrast_fit`), and the prior is also started 3 and 6 mm forwards and
back along its optical axis (`start_axial_mm`; with `TrackingConfig.max_step_mm` 6). A depth estimate
stretched by a power law reads a tube's far end too far or too near, and only the far end fixes the
position along a wide tube, where the loss also has local minima along the axis. Chosen on 32 phantom
cells by "below the tracker on every cell, then the lowest mean ATE RMSE": 1.942 mm against 2.072 for
the session-10 settings (clean cells 0.882 against 0.927)."""


def track_refiner(estimator=None, **overrides):
    """`track-refiner`: the DiffRend refiner on the estimated depth from a single start (the prior);
    `estimator`: a `DepthEstimator` other than the shipped network (None: the shipped one);
    `overrides`: `RefinerConfig` fields that replace `TRACK_REFINER`'s (benchmarks).

    The one place the tracking default is built; adapt it here when the refiner's API changes."""
    from bronchopt.register.diffrend import DiffRendMethod
    from bronchopt.register.refiner import RefinerConfig

    return DiffRendMethod(RefinerConfig(**{**TRACK_REFINER, **overrides}), depth="estimate", estimator=estimator)


