"""The pose networks' training loss (DESIGN §5 "Pose loss", paper Sec. 2.3), as pure functions.

For one refinement step with predicted pose `T_hat` and true pose `T` (both `T_world_cam`, mm):

    L_pose   = lambda_t   * angle(t_hat, t)                      translation direction, rad
             + lambda_rot * ||log(R_hat^T R)||                   rotation geodesic, rad
             + lambda_tm  * | |t_hat| - |t| |                     translation magnitude, mm
    L_render = 1 - MS-SSIM(norm(d_hat), norm(d))                 depth at T_hat vs depth at T
    L_step   = L_pose + lambda_r * L_render
    L_total  = sum_{i=1..N} gamma^(N - i) L_step^(i)             gamma = 0.6, the last step weighs 1

Weights (paper): lambda_t = 1, lambda_rot = 1, lambda_tm = 100 per metre = **0.1 per mm**, lambda_r = 0.5.

**Which t.** Absolute positions in CT coordinates have no meaningful direction, so `t` and `t_hat` are
*relative* translations from the pair's initial pose `T_0` (the pose the network started from, the
same for every step of the sequence), expressed in the initial camera frame:

    t     = translation of T_0^-1 T       = R_0^T (c - c_0)       where the network should move
    t_hat = translation of T_0^-1 T_hat   = R_0^T (c_hat - c_0)   where it did move (all steps so far)

(`c` are camera centres.) This is the paper's relative transformation that the network regresses; the
direction term asks the network to move the camera the right way, the magnitude term the right
distance. Both are invariant to the choice of frame orientation, so only the origin `c_0` matters.
The rotation term is frame-independent: `R_hat^T R` is the same for absolute and relative rotations.

**Robust at t -> 0.** The direction is `atan2(|t_hat x t|, t_hat . t)` (the arccos of the normalised dot
product, 0 when `t_hat = t` up to rounding, without arccos' infinite slope at 1), multiplied by gates
`g_tau(|t|) g_eps(|t_hat|)`, `g_tau(x) = x^2 / (x^2 + tau^2)`:
- `tau = direction_tau` (0.1 mm) on the true translation: a pair perturbed by rotation only (`t = 0`)
  has no direction to learn, and the term fades out smoothly below a tenth of a millimetre (unchanged
  to 1 % above 1 mm);
- `eps = direction_eps` (0.001 mm) on the prediction, a numerical guard only: the angle's gradient
  grows like `1 / |t_hat|` and is undefined at `t_hat = 0`; the gate bounds it by about `1 / eps`.
  A larger `eps` would also push a wrongly directed small step to shrink rather than turn, a barrier
  for a network that starts with steps of a few hundredths of a millimetre, so it stays far below them.
With the gates every value and gradient is finite, including `t = 0` or `t_hat = 0` exactly.

**Render term.** `losses.render.msssim_render_loss` with `normalization="shared_max"`: the two depth
maps of a pair are divided by one shared scale, the largest valid depth of either map (detached, so
the scale is a normaliser, not something to learn), so they lie in [0, 1] and keep their relative
scale; pixels without surface (depth 0) become 1, "far". MS-SSIM keeps its 5 levels; the window is
the largest odd size <= 11 for which the coarsest level still fits (`side > 16 (win - 1)`): 7 at
128 px, 11 at 224 px, 3 at 64 px. Why this differs from the refiner's normalisation: see
`losses/render.py`.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from bronchopt.geometry.se3 import inverse, rotation_angle
from bronchopt.losses.render import msssim_render_loss

__all__ = [
    "PoseLossConfig",
    "PoseLossTerms",
    "SequenceLoss",
    "relative_translation",
    "translation_direction_loss",
    "rotation_geodesic_loss",
    "translation_magnitude_loss",
    "pose_loss",
    "render_loss",
    "sequence_weights",
    "sequence_loss",
    "pose_sequence_loss",
]


@dataclass(frozen=True)
class PoseLossConfig:
    """Weights of the pose network's loss (paper values)."""

    lambda_t: float = 1.0
    """translation direction weight, per rad."""
    lambda_rot: float = 1.0
    """rotation geodesic weight, per rad."""
    lambda_tm: float = 0.1
    """translation magnitude weight, per mm (the paper's 100 per metre)."""
    lambda_r: float = 0.5
    """render (1 - MS-SSIM) weight."""
    gamma: float = 0.6
    """sequence decay: step i of N weighs gamma^(N - i)."""
    direction_tau: float = 0.1
    """mm; true translations well below this have no direction (gate `x^2 / (x^2 + tau^2)` on |t|)."""
    direction_eps: float = 1e-3
    """mm; the same gate on |t_hat|, a numerical guard that bounds the gradient by about 1 / eps."""

    def __post_init__(self) -> None:
        if min(self.lambda_t, self.lambda_rot, self.lambda_tm, self.lambda_r) < 0:
            raise ValueError("loss weights must be >= 0")
        if not 0.0 < self.gamma <= 1.0 or self.direction_tau <= 0 or self.direction_eps <= 0:
            raise ValueError("gamma must be in (0, 1], direction_tau and direction_eps > 0")



@dataclass(frozen=True)
class PoseLossTerms:
    """Per-item terms of one step, each (B,): direction (rad), rotation (rad), magnitude (mm), render
    (1 - MS-SSIM, or None without depths), and `total = L_pose + lambda_r L_render` (weighted)."""

    direction: torch.Tensor
    rotation: torch.Tensor
    magnitude: torch.Tensor
    render: torch.Tensor | None
    total: torch.Tensor


@dataclass(frozen=True)
class SequenceLoss:
    """`pose_sequence_loss` result.

    Attributes:
        loss: () scalar, the batch mean of the weighted sum over steps.
        per_item: (B,) the weighted sum over steps per pair.
        steps: one `PoseLossTerms` per step, in order.
        weights: (N,) the sequence weights used.
    """

    loss: torch.Tensor
    per_item: torch.Tensor
    steps: list[PoseLossTerms]
    weights: torch.Tensor


def relative_translation(T_world_ref: torch.Tensor, T_world_cam: torch.Tensor) -> torch.Tensor:
    """Translation `(..., 3)` mm of `T_ref_cam = T_world_ref^-1 T_world_cam`: the camera centre in the
    reference camera's frame."""
    return (inverse(T_world_ref) @ T_world_cam)[..., :3, 3]


def _at_least_float32(*xs: torch.Tensor) -> tuple[torch.Tensor, ...]:
    return tuple(x.to(torch.promote_types(x.dtype, torch.float32)) for x in xs)


def _safe_norm(x: torch.Tensor) -> torch.Tensor:
    """|x| over the last dim with gradient 0 (not NaN) at x = 0."""
    sq = (x * x).sum(-1)
    pos = sq > 0
    return torch.where(pos, torch.sqrt(torch.where(pos, sq, torch.ones_like(sq))), torch.zeros_like(sq))


def _gate(norm: torch.Tensor, tau: float) -> torch.Tensor:
    n2 = norm * norm
    return n2 / (n2 + tau * tau)


def translation_direction_loss(
    t_hat: torch.Tensor, t: torch.Tensor, tau: float = 0.1, eps: float = 1e-3
) -> torch.Tensor:
    """Gated angle `(...)` rad between translations `t_hat, t (..., 3)` mm (see the module docstring).

    `g_tau(|t|) g_eps(|t_hat|) atan2(|t_hat x t|, t_hat . t)`; 0 when `t_hat = t`, finite with finite
    gradients everywhere, including zero vectors.
    """
    cross = _safe_norm(torch.linalg.cross(t_hat, t, dim=-1))
    dot = (t_hat * t).sum(-1)
    defined = (cross != 0) | (dot != 0)
    # atan2's gradient is 0/0 at (0, 0); substitute a harmless point there (the gates zero the term).
    angle = torch.atan2(torch.where(defined, cross, torch.zeros_like(cross)),
                        torch.where(defined, dot, torch.ones_like(dot)))
    return _gate(_safe_norm(t), tau) * _gate(_safe_norm(t_hat), eps) * angle


def rotation_geodesic_loss(R_hat: torch.Tensor, R: torch.Tensor) -> torch.Tensor:
    """`||log(R_hat^T R)||` `(...)` rad in [0, pi] for rotations (or poses) `(..., 3, 3)` / `(..., 4, 4)`.

    Evaluated as `atan2(|vee(R_hat^T R)|, (tr - 1) / 2)` (`se3.rotation_angle`), accurate near 0; at
    `R_hat = R` the value is 0 and the gradient finite.
    """
    return rotation_angle(R_hat, R)


def translation_magnitude_loss(t_hat: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
    """`| |t_hat| - |t| |` `(...)` mm for translations `(..., 3)` mm."""
    return (_safe_norm(t_hat) - _safe_norm(t)).abs()


def pose_loss(
    T_hat: torch.Tensor, T_true: torch.Tensor, T_init: torch.Tensor, config: PoseLossConfig = PoseLossConfig()
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """`L_pose` and its terms for predicted, true and initial poses `T_world_cam (B, 4, 4)` mm.

    Returns `(weighted total, direction rad, rotation rad, magnitude mm)`, each (B,). Computed in at
    least float32 with autocast off.
    """
    with torch.autocast(T_hat.device.type, enabled=False):
        T_hat, T_true, T_init = _at_least_float32(T_hat, T_true, T_init)
        t_hat = relative_translation(T_init, T_hat)
        t = relative_translation(T_init, T_true)
        direction = translation_direction_loss(t_hat, t, config.direction_tau, config.direction_eps)
        rotation = rotation_geodesic_loss(T_hat, T_true)
        magnitude = translation_magnitude_loss(t_hat, t)
    total = config.lambda_t * direction + config.lambda_rot * rotation + config.lambda_tm * magnitude
    return total, direction, rotation, magnitude


def render_loss(depth_hat: torch.Tensor, depth_true: torch.Tensor) -> torch.Tensor:
    """`1 - MS-SSIM(norm(d_hat), norm(d))` per pair, (B,), for depth maps `(B, H, W)` mm (0 = no
    surface) rendered at the predicted and the true pose: `render.msssim_render_loss` with the
    `shared_max` normalisation (5 levels, window <= 11); in at least float32 with autocast off."""
    if depth_hat.ndim == 4 and depth_hat.shape[1] == 1:
        depth_hat, depth_true = depth_hat[:, 0], depth_true[:, 0]
    if depth_hat.shape != depth_true.shape or depth_hat.ndim != 3:
        raise ValueError(f"depth maps must both be (B, H, W), got {tuple(depth_hat.shape)} and "
                         f"{tuple(depth_true.shape)}")
    return msssim_render_loss(depth_hat, depth_hat > 0, depth_true, depth_true > 0, normalization="shared_max")


def sequence_weights(n: int, gamma: float = 0.6, dtype=torch.float32, device=None) -> torch.Tensor:
    """`(n,)` weights `gamma^(n - i)` for steps i = 1..n: the last step weighs 1."""
    if n < 1:
        raise ValueError(f"a sequence needs at least one step, got {n}")
    exponents = torch.arange(n - 1, -1, -1, dtype=dtype, device=device)
    return torch.as_tensor(gamma, dtype=dtype, device=device) ** exponents


def sequence_loss(step_losses: torch.Tensor, gamma: float = 0.6) -> torch.Tensor:
    """`sum_i gamma^(N - i) L_i` over the first dim of `step_losses (N, ...)` -> `(...)`."""
    w = sequence_weights(step_losses.shape[0], gamma, step_losses.dtype, step_losses.device)
    return (w.reshape(-1, *([1] * (step_losses.ndim - 1))) * step_losses).sum(0)


def pose_sequence_loss(
    poses: torch.Tensor,
    T_true: torch.Tensor,
    T_init: torch.Tensor,
    depth_pred: torch.Tensor | None = None,
    depth_true: torch.Tensor | None = None,
    config: PoseLossConfig = PoseLossConfig(),
) -> SequenceLoss:
    """The full training loss of a sequence of pose estimates.

    Args:
        poses: (N, B, 4, 4) `T_world_cam` after each of the N steps (`PoseIterations.poses`), mm.
        T_true: (B, 4, 4) ground-truth pose of each frame.
        T_init: (B, 4, 4) the pose the sequence started from (the reference of `t` and `t_hat`).
        depth_pred: (N, B, H, W) depth rendered at each predicted pose, differentiable w.r.t. it (e.g.
            `DepthRenderer`), mm; None drops the render term.
        depth_true: (B, H, W) depth at the true pose, mm; needed with `depth_pred`.
        config: weights.
    """
    if poses.ndim != 4 or poses.shape[-2:] != (4, 4):
        raise ValueError(f"poses must be (N, B, 4, 4), got {tuple(poses.shape)}")
    if (depth_pred is None) != (depth_true is None):
        raise ValueError("give both depth_pred and depth_true, or neither")
    if depth_pred is not None and depth_pred.shape[:2] != poses.shape[:2]:
        raise ValueError(f"depth_pred must be (N, B, H, W) with N, B = {tuple(poses.shape[:2])}, "
                         f"got {tuple(depth_pred.shape)}")
    steps = []
    for i in range(poses.shape[0]):
        total, direction, rotation, magnitude = pose_loss(poses[i], T_true, T_init, config)
        render = None
        if depth_pred is not None:
            render = render_loss(depth_pred[i], depth_true)
            total = total + config.lambda_r * render
        steps.append(PoseLossTerms(direction, rotation, magnitude, render, total))
    weights = sequence_weights(len(steps), config.gamma, poses.dtype, poses.device)
    per_item = sequence_loss(torch.stack([s.total for s in steps]), config.gamma)
    return SequenceLoss(loss=per_item.mean(), per_item=per_item, steps=steps, weights=weights)
