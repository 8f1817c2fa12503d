"""The DiffRend refiner's loss terms, as pure functions of depth maps and SDF values (paper Sec. 2.4).

    L = lambda_r * L_render(d(T), d_e) + lambda_s * L_sdf(s(T))

`d(T)` is the depth rendered at the pose, `d_e` the target depth from the frame (a monocular estimate,
known only up to scale, or the true depth for the oracle), `s(T)` the SDF at the camera centre.

**Normalisation (why the two depths are comparable).** A relative depth estimate has an unknown scale,
so every render term compares *log-depths with their mean removed*: `x = log d - mean_C(log d)`, the
mean taken over `C`, the pixels valid in both maps. A global scale `d_e -> k d_e` only shifts `log d_e`
by `log k`, which the mean removal cancels exactly; the rendered depth is normalised the same way, so
its gradient w.r.t. the pose includes the change of the mean. For MS-SSIM the normalised log-depth is
squashed to [0, 1] by a sigmoid, `norm(d) = sigmoid(x / sigma)` (sigma = 1: a factor e^2 ~ 7.4 around
the mean depth spans 0.12..0.88, so the near wall and the far lumen both keep gradient), and pixels
where a map has no surface (the ray left the mesh) get 1, "far". This is `norm` in the paper's
`1 - MS-SSIM(norm(d), norm(d_e))`; it is scale invariant and monotone in depth.

**SDF term (the paper's Eq. for L_sdf, with its symbols made precise).** `s` is the SDF at the camera
centre (mm, negative inside the lumen), `tau` the safety margin (mm), `gamma` the sharpness (1/mm) and
`s_neg = max(-s, eps)` the camera's distance to the wall when inside (clamped at `eps` mm so that the
barrier is finite and flat at and beyond the wall):

    L_sdf = w_in * softplus(gamma (s + tau))^2        grows smoothly as the camera nears the wall
          + w_near * max(0, -log(s_neg / tau))        log barrier, active within tau of the wall
          + w_out * relu(s)^2                         quadratic penalty outside the lumen

Deep inside (`s << -tau`) all three vanish; at `s = -tau` the first is `log(2)^2`; outside the first and
third grow quadratically and pull the camera back in (the clamped barrier adds a constant there).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from pytorch_msssim import ms_ssim

_MS_SSIM_WEIGHTS = (0.0448, 0.2856, 0.3001, 0.2363, 0.1333)


@dataclass(frozen=True)
class SDFLossConfig:
    """Weights and shape of `L_sdf` (paper: w_in = w_near = w_out = 1; tau and gamma unpublished)."""

    tau: float = 1.0
    """safety margin near the wall, mm: the barrier is active for `-tau < s < 0`."""
    gamma: float = 2.0
    """sharpness of the soft wall penalty, 1/mm."""
    eps: float = 0.01
    """floor of `s_neg` in mm; the barrier's largest value is `-log(eps / tau)`."""
    w_in: float = 1.0
    w_near: float = 1.0
    w_out: float = 1.0


def sdf_loss(s: torch.Tensor, cfg: SDFLossConfig = SDFLossConfig()) -> torch.Tensor:
    """`L_sdf` (see the module docstring) elementwise for SDF values `s (...)` mm; same shape, >= 0."""
    soft = torch.nn.functional.softplus(cfg.gamma * (s + cfg.tau)) ** 2
    s_neg = (-s).clamp_min(cfg.eps)
    barrier = (-torch.log(s_neg / cfg.tau)).clamp_min(0.0)
    out = torch.relu(s) ** 2
    return cfg.w_in * soft + cfg.w_near * barrier + cfg.w_out * out


def log_depth(depth: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
    """`log(depth)` where valid, 0 elsewhere (finite values and gradients everywhere)."""
    return torch.log(torch.where(valid, depth, torch.ones_like(depth)))


def masked_mean(x: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Mean of `x (B, H, W)` over `mask (B, H, W)` per batch item, `(B,)`; 0 where the mask is empty."""
    m = mask.to(x.dtype)
    n = m.sum((-2, -1))
    return (x * m).sum((-2, -1)) / n.clamp_min(1.0)


def normalized_log_depths(
    depth: torch.Tensor, valid: torch.Tensor, target: torch.Tensor, target_valid: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Mean-removed log-depths of a rendered map and a target, over their common valid pixels.

    Args:
        depth, valid: (B, H, W) rendered depth (mm) and where it hit the mesh.
        target, target_valid: (B, H, W) or (1, H, W) target depth (any scale) and where it is defined.
    Returns:
        x, x_target: (B, H, W) `log d - mean_C(log d)` for each map (values outside its own valid set
            are meaningless; callers mask them);
        common: (B, H, W) bool, the set C.
    """
    common = valid & target_valid
    ld, lt = log_depth(depth, valid), log_depth(target, target_valid)
    x = ld - masked_mean(ld, common)[:, None, None]
    xt = lt - masked_mean(lt.expand_as(ld), common)[:, None, None]
    return x, xt, common


def depth_to_unit(x: torch.Tensor, valid: torch.Tensor, sigma: float = 1.0) -> torch.Tensor:
    """`sigmoid(x / sigma)` of a mean-removed log-depth where valid, 1 ("far") elsewhere: (B, 1, H, W)."""
    u = torch.where(valid, torch.sigmoid(x / sigma), torch.ones_like(x))
    return u[:, None]


def ms_ssim_settings(side: int, win_size: int = 7) -> tuple[int, list[float]]:
    """Window and level weights that MS-SSIM can use on images whose smaller side is `side` px.

    `pytorch_msssim` needs `side > (win - 1) * 2^(levels - 1)`; this keeps the window (shrinking it only
    below two levels) and drops the coarsest levels that do not fit, renormalising the default weights.
    """
    win = win_size
    while True:
        levels = 5
        while levels > 1 and side <= (win - 1) * 2 ** (levels - 1):
            levels -= 1
        if side > (win - 1) * 2 ** (levels - 1) or win <= 3:
            break
        win -= 2
    if side <= (win - 1):
        raise ValueError(f"image side {side} px is too small for MS-SSIM")
    w = _MS_SSIM_WEIGHTS[:levels]
    total = sum(w)
    return win, [v / total for v in w]


def msssim_render_loss(
    depth: torch.Tensor,
    valid: torch.Tensor,
    target: torch.Tensor,
    target_valid: torch.Tensor,
    sigma: float = 1.0,
) -> torch.Tensor:
    """The paper's `1 - MS-SSIM(norm(d), norm(d_e))` per batch item, `(B,)`, in [0, 1] (see module doc).

    Shapes as in `normalized_log_depths`. The MS-SSIM window and levels follow the image size
    (`ms_ssim_settings`).
    """
    x, xt, common = normalized_log_depths(depth, valid, target, target_valid)
    u = depth_to_unit(x, valid, sigma)
    ut = depth_to_unit(xt, target_valid.expand_as(valid), sigma)
    win, weights = ms_ssim_settings(min(depth.shape[-2:]))
    value = ms_ssim(u, ut, data_range=1.0, size_average=False, win_size=win, weights=weights)
    return 1.0 - value


def huber(r: torch.Tensor, delta: float) -> torch.Tensor:
    """Huber penalty `r^2 / 2` for `|r| <= delta`, `delta (|r| - delta / 2)` beyond."""
    a = r.abs()
    return torch.where(a <= delta, 0.5 * r * r, delta * (a - 0.5 * delta))


def logdepth_residual(
    depth: torch.Tensor, valid: torch.Tensor, target: torch.Tensor, target_valid: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Scale-invariant log-depth residual `r = x - x_target` on C (0 elsewhere), with C and the union.

    Returns `(r, common, union)`, each (B, H, W); `union` is where either map has a surface.
    """
    x, xt, common = normalized_log_depths(depth, valid, target, target_valid)
    r = torch.where(common, x - xt, torch.zeros_like(x))
    return r, common, valid | target_valid


def logdepth_render_loss(
    depth: torch.Tensor,
    valid: torch.Tensor,
    target: torch.Tensor,
    target_valid: torch.Tensor,
    delta: float = 0.2,
    miss: float = 1.0,
) -> torch.Tensor:
    """Robust scale-invariant log-depth loss per batch item, `(B,)`.

    Mean over the union of both maps' valid pixels of `huber(r, delta)` on pixels valid in both, and
    of the constant `huber(miss, delta)` on pixels where only one map has a surface, so that a pose
    cannot lower its loss by looking away from the surface. An empty union gives `huber(miss)`.
    """
    r, common, union = logdepth_residual(depth, valid, target, target_valid)
    miss_cost = float(huber(torch.tensor(miss), delta))
    per_pixel = torch.where(common, huber(r, delta), torch.full_like(r, miss_cost))
    n_union = union.to(r.dtype).sum((-2, -1))
    total = torch.where(union, per_pixel, torch.zeros_like(r)).sum((-2, -1))
    return torch.where(n_union > 0, total / n_union.clamp_min(1.0), torch.full_like(n_union, miss_cost))
