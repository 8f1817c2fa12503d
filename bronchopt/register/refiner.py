"""DiffRend refiner: correct a camera pose by aligning the depth rendered from the CT mesh with the
frame's depth (paper Sec. 2.4), under the SDF constraint that keeps the camera inside the lumen.

The pose is refined by a right-multiplied increment, `T = T_0 exp(xi)`, `xi = [v, omega]` (mm, rad;
DESIGN §3), minimising

    L(T) = lambda_r * L_render(d(T), d_e) + lambda_s * L_sdf(s(T))            (`bronchopt.losses`)

with `d(T)` from `DepthRenderer` (exact gradients and per-pixel Jacobians w.r.t. the pose) and `s(T)`
the trilinear SDF at the camera centre. The loss at one level is an `Objective`: a pure function of
the poses (and, for LM, their residual model) built per call from the target, `T_init` and the
level, so that no state passes between calls. Two steppers take it (`STEPPERS`):

- `adam` — the paper's first-order steps: autograd through the renderer and the loss (either render
  term). The paper setting is `RefinerConfig.paper()`: MS-SSIM, 3 repeats x 3 steps.
- `lm` — Levenberg-Marquardt on the robust scale-invariant log-depth residual, with the analytic depth
  Jacobian (`d log d / d xi = J / d`, its mean over the common pixels removed, Huber IRLS weights) and a
  Gauss-Newton model of the SDF term. A step is kept only if it lowers L; otherwise the damping grows.
  An optional trust region (`max_rotation_rad`, `max_translation_mm`) refuses steps that take the
  pose too far from the initial one.

Both run coarse-to-fine over image sizes (`sizes`, `steps` per size) and optionally from several starts
(the initial pose and rotations of it about the camera's x and y axes, `start_angles_rad`), all
hypotheses batched through one Embree call per step. The loop, `repeats` times:

    for k in range(repeats):               # the optimiser state restarts each time, as when the
        for level in sizes:                # refiner is called again in the paper's nested loop
            for j in range(steps[level]):  # T <- T exp(xi_j) for every hypothesis
                ...

Every iterate is recorded (the trajectory: the starts, then each hypothesis's pose after every kept
step; LM trial steps that were rejected are not iterates). At the end every recorded pose is scored
at the finest size and the lowest-loss one is returned, so the result is never worse, by the refiner's
own final-size loss, than any pose it visited — the initial pose included (`select="visited"`; with
`select="final"`, as in `RefinerConfig.search()`, only the initial pose and the finest level's
iterates compete, whose losses are already known). Non-finite losses count as +inf and a non-finite
step is never taken, so the result is always a finite pose.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field, replace
from typing import Callable, Literal

import numpy as np
import torch

from bronchopt.anatomy.sdf import SDFGrid, sample_sdf
from bronchopt.config import check_literals
from bronchopt.geometry.camera import Camera
from bronchopt.geometry.se3 import rotation_angle, se3_exp, vee
from bronchopt.images import sample_depth
from bronchopt.losses.render import logdepth_render_loss, logdepth_residual, logdepth_residual_loss, msssim_render_loss
from bronchopt.losses.sdf import SDFLossConfig, sdf_loss, sdf_loss_derivatives
from bronchopt.render.diff import DepthRenderer, DepthResult


# An LM hypothesis stops when its step is below this (mm and rad) or its damping reaches the maximum.
_CONVERGED = 1e-4
_MAX_DAMPING = 1e4

TRACKER_BOUND_MM = 5.0 * math.sqrt(3.0)
"""The tracker's worst camera-centre error (mm) that registration assumes: a benchmark's initial pose
is the truth moved by at most ±5 mm along each camera axis (`SamplingConfig` benchmark mode, the
paper's range), so at most 5·√3 = 8.66 mm from it. The trust region of the registration methods
(`RefinerConfig.search`): no candidate further than this from the tracked pose can be right. Set
it to your own tracker's worst error (session 15, BENCHMARKS.md "Session 15, rule 2")."""
TRACKER_BOUND_RAD = math.radians(25.0) * math.sqrt(3.0)
"""The tracker's worst rotation error (rad) that registration assumes: ±25° per axis of the
rotation vector, so at most 25°·√3 = 0.756 rad (see `TRACKER_BOUND_MM`)."""


@dataclass(frozen=True)
class RefinerConfig:
    """Settings of the DiffRend refiner; `RefinerConfig.paper()` is the paper's.

    The defaults were chosen on procedural phantom benchmarks only (seeds 200-205, the depth network's
    estimate and the true depth; `benchmarks/bench_refiner.py` (b)): Levenberg-Marquardt on the
    log-depth residual beats the paper's Adam + MS-SSIM steps as a stand-alone refiner by a wide
    margin; 9 starts (the initial pose and +-0.25, +-0.5 rad about the camera x and y axes) cut the
    wrong-basin failures that dominate at large initial errors; 24 px is enough to find the basin and
    64 px gives the final precision (roll in a smooth tube is the last thing to settle); lambda_s =
    0.01 because the log-depth loss is several times smaller than 1 - MS-SSIM (0.1 was slightly
    worse). tau and gamma (unpublished) are set so that the SDF term is negligible 1 mm from the wall:
    with tau = 1 mm it outweighed the depth term on the centerline of thin airways. A tracker prior on
    the rotation, 0.1 * theta^2 at the coarse levels only, stops most of the rolled-basin jumps (mean
    rotation error 0.277 -> 0.213 rad on ATM-like deep phantoms 206-207, 0.203 -> 0.163 on 200-203;
    translation slightly lower too), at the price of a few precise pairs (within 1 mm / 0.05 rad:
    20 -> 19 %, 31 -> 26 %); in the objective at every level it biased the result more."""

    optimizer: Literal["lm", "adam"] = "lm"
    """`lm`: Levenberg-Marquardt on the log-depth residual; `adam`: first-order steps (paper)."""
    render_loss: Literal["logdepth", "msssim"] = "logdepth"
    """`msssim`: `1 - MS-SSIM(norm(d), norm(d_e))` (paper); `logdepth`: robust scale-invariant
    log-depth loss. `lm` needs `logdepth` (it works on residuals)."""
    sizes: tuple[int, ...] = (24, 24, 64)
    """image width (px) of each coarse-to-fine level; the height keeps the camera's aspect ratio. A
    size may repeat: the default's first 24 px level runs every start, the second only the best one."""
    steps: tuple[int, ...] = (3, 7, 4)
    """optimiser steps at each level (per outer round); the paper's j."""
    repeats: int = 1
    """times the whole schedule runs, each restarting the optimiser from the last poses (the paper's
    stand-alone refiner: 3). Not the pipeline's outer rounds (`PipelineConfig.rounds`, the paper's k)."""
    lambda_r: float = 1.0
    """weight of the render term (paper: 1)."""
    lambda_s: float = 0.01
    """weight of the SDF term (paper: 0.1, with MS-SSIM; the log-depth loss is smaller in scale)."""
    sdf: SDFLossConfig = field(default_factory=SDFLossConfig)
    """shape and weights of L_sdf (paper: w = 1)."""
    msssim_sigma: float = 1.0
    """log-depth scale of the sigmoid that maps depth to [0, 1] for MS-SSIM (`bronchopt.losses.render.depth_to_unit`)."""
    huber_delta: float = 0.2
    """Huber threshold of the log-depth residual (log units: 0.2 ~ 20 % depth error)."""
    miss_residual: float = 1.0
    """residual charged to a pixel where only one of the two maps has a surface."""
    contrast_fit: float = 0.0
    """(`logdepth`) largest deviation from 1 of the estimate's log-depth exponent that the residual
    fits and removes per pose (`losses.render.contrast_fit`): the estimate read as `k d^a`, not only
    `k d`. 0: scale invariance only."""
    lr_trans_mm: float = 0.5
    """Adam learning rate of the translation part (mm per step, roughly)."""
    lr_rot_rad: float = 0.04
    """Adam learning rate of the rotation part (rad per step, roughly)."""
    lm_damping: float = 1e-2
    """initial Levenberg-Marquardt damping (relative to the diagonal of the Gauss-Newton matrix)."""
    max_step_mm: float = 2.0
    """largest translation of one step (mm); longer steps are shortened, rotation with them."""
    max_step_rad: float = 0.15
    """largest rotation of one step (rad)."""
    max_rotation_rad: float = float("inf")
    """trust region (lm): a step that turns the camera more than this from the initial pose is
    refused, and starts beyond it are dropped. On the phantoms 0.5 rad lowered the mean rotation
    error (fewer wrong-basin jumps) but raised the mean translation error; off by default."""
    max_translation_mm: float = float("inf")
    """trust region (lm): a step that moves the camera centre more than this from the initial pose is
    refused (off by default)."""
    prior_rot: float = 0.1
    """weight (per rad^2) of the tracker prior `prior_rot * 2 (1 - cos theta)` (~ theta^2), theta the
    angle between the pose and the initial (tracked) one: the tracked pose is informative, and in a
    round airway the depth barely constrains roll, so without it a few pairs jump into a wrong, rolled
    basin. 0: off."""
    prior_trans: float = 0.0
    """weight (per mm^2) of the tracker prior `prior_trans * |t - t_0|^2` on the camera centre. 0: off."""
    prior_levels: Literal["all", "coarse"] = "coarse"
    """where the prior is part of the loss: `all` levels (a MAP estimate, biased towards the tracked
    pose), or only the `coarse` ones, before the last (it helps pick the basin, and the finest level
    then converges, and selects the result, by the depth and SDF terms alone)."""
    start_angles_rad: tuple[float, ...] = (0.25, 0.5)
    """extra starts: the initial pose turned by +-a about the camera x and y axes for each a
    (4 starts per angle), besides the initial pose itself."""
    start_axial_mm: tuple[float, ...] = ()
    """extra starts: the initial pose moved by +-s (mm) along its own optical axis for each s (2
    starts per distance). In a wide straight tube the depth fixes the position along the axis only
    through the far end, and the loss has local minima along it."""
    start_axial_clearance_mm: float = 0.0
    """the axial starts are made only where the initial camera centre is at least this far (mm) from
    the airway wall (CT SDF <= -clearance): in a wide airway, where the far end alone fixes the
    position along the axis, and not in a narrow one, where a start several mm along the axis can
    cross a carina into the wrong branch. 0: everywhere inside the lumen and beyond."""
    keep_starts: int = 1
    """hypotheses carried past the first level, best first (0: all)."""
    select: Literal["visited", "final"] = "visited"
    """which poses the result is picked from by the finest-level loss: `visited`, every iterate (the
    coarse levels' are scored at the finest size at the end: ~60-150 renders); `final`, the initial
    pose and the finest level's iterates, its starts included (their losses are known there: one
    render at the end). On the phantoms `final` gave the same or lower errors (`RefinerConfig.search`)."""

    def __post_init__(self) -> None:
        check_literals(self)
        if self.optimizer == "lm" and self.render_loss != "logdepth":
            raise ValueError("the lm optimizer needs render_loss='logdepth' (it works on residuals)")
        if not self.sizes or len(self.sizes) != len(self.steps):
            raise ValueError("sizes and steps must be non-empty and of equal length")
        if min(self.sizes) < 8 or min(self.steps) < 0 or self.repeats < 1:
            raise ValueError("sizes must be >= 8 px, steps >= 0 and repeats >= 1")
        if not (self.prior_rot >= 0 and self.prior_trans >= 0):
            raise ValueError("prior_rot and prior_trans must be >= 0")
        if not 0 <= self.contrast_fit < 1:
            raise ValueError("contrast_fit must be in [0, 1)")
        if not self.start_axial_clearance_mm >= 0:
            raise ValueError("start_axial_clearance_mm must be >= 0 (mm)")
        if any(not (math.isfinite(s) and s > 0) for s in self.start_axial_mm):
            raise ValueError("start_axial_mm must hold finite distances > 0 (mm)")

    @classmethod
    def paper(cls, **overrides) -> "RefinerConfig":
        """The paper's refiner: Adam on `1 - MS-SSIM` + 0.1 L_sdf, 3 repeats of j = 3 steps, one
        start, at 128 px (the paper used 224 px on a GPU; above 96 px MS-SSIM keeps its 5 levels with a
        7 px window). The paper gives no learning rate; `lr_trans_mm`, `lr_rot_rad` were picked on the
        phantom benchmarks."""
        base = dict(optimizer="adam", render_loss="msssim", sizes=(128,), steps=(3,), repeats=3, lambda_s=0.1,
                    start_angles_rad=(), keep_starts=0)
        return cls(**{**base, **overrides})

    @classmethod
    def search(cls, **overrides) -> "RefinerConfig":
        """The refiner when the anatomy-aware hypotheses join its starts (`diffrend-best`,
        `diffrend-oracle`, the pipeline): the default with the rotation prior at 0.02 instead of 0.1.
        With hypotheses up to 0.6 rad from T_init, 0.1 outweighed the depth term (0.1 theta^2 = 0.016
        at 0.4 rad, against depth losses of 0.001-0.003 between the right and a wrong basin): after the
        first level it kept the chain nearest T_init's rotation instead of the right one, and pulled it
        back, so with the true depth only 62-70 % of the phantoms' hard pairs ended within 1 mm & 0.05
        rad. 0.02 reaches 88 % on two phantom benchmarks and, with the estimate, lowers the mean errors
        at the same share made worse; 0.01 made more pairs worse, 0 many more (13 %). It picks its
        result among the finest level's iterates and T_init (`select="final"`), not every iterate,
        and turns T_init by +-0.25 rad only (5 rotation starts, not 9: with the hypotheses the 0.5 rad
        ones never won on the phantoms; dropping all rotation starts made more pairs worse).
        (`benchmarks/bench_search.py`, BENCHMARKS.md "Search, latency and the field-of-view mask".)
        Since session 11 it also fits the estimate's log-depth exponent within 1 ± 0.15
        (`contrast_fit`): on 3,360 phantom pairs of four groups `diffrend-best`'s mean error fell
        0.691 → 0.591 mm and 0.1119 → 0.1020 rad at the same share made worse (BENCHMARKS.md "Session
        11"). The oracle methods, whose true depth has no power law to remove, set it to 0.
        Since session 15 its trust region is the tracker's bound (`TRACKER_BOUND_MM`, `_RAD`) around
        the tracked pose, and the verifier holds every candidate to it: on 1,920 fresh phantom pairs
        `bronchopt` went from 0.533 mm / 0.0979 rad / 2.0 % worse to 0.494 / 0.0898 / 1.35 %, and
        `diffrend-best` from 0.555 / 0.0981 / 1.6 % to 0.530 / 0.0929 / 1.5 % (BENCHMARKS.md "Session
        15, rule 2" and "rule 3")."""
        return cls(**{"prior_rot": 0.02, "select": "final", "start_angles_rad": (0.25,), "contrast_fit": 0.15,
                      "max_rotation_rad": TRACKER_BOUND_RAD, "max_translation_mm": TRACKER_BOUND_MM, **overrides})

    def with_(self, **changes) -> "RefinerConfig":
        return replace(self, **changes)


@dataclass(frozen=True)
class RefineResult:
    """What `Refiner.refine` returns.

    Attributes:
        pose: (4, 4) float64 refined T_world_cam, the lowest-loss pose of the trajectory.
        trajectory: (N, 4, 4) float64 every pose visited, the initial pose first and `pose` last (it is
            repeated at the end when it was visited earlier).
        losses: (N,) float64 the refiner's loss of each trajectory pose at the finest size (inf where
            not finite; NaN where not scored, with `select="final"`); `losses[0]` is the initial pose's,
            `losses[-1]` the result's.
        timings: stage -> seconds: `cast_s` (Embree), `optimise_s` (torch steps, cast excluded),
            `select_s` (scoring the trajectory at the finest size, cast included).
        scale: the frame's own score scale, set by `CaseParts.refine` when it scored hypotheses: their
            median coarse verifier score (the evidence gate relative to the frame,
            `VerifierConfig.relative_gate`); NaN otherwise.
    """

    pose: np.ndarray
    trajectory: np.ndarray
    losses: np.ndarray
    timings: dict[str, float]
    scale: float = float("nan")


@dataclass(frozen=True)
class Level:
    """The target of one coarse-to-fine level: the camera at that size and the target depth sampled at
    its pixels."""

    camera: Camera
    target: torch.Tensor  # (1, h, w) float32, 0 where unknown
    target_valid: torch.Tensor  # (1, h, w) bool
    mask: torch.Tensor | None = None  # (1, h, w) bool, the pixels compared (the field of view); None: all


@dataclass
class _Eval:
    cost: torch.Tensor  # (B,) float64, inf where not finite
    grad: torch.Tensor | None = None  # (B, 6) float64
    hess: torch.Tensor | None = None  # (B, 6, 6) float64
    render: DepthResult | None = None  # the depth rendered at the poses, when asked (`keep_render`)


class CastClock:
    """Seconds spent in Embree casts during one call (call-local, so that calls never share it)."""

    def __init__(self) -> None:
        self.seconds = 0.0


@dataclass(frozen=True)
class Scene:
    """What the objective needs of a case: its differentiable renderer and SDF tensors (read only)."""

    renderer: DepthRenderer
    sdf: torch.Tensor
    world_to_index: torch.Tensor
    sdf_step: float

    @classmethod
    def of(cls, renderer: DepthRenderer, sdf: SDFGrid) -> "Scene":
        grid, world_to_index = sdf.torch(dtype=torch.float64)
        return cls(renderer, grid, world_to_index, 0.1 * float(np.linalg.norm(sdf.affine[:3, :3], axis=0).min()))


def target_level(target_depth: np.ndarray | torch.Tensor, camera: Camera, size: int,
                 mask: np.ndarray | torch.Tensor | None = None) -> Level:
    """The target depth `(H, W)` (positive where known; 0 or non-finite: unknown) at `size` px wide.
    `mask (H, W)` bool: the pixels to compare (the scope's field of view; None: all). Outside it
    neither the target nor a render counts: such a pixel is neither compared nor charged as a miss."""
    d = torch.as_tensor(np.asarray(target_depth) if not isinstance(target_depth, torch.Tensor)
                        else target_depth).to(torch.float32)
    if d.shape != (camera.height, camera.width):
        raise ValueError(f"target depth must be {(camera.height, camera.width)}, got {tuple(d.shape)}")
    valid = torch.isfinite(d) & (d > 0)
    h = max(1, int(round(size * camera.height / camera.width)))
    m = None
    if mask is not None:
        if tuple(np.shape(mask)) != (camera.height, camera.width):
            raise ValueError(f"mask must be {(camera.height, camera.width)}, got {tuple(np.shape(mask))}")
        inside = torch.as_tensor(np.asarray(mask, dtype=bool))
        valid = valid & inside
        # the level's pixels whose samples lie wholly inside, as the target's are known (`sample_depth`)
        m = inside[None] if (h, size) == tuple(d.shape) else sample_depth(torch.zeros_like(d), inside, (h, size))[1]
    d = torch.where(valid, d, torch.zeros_like(d))
    cam = camera.resized(size, h)
    if (h, size) == tuple(d.shape):
        return Level(cam, d[None], valid[None], m)
    return Level(cam, *sample_depth(d, valid, (h, size)), m)


def in_trust_region(T: torch.Tensor, T_init: torch.Tensor, config: "RefinerConfig") -> torch.Tensor:
    """(B,) bool: which poses `T (B, 4, 4)` lie within `config.max_rotation_rad` (rad) and
    `config.max_translation_mm` (mm, camera centre) of `T_init (4, 4)`; all of them when both are inf."""
    if config.max_rotation_rad == float("inf") and config.max_translation_mm == float("inf"):
        return torch.ones(T.shape[0], dtype=torch.bool)
    angle = rotation_angle(T_init[None], T)
    shift = (T[:, :3, 3] - T_init[:3, 3]).norm(dim=-1)
    return (angle <= config.max_rotation_rad) & (shift <= config.max_translation_mm)


class Objective:
    """The refiner's loss at one level, for one call: poses `(B, 4, 4)` float64 -> cost `(B,)`, and
    optionally the Levenberg-Marquardt model (gradient and Gauss-Newton matrix w.r.t. a right
    increment). Everything it reads is fixed at construction (the target, `T_init`, whether the prior
    is on), so evaluating it changes nothing but `clock`; two objectives never interfere.

    Args:
        scene: the case's renderer and SDF.
        config: the refiner's settings (loss weights, Huber delta, priors, trust region).
        level: the target at this level's size.
        T_init: (4, 4) float64 the pose the prior (and, by default, the trust region) refer to.
        prior_on: whether the tracker prior is part of this level's loss.
        clock: where the seconds of Embree casts are added (a fresh one if None).
        bound_centre: (4, 4) float64 the pose the trust region is centred on, when not `T_init`
            (e.g. the tracked pose, while the prior refers to the pose head's proposal).
    """

    def __init__(self, scene: Scene, config: "RefinerConfig", level: Level, T_init: torch.Tensor,
                 prior_on: bool, clock: CastClock | None = None, bound_centre: torch.Tensor | None = None) -> None:
        self.scene = scene
        self.config = config
        self.level = level
        self.T_init = T_init
        self.bound_centre = T_init if bound_centre is None else bound_centre
        self.prior_on = prior_on and (config.prior_rot > 0 or config.prior_trans > 0)
        self.clock = CastClock() if clock is None else clock

    # --- the loss ---------------------------------------------------------------------------------
    def cost(self, T: torch.Tensor) -> torch.Tensor:
        """(B,) float64 loss of poses `T (B, 4, 4)`, inf where not finite."""
        return self.evaluate(T).cost

    def evaluate(self, T: torch.Tensor, with_model: bool = False, keep_render: bool = False) -> _Eval:
        """Loss of poses `T (B, 4, 4)` float64; with the LM model (gradient and Gauss-Newton matrix
        w.r.t. a right increment) if asked; with `keep_render` (no model), also the rendered depth and
        its faces (the verifier's shading term reuses the cast)."""
        cfg, level = self.config, self.level
        tri = self._cast(T)
        with torch.no_grad():
            dr = self.scene.renderer.reintersect(T.to(torch.float32), level.camera, tri, with_jacobian=with_model)
            valid = self._in_view(dr.valid)
            # the model needs the loss's own residual: computed once (lm needs render_loss="logdepth")
            residual = (logdepth_residual(dr.depth, valid, level.target, level.target_valid, cfg.contrast_fit)
                        if with_model else None)
            render = self._render_cost(dr.depth, valid, residual).to(torch.float64)
            if with_model:
                s, grad_s = self._sdf_gradient(T)
            else:
                s = self._sdf_value(T)
            f, f1, f2 = sdf_loss_derivatives(s, cfg.sdf)
            cost = cfg.lambda_r * render + cfg.lambda_s * f + self.prior(T)
            cost = torch.where(torch.isfinite(cost), cost, torch.full_like(cost, np.inf))
            if not with_model:
                return _Eval(cost, render=dr if keep_render else None)
            grad, hess = self._render_model(dr, residual)
            self.add_prior_model(T, grad, hess)
            # SDF term: the centre moves by R v to first order (omega does not move it), so
            # d s / d v = R^T grad s; Gauss-Newton curvature max(f'', 0) a a^T.
            a = (T[:, :3, :3].transpose(1, 2) @ grad_s[..., None]).squeeze(-1)
            grad[:, :3] += cfg.lambda_s * f1[:, None] * a
            hess[:, :3, :3] += cfg.lambda_s * f2.clamp_min(0.0)[:, None, None] * (a[:, :, None] * a[:, None, :])
        return _Eval(cost, grad, hess)

    def differentiable_cost(self, T: torch.Tensor) -> torch.Tensor:
        """(B,) loss of poses `T` with autograd through the renderer (for first-order steppers)."""
        cfg = self.config
        tri = self._cast(T)
        dr = self.scene.renderer.reintersect(T.to(torch.float32), self.level.camera, tri)
        render = self._render_cost(dr.depth, self._in_view(dr.valid)).to(torch.float64)
        return (cfg.lambda_r * render + cfg.lambda_s * sdf_loss(self._sdf_value(T), cfg.sdf)
                + self.prior(T))

    def in_trust_region(self, T: torch.Tensor) -> torch.Tensor:
        """(B,) bool: poses within `max_rotation_rad` / `max_translation_mm` of `bound_centre`."""
        return in_trust_region(T, self.bound_centre, self.config)

    # --- the tracker prior ------------------------------------------------------------------------
    def prior(self, T: torch.Tensor) -> torch.Tensor:
        """Tracker prior `(B,)`: `prior_rot * 2 (1 - cos theta) + prior_trans * |t - t_0|^2` w.r.t.
        `T_init` (`2 (1 - cos theta) = 3 - tr(R_0^T R)`: smooth, also for autograd at theta = 0);
        zero where it is off (`prior_on`)."""
        cfg = self.config
        cost = torch.zeros(T.shape[0], dtype=T.dtype)
        if not self.prior_on:
            return cost
        if cfg.prior_rot > 0:
            M = self.T_init[None, :3, :3].transpose(1, 2).to(T.dtype) @ T[:, :3, :3]
            cost = cost + cfg.prior_rot * (3.0 - torch.diagonal(M, dim1=1, dim2=2).sum(-1))
        if cfg.prior_trans > 0:
            cost = cost + cfg.prior_trans * (T[:, :3, 3] - self.T_init[:3, 3]).square().sum(-1)
        return cost

    def add_prior_model(self, T: torch.Tensor, grad: torch.Tensor, hess: torch.Tensor) -> None:
        """Add the prior's gradient and Gauss-Newton matrix w.r.t. a right increment, in place: with
        `M = R_0^T R`, `d tr(M exp(w^)) / dw = -2 vee((M - M^T) / 2)` (= -2 sin(theta) n), so the rotation
        part is `2 vee(skew M)`, `2 I`; the centre moves by `R v`, so the translation part is
        `2 R^T (t - t_0)`, `2 I`."""
        cfg = self.config
        if not self.prior_on:
            return
        eye = torch.eye(3, dtype=torch.float64)
        if cfg.prior_rot > 0:
            M = self.T_init[None, :3, :3].transpose(1, 2) @ T[:, :3, :3]
            grad[:, 3:] += 2 * cfg.prior_rot * vee(M)  # vee takes the antisymmetric part
            hess[:, 3:, 3:] += 2 * cfg.prior_rot * eye
        if cfg.prior_trans > 0:
            dt = (T[:, :3, 3] - self.T_init[:3, 3])[..., None]
            grad[:, :3] += 2 * cfg.prior_trans * (T[:, :3, :3].transpose(1, 2) @ dt).squeeze(-1)
            hess[:, :3, :3] += 2 * cfg.prior_trans * eye

    # --- pieces -----------------------------------------------------------------------------------
    def _cast(self, T: torch.Tensor) -> torch.Tensor:
        """Hit triangle ids `(B, H, W)` at poses `T (B, 4, 4)`: only the ids, which is all the
        re-intersection needs (cheaper than `Raycaster.cast`, which also gathers normals)."""
        t0 = time.perf_counter()
        camera, renderer = self.level.camera, self.scene.renderer
        B, H, W = T.shape[0], camera.height, camera.width
        Tn = T.detach().to(torch.float32).numpy()
        rays = renderer.rays(camera, torch.float32, torch.device("cpu"))[0].numpy()  # (HW, 3)
        dirs = np.matmul(rays[None], Tn[:, :3, :3].transpose(0, 2, 1)).reshape(-1, 3)
        origins = np.repeat(Tn[:, :3, 3], H * W, axis=0)
        _, tri = renderer.raycaster.intersect(origins, dirs)
        self.clock.seconds += time.perf_counter() - t0
        return torch.from_numpy(tri.reshape(B, H, W))

    def _render_cost(self, depth, valid, residual=None) -> torch.Tensor:
        """(B,) render loss; `residual`: its `logdepth_residual`, when the caller has it already."""
        cfg, level = self.config, self.level
        if residual is not None:
            return logdepth_residual_loss(*residual, delta=cfg.huber_delta, miss=cfg.miss_residual)
        if cfg.render_loss == "msssim":
            return msssim_render_loss(depth, valid, level.target, level.target_valid, sigma=cfg.msssim_sigma)
        return logdepth_render_loss(depth, valid, level.target, level.target_valid,
                                    delta=cfg.huber_delta, miss=cfg.miss_residual, contrast=cfg.contrast_fit)

    def _sdf_value(self, T: torch.Tensor) -> torch.Tensor:
        return sample_sdf(T[:, :3, 3], self.scene.sdf, self.scene.world_to_index)

    def _sdf_gradient(self, T: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """SDF `(B,)` at the camera centres and its world gradient `(B, 3)` (central differences over a
        tenth of a voxel, exact inside a trilinear cell), in one sampling call."""
        h = self.scene.sdf_step
        offsets = torch.cat([torch.zeros(1, 3, dtype=T.dtype), h * torch.eye(3, dtype=T.dtype),
                             -h * torch.eye(3, dtype=T.dtype)])
        s = sample_sdf(T[:, None, :3, 3] + offsets, self.scene.sdf, self.scene.world_to_index)
        return s[:, 0], (s[:, 1:4] - s[:, 4:7]) / (2 * h)

    def _in_view(self, valid: torch.Tensor) -> torch.Tensor:
        """Rendered hits `(B, h, w)` restricted to the level's field of view (if it has one)."""
        return valid if self.level.mask is None else valid & self.level.mask

    def _render_model(self, dr, residual: tuple[torch.Tensor, torch.Tensor, torch.Tensor]
                      ) -> tuple[torch.Tensor, torch.Tensor]:
        """Gradient `(B, 6)` and Gauss-Newton matrix `(B, 6, 6)` of lambda_r * the log-depth loss: IRLS
        with Huber weights on `r = x - x_e`, whose Jacobian is `J / d` minus its mean over C.
        `residual`: `(r, common, union)` of `logdepth_residual` at the rendered depth `dr`."""
        cfg = self.config
        B = dr.depth.shape[0]
        r, common, union = residual
        cm = common.to(r.dtype)
        J = dr.jacobian / torch.where(common, dr.depth, torch.ones_like(dr.depth))[..., None]
        J = (J - (_masked_mean_vec(J, cm))[:, None, None]) * cm[..., None]
        a = r.abs()
        w = torch.where(a <= cfg.huber_delta, torch.ones_like(a), cfg.huber_delta / a.clamp_min(1e-12)) * cm
        n_union = union.to(r.dtype).sum((1, 2)).clamp_min(1.0)
        Jf = J.reshape(B, -1, 6)
        wf = (w / n_union[:, None, None]).reshape(B, -1, 1)
        grad = cfg.lambda_r * (Jf * (wf * r.reshape(B, -1, 1))).sum(1)
        hess = cfg.lambda_r * (Jf * wf).transpose(1, 2) @ Jf
        return grad.to(torch.float64), hess.to(torch.float64)


Record = Callable[[torch.Tensor, torch.Tensor], None]
"""`record(poses (N, 4, 4), costs (N,))`: called by a stepper with every iterate it keeps."""


def lm_steps(objective: Objective, T: torch.Tensor, n_steps: int, record: Record, record_start: bool
             ) -> tuple[torch.Tensor, torch.Tensor]:
    """`n_steps` Levenberg-Marquardt trials for every hypothesis in `T (B, 4, 4)`; a trial is kept
    if it lowers the loss (the damping falls by 3), else the damping grows by 4. A hypothesis stops
    once its step is below `_CONVERGED` (mm and rad) or its damping reaches `_MAX_DAMPING`; the
    rest go on batched. Returns the poses and their losses at the objective's level."""
    cfg = objective.config
    T = T.clone()
    ev = objective.evaluate(T, with_model=True)
    if record_start:
        record(T, ev.cost)
    lam = torch.full((T.shape[0],), cfg.lm_damping, dtype=torch.float64)
    active = torch.ones(T.shape[0], dtype=torch.bool)
    for j in range(n_steps):
        idx = torch.nonzero(active).squeeze(1)
        if len(idx) == 0:
            break
        xi = _lm_step(ev.grad[idx], ev.hess[idx], lam[idx], cfg.max_step_mm, cfg.max_step_rad)
        T_try = T[idx] @ se3_exp(xi)
        ok = torch.isfinite(T_try).flatten(1).all(1) & objective.in_trust_region(T_try)
        T_try = torch.where(ok[:, None, None], T_try, T[idx])
        last = j == n_steps - 1  # no step follows: the trial's cost is all that is needed, not its model
        ev_try = objective.evaluate(T_try, with_model=not last)
        better = ok & (ev_try.cost < ev.cost[idx])
        if better.any():
            record(T_try[better], ev_try.cost[better])
            kept = idx[better]
            T[kept] = T_try[better]
            ev.cost[kept] = ev_try.cost[better]
            if not last:
                ev.grad[kept], ev.hess[kept] = ev_try.grad[better], ev_try.hess[better]
        lam[idx] = torch.where(better, (lam[idx] / 3.0).clamp_min(1e-6), lam[idx] * 4.0)
        tiny = (xi[:, :3].norm(dim=1) < _CONVERGED) & (xi[:, 3:].norm(dim=1) < _CONVERGED)
        active[idx] = ~tiny & (lam[idx] < _MAX_DAMPING)
    return T, ev.cost


def adam_steps(objective: Objective, T: torch.Tensor, n_steps: int, record: Record, record_start: bool
               ) -> tuple[torch.Tensor, torch.Tensor]:
    """`n_steps` Adam steps on `xi` for every hypothesis, `T exp(xi)`, from a fresh optimiser state;
    a hypothesis whose loss or gradient is not finite gets no gradient. Returns the last poses and
    their losses at the objective's level."""
    cfg = objective.config
    B = T.shape[0]
    v = torch.zeros(B, 3, dtype=torch.float64, requires_grad=True)
    w = torch.zeros(B, 3, dtype=torch.float64, requires_grad=True)
    opt = torch.optim.Adam([{"params": [v], "lr": cfg.lr_trans_mm}, {"params": [w], "lr": cfg.lr_rot_rad}])
    T_cur = T
    for j in range(n_steps + 1):
        with torch.enable_grad():
            T_cur = T @ se3_exp(torch.cat([v, w], dim=-1))
            cost = objective.differentiable_cost(T_cur)
        finite = torch.isfinite(cost)
        cost_seen = torch.where(finite, cost.detach(), torch.full_like(cost, np.inf))
        if j > 0 or record_start:
            record(T_cur.detach(), cost_seen)
        if j == n_steps:
            break
        opt.zero_grad()
        with torch.enable_grad():
            torch.where(finite, cost, torch.zeros_like(cost)).sum().backward()
        for p in (v, w):
            bad = ~torch.isfinite(p.grad).all(1) | ~finite
            p.grad[bad] = 0.0
        v_prev, w_prev = v.detach().clone(), w.detach().clone()
        opt.step()
        with torch.no_grad():
            bad = ~(torch.isfinite(v).all(1) & torch.isfinite(w).all(1))
            v[bad], w[bad] = v_prev[bad], w_prev[bad]
    return T_cur.detach(), cost_seen


STEPPERS = {"lm": lm_steps, "adam": adam_steps}
"""`RefinerConfig.optimizer` -> the stepper that runs it."""


class Refiner:
    """The DiffRend refiner for one case. It holds only what is fixed per case (the scene and the
    settings); everything one call needs lives in that call's `Objective`s, so calls never interfere.

    Args:
        renderer: differentiable depth of the case's mesh (build once per case).
        sdf: the case's SDF grid (negative inside the lumen).
        config: settings; see `RefinerConfig`.
    """

    def __init__(self, renderer: DepthRenderer, sdf: SDFGrid, config: RefinerConfig = RefinerConfig()) -> None:
        self.renderer = renderer
        self.config = config
        self.scene = Scene.of(renderer, sdf)

    def objective(self, target_depth: np.ndarray | torch.Tensor, camera: Camera, T_init: np.ndarray | torch.Tensor,
                  size: int | None = None, level_index: int | None = None, clock: CastClock | None = None
                  ) -> Objective:
        """The objective at `size` px (default: the finest level's) against `target_depth (H, W)`, with
        the tracker prior w.r.t. `T_init (4, 4)` where level `level_index` (default: the last) has it."""
        cfg = self.config
        level = target_level(target_depth, camera, cfg.sizes[-1] if size is None else size)
        li = len(cfg.sizes) - 1 if level_index is None else level_index
        return Objective(self.scene, cfg, level, _as_pose(T_init), self.prior_at(li), clock)

    def refine(self, T_init: np.ndarray | torch.Tensor, target_depth: np.ndarray | torch.Tensor,
               camera: Camera, starts: np.ndarray | torch.Tensor | None = None,
               mask: np.ndarray | torch.Tensor | None = None,
               bound_centre: np.ndarray | torch.Tensor | None = None) -> RefineResult:
        """Refine `T_init (4, 4)` T_world_cam (mm) against `target_depth (H, W)` for `camera` (H, W).

        `target_depth` is positive where known, at any scale (a relative estimate) or in mm (the true
        depth); 0 or non-finite values mark unknown pixels. `starts (S, 4, 4)`: extra starting poses
        (e.g. hypotheses) after the config's rotations of `T_init`; the prior and the trust region
        still refer to `T_init`. `mask (H, W)` bool: the pixels compared (the scope's field of view;
        None: all). `bound_centre (4, 4)`: the pose the trust region is centred on instead (the
        tracked pose, when `T_init` is another method's proposal); starts beyond it are dropped,
        `T_init` itself always kept.
        """
        cfg = self.config
        t_start = time.perf_counter()
        clock = CastClock()
        T0 = _as_pose(T_init)
        levels = {size: target_level(target_depth, camera, size, mask) for size in set(cfg.sizes)}  # a size may repeat
        centre = None if bound_centre is None else _as_pose(bound_centre)
        objectives = [Objective(self.scene, cfg, levels[size], T0, self.prior_at(li), clock, centre)
                      for li, size in enumerate(cfg.sizes)]
        final = objectives[-1]

        axial = tuple(s for s in cfg.start_axial_mm if s <= cfg.max_translation_mm)
        if axial and cfg.start_axial_clearance_mm > 0:
            clearance = -float(sample_sdf(T0[None, :3, 3], self.scene.sdf, self.scene.world_to_index)[0])
            axial = axial if clearance >= cfg.start_axial_clearance_mm else ()
        T = _starts(T0, tuple(a for a in cfg.start_angles_rad if a <= cfg.max_rotation_rad), axial)  # (B, 4, 4)
        if centre is not None:  # the starts about T_init, within the region about the centre (T_init kept)
            keep = final.in_trust_region(T)
            keep[0] = True
            T = T[keep]
        if starts is not None:
            extra = _as_pose(starts).reshape(-1, 4, 4)
            T = torch.cat([T, extra[final.in_trust_region(extra)]])
        visited = _Visited()
        step = STEPPERS[cfg.optimizer]
        for k in range(cfg.repeats):
            for li, (objective, n_steps) in enumerate(zip(objectives, cfg.steps)):
                first = k == 0 and li == 0  # only the first level records its starting poses
                at_final = objective.level.camera == final.level.camera
                # (select="final") the finest level records its starts too: their loss comes free
                record_start = first or (cfg.select == "final" and at_final)
                T, cost = step(objective, T, n_steps, lambda p, c, f=at_final: visited.add(p, c, f), record_start)
                if first and cfg.keep_starts and T.shape[0] > cfg.keep_starts:
                    T = T[torch.argsort(cost)[: cfg.keep_starts]]
        t_opt = time.perf_counter()
        cast_opt = clock.seconds

        poses, losses = visited.poses(), visited.losses()
        unknown = torch.isnan(losses)
        if cfg.select == "visited":
            if unknown.any():
                losses[unknown] = final.cost(poses[unknown])
            pool, pool_losses = poses, losses
        else:  # the initial pose (scored now), then the finest-level iterates: the initial pose wins ties
            pool = torch.cat([poses[:1], poses[~unknown]])
            pool_losses = torch.cat([final.cost(poses[:1]), losses[~unknown]])
        best = int(torch.argmin(pool_losses))  # the first minimum: the initial pose wins ties
        traj, loss_np = poses.numpy(), losses.numpy()
        if cfg.select == "visited":
            if best != len(traj) - 1:
                traj = np.concatenate([traj, traj[best:best + 1]])
                loss_np = np.concatenate([loss_np, loss_np[best:best + 1]])
        else:
            loss_np[0] = float(pool_losses[0])  # the initial pose (the first start)
            if not (best == len(pool) - 1 and not unknown[-1]):
                traj = np.concatenate([traj, pool[best:best + 1].numpy()])
                loss_np = np.concatenate([loss_np, pool_losses[best:best + 1].numpy()])
        t_end = time.perf_counter()
        timings = {"cast_s": clock.seconds, "optimise_s": (t_opt - t_start) - cast_opt,
                   "select_s": t_end - t_opt}
        return RefineResult(pose=traj[-1].copy(), trajectory=traj, losses=loss_np, timings=timings)

    def loss(self, T_world_cam: np.ndarray | torch.Tensor, target_depth: np.ndarray | torch.Tensor,
             camera: Camera, size: int | None = None, T_init: np.ndarray | torch.Tensor | None = None
             ) -> np.ndarray:
        """The refiner's loss `(B,)` of poses `(B, 4, 4)` or `(4, 4)` at `size` px (default: the finest
        level), the quantity `refine` selects its result by; the tracker prior (where it is on at the
        finest level) is taken w.r.t. `T_init` (default: the first pose)."""
        T = _as_pose(T_world_cam)
        T = T[None] if T.ndim == 2 else T
        return self.objective(target_depth, camera, T[0] if T_init is None else T_init, size).cost(T).numpy()

    def prior_at(self, level_index: int) -> bool:
        """Whether the tracker prior is part of the loss at level `level_index`."""
        cfg = self.config
        on = cfg.prior_levels == "all" or level_index < len(cfg.sizes) - 1
        return on and (cfg.prior_rot > 0 or cfg.prior_trans > 0)


class _Visited:
    """Every iterate in visiting order, with its loss at the finest level where already known."""

    def __init__(self) -> None:
        self._poses: list[torch.Tensor] = []
        self._losses: list[float] = []

    def add(self, poses: torch.Tensor, costs: torch.Tensor, final: bool) -> None:
        """Record poses `(N, 4, 4)` with their losses (kept only if they are finest-level losses)."""
        self._poses.extend(p.clone() for p in poses)
        self._losses.extend(costs.tolist() if final else [float("nan")] * len(poses))

    def poses(self) -> torch.Tensor:
        return torch.stack(self._poses)

    def losses(self) -> torch.Tensor:
        """(N,) float64, NaN where still to be scored at the finest level."""
        return torch.tensor(self._losses, dtype=torch.float64)


def _masked_mean_vec(x: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Mean of `x (B, H, W, C)` over `mask (B, H, W)` float, `(B, C)`."""
    return (x * mask[..., None]).sum((1, 2)) / mask.sum((1, 2)).clamp_min(1.0)[:, None]


def _lm_step(grad: torch.Tensor, hess: torch.Tensor, lam: torch.Tensor, max_mm: float, max_rad: float
             ) -> torch.Tensor:
    """Damped Gauss-Newton step `(B, 6)`: `(H + lam diag(H)) xi = -g`, shortened to the step limits."""
    diag = torch.diagonal(hess, dim1=1, dim2=2)
    floor = 1e-9 * diag.amax(1, keepdim=True).clamp_min(1e-12)
    A = hess + torch.diag_embed(lam[:, None] * diag.clamp_min(0.0) + floor)
    xi = -torch.linalg.solve(A, grad[..., None]).squeeze(-1)
    xi = torch.where(torch.isfinite(xi), xi, torch.zeros_like(xi))
    scale = torch.minimum(max_mm / xi[:, :3].norm(dim=1).clamp_min(1e-12),
                          max_rad / xi[:, 3:].norm(dim=1).clamp_min(1e-12)).clamp_max(1.0)
    return xi * scale[:, None]


def _starts(T0: torch.Tensor, angles: tuple[float, ...], axial_mm: tuple[float, ...] = ()) -> torch.Tensor:
    """`(1 + 4 len(angles) + 2 len(axial_mm), 4, 4)`: T0, then T0 exp(+-a e_x) and T0 exp(+-a e_y)
    (camera axes) per angle, then T0 moved by +-s mm along its optical axis (camera z) per distance."""
    xis = [torch.zeros(6, dtype=T0.dtype)]
    for a in angles:
        for axis in (3, 4):
            for sign in (1.0, -1.0):
                xi = torch.zeros(6, dtype=T0.dtype)
                xi[axis] = sign * a
                xis.append(xi)
    for s in axial_mm:
        for sign in (1.0, -1.0):
            xi = torch.zeros(6, dtype=T0.dtype)
            xi[2] = sign * s
            xis.append(xi)
    return T0[None] @ se3_exp(torch.stack(xis))


def _as_pose(T: np.ndarray | torch.Tensor) -> torch.Tensor:
    T = torch.as_tensor(np.array(T, dtype=np.float64) if not isinstance(T, torch.Tensor) else T).detach().to(torch.float64)
    if T.shape[-2:] != (4, 4) or not torch.isfinite(T).all():
        raise ValueError("T_init must be a finite (4, 4) pose")
    return T.clone()
