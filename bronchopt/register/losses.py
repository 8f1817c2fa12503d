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

_MS_SSIM_WEIGHTS = (0.0448, 0.2856, 0.3001, 0.2363, 0.1333)


@dataclass(frozen=True)
class SDFLossConfig:
    """Weights and shape of `L_sdf` (paper: w_in = w_near = w_out = 1; tau and gamma unpublished)."""

    tau: float = 0.5
    """safety margin near the wall, mm: the barrier is active for `-tau < s < 0`."""
    gamma: float = 4.0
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


def sdf_loss_derivatives(s: torch.Tensor, cfg: SDFLossConfig = SDFLossConfig()
                         ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """`(L_sdf, dL/ds, d2L/ds2)` elementwise, in closed form (for the Gauss-Newton model of the refiner).

    With `u = gamma (s + tau)`, `p = softplus(u)`, `q = sigmoid(u)`:
    `d/ds p^2 = 2 gamma p q`, `d2/ds2 p^2 = 2 gamma^2 (q^2 + p q (1 - q))`; the barrier
    `-log(-s / tau)` on `-tau < s < -eps` has `1 / -s` and `1 / s^2`; `relu(s)^2` has `2 relu(s)` and
    `2 [s > 0]`. At the kinks (`s = -tau`, `-eps`, `0`) the one-sided value from inside is used.
    """
    u = cfg.gamma * (s + cfg.tau)
    p = torch.nn.functional.softplus(u)
    q = torch.sigmoid(u)
    active = (s > -cfg.tau) & (s < -cfg.eps)
    inv = torch.where(active, 1.0 / torch.where(active, -s, torch.ones_like(s)), torch.zeros_like(s))
    d1 = cfg.w_in * 2 * cfg.gamma * p * q + cfg.w_near * inv + cfg.w_out * 2 * torch.relu(s)
    d2 = (cfg.w_in * 2 * cfg.gamma**2 * (q * q + p * q * (1 - q)) + cfg.w_near * inv * inv
          + cfg.w_out * 2 * (s > 0).to(s.dtype))
    return sdf_loss(s, cfg), d1, d2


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
    """Window and level weights of MS-SSIM for images whose smaller side is `side` px.

    Each level halves the image and the Gaussian window is applied without padding, so the coarsest
    level needs `side / 2^(levels - 1) > win - 1` (pytorch-msssim's rule for its 5 levels). This keeps
    up to Wang et al.'s 5 levels with their weights, drops the coarsest ones that do not fit (weights
    renormalised to sum 1; all 5 keep the published weights), and narrows the window only when fewer than 2 levels would remain.
    """
    for win in range(win_size, 2, -2):
        levels = max((L for L in range(1, 6) if side > (win - 1) * 2 ** (L - 1)), default=0)
        if levels >= 2 or (win <= 3 and levels >= 1):
            w = _MS_SSIM_WEIGHTS[:levels]
            return win, list(w) if levels == 5 else [v / sum(w) for v in w]
    raise ValueError(f"image side {side} px is too small for MS-SSIM")


def ms_ssim_value(x: torch.Tensor, y: torch.Tensor, win_size: int = 7, weights: list[float] | None = None,
                  data_range: float = 1.0, sigma: float = 1.5) -> torch.Tensor:
    """MS-SSIM (Wang et al. 2003) of `x, y (B, 1, H, W)` per batch item, `(B,)`.

    The same computation as `pytorch_msssim.ms_ssim` (Gaussian window without padding, K = (0.01,
    0.03), 2x2 average pooling between levels, the contrast-structure term at every level but the
    last, which uses the full SSIM), but with any number of levels, so that it runs at 32-64 px, and
    with the per-level terms floored at a tiny positive value instead of at 0, so that their fractional
    powers keep a finite gradient when a view shares no structure with the target.
    """
    if weights is None:
        win_size, weights = ms_ssim_settings(min(x.shape[-2:]), win_size)
    c1, c2 = (0.01 * data_range) ** 2, (0.03 * data_range) ** 2
    coords = torch.arange(win_size, dtype=x.dtype, device=x.device) - win_size // 2
    g = torch.exp(-(coords**2) / (2 * sigma**2))
    g = (g / g.sum()).repeat(5, 1, 1, 1)  # (5, 1, 1, win): five maps filtered in one grouped conv
    floor = torch.finfo(x.dtype).eps
    terms = []
    for level in range(len(weights)):
        maps = torch.cat([x, y, x * x, y * y, x * y], dim=1)
        f = torch.nn.functional.conv2d(maps, g, groups=5)
        f = torch.nn.functional.conv2d(f, g.transpose(-1, -2), groups=5)
        mu_x, mu_y, xx, yy, xy = f.unbind(1)
        var_x, var_y, cov = xx - mu_x**2, yy - mu_y**2, xy - mu_x * mu_y
        cs = (2 * cov + c2) / (var_x + var_y + c2)
        if level < len(weights) - 1:
            terms.append(cs.flatten(1).mean(-1))
            pad = [s % 2 for s in x.shape[-2:]]
            x = torch.nn.functional.avg_pool2d(x, 2, padding=pad)
            y = torch.nn.functional.avg_pool2d(y, 2, padding=pad)
        else:
            lum = (2 * mu_x * mu_y + c1) / (mu_x**2 + mu_y**2 + c1)
            terms.append((lum * cs).flatten(1).mean(-1))
    t = torch.stack(terms).clamp_min(floor)
    w = torch.tensor(weights, dtype=x.dtype, device=x.device)[:, None]
    return torch.prod(t**w, dim=0)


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
    return 1.0 - ms_ssim_value(u, ut)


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
