"""Depth similarity: the render term of the refiner (paper Sec. 2.4) and of pose training (Sec. 2.3),
as pure functions of depth maps.

    refiner:        L = lambda_r * L_render(d(T), d_e) + lambda_s * L_sdf(s(T))       (`losses.sdf`)
    pose training:  L_step = L_pose + lambda_r * L_render(d(T_hat), d(T))              (`losses.pose`)

`d(T)` is the depth rendered at a pose; the refiner's target `d_e` comes from the frame (a monocular
estimate, known only up to scale, or the true depth for the oracle); pose training's target is the
depth rendered at the true pose.

**One MS-SSIM.** Both terms are `1 - MS-SSIM(norm(d), norm(d_target))` through one implementation
(`ms_ssim_value`: pytorch-msssim's computation with any number of levels). What differs is named:

- `normalization` (how a depth map becomes an image in [0, 1]):
  - `"log_sigmoid"` (the refiner). A relative estimate has an unknown scale, so it compares
    *log-depths with their mean removed*: `x = log d - mean_C(log d)`, the mean over `C`, the pixels
    valid in both maps. A global scale `d_e -> k d_e` only shifts `log d_e` by `log k`, which the mean
    removal cancels exactly; the rendered depth is normalised the same way, so its gradient w.r.t. the
    pose includes the change of the mean. The normalised log-depth is squashed by a sigmoid,
    `norm(d) = sigmoid(x / sigma)` (sigma = 1: a factor e^2 ~ 7.4 around the mean depth spans
    0.12..0.88, so the near wall and the far lumen both keep gradient); pixels where a map has no
    surface get 1, "far". Scale invariant and monotone in depth.
  - `"shared_max"` (pose training). Both maps are metric renders of one mesh: both are divided by one
    shared scale, the largest valid depth of either (detached), and keep their relative scale; no
    surface becomes 1.

  Measured (`benchmarks/bench_render_norm.py`: phantom 200, 30 centerline poses, 48 px; BENCHMARKS.md
  "Architecture (issue 13)"): against the true-pose depth scaled by 0.5 or 2, `log_sigmoid` gives
  exactly 0 and `shared_max` 0.156, more than any pose error below costs, so the refiner, whose
  target has an unknown scale, must use `log_sigmoid`. At the true scale both see pose errors about
  equally (1 - MS-SSIM for 1 mm forward 0.013 / 0.012, 1 mm sideways 0.039 / 0.034, 0.1 rad
  0.073 / 0.079, `log_sigmoid` / `shared_max`), so pose training gains nothing measurable from either;
  it keeps `shared_max` because the shipped pose weights were trained with it (a switch means
  retraining them).
- the window / level rule (`ms_ssim_settings`): the refiner keeps a 7 px window and drops the
  coarsest levels that do not fit its 24-64 px images; pose training keeps all 5 published levels and
  narrows the window instead (largest odd <= 11 that fits, pytorch-msssim's rule), and clamps the
  per-level terms at 0 like pytorch-msssim rather than at eps: the rules the shipped pose weights
  were trained with.

The refiner's second render term is the robust scale-invariant log-depth loss (`logdepth_render_loss`,
Huber on the mean-removed log-depth residual), which its Levenberg-Marquardt steps work on.
"""

from __future__ import annotations

from typing import Literal

import torch

__all__ = [
    "Normalization",
    "log_depth",
    "masked_mean",
    "normalized_log_depths",
    "depth_to_unit",
    "normalize_depth_pair",
    "ms_ssim_window",
    "ms_ssim_settings",
    "ms_ssim_value",
    "msssim_render_loss",
    "huber",
    "contrast_fit",
    "logdepth_residual_loss",
    "logdepth_residual",
    "logdepth_render_loss",
]

Normalization = Literal["log_sigmoid", "shared_max"]

_MS_SSIM_WEIGHTS = (0.0448, 0.2856, 0.3001, 0.2363, 0.1333)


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


def normalize_depth_pair(depth_a: torch.Tensor, depth_b: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """The `shared_max` normalisation: two depth maps `(B, H, W)` mm (0 = no surface) -> `(B, 1, H, W)`
    each in [0, 1], divided by the pair's shared scale (the largest valid depth of either, detached);
    no surface becomes 1."""
    va, vb = depth_a > 0, depth_b > 0
    zero = torch.zeros((), dtype=depth_a.dtype, device=depth_a.device)
    scale = torch.maximum(torch.where(va, depth_a, zero).flatten(1).amax(1),
                          torch.where(vb, depth_b, zero).flatten(1).amax(1)).detach()
    scale = torch.where(scale > 0, scale, torch.ones_like(scale))[:, None, None]
    a = torch.where(va, depth_a / scale, torch.ones_like(depth_a))
    b = torch.where(vb, depth_b / scale, torch.ones_like(depth_b))
    return a[:, None], b[:, None]


def ms_ssim_window(side: int, largest: int = 11) -> int:
    """The largest odd MS-SSIM window <= `largest` for which 5 levels fit an image of smaller side
    `side` px (`side > 16 (win - 1)`, pytorch-msssim's requirement)."""
    for win in range(largest | 1, 2, -2):
        if side > 16 * (win - 1):
            return win
    raise ValueError(f"depth maps of side {side} px are too small for 5-level MS-SSIM (need > 32 px)")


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
                  data_range: float = 1.0, sigma: float = 1.5, floor: float | None = None) -> torch.Tensor:
    """MS-SSIM (Wang et al. 2003) of `x, y (B, 1, H, W)` per batch item, `(B,)`.

    The same computation as `pytorch_msssim.ms_ssim` (Gaussian window without padding, K = (0.01,
    0.03), 2x2 average pooling between levels, the contrast-structure term at every level but the
    last, which uses the full SSIM), but with any number of levels, so that it runs at 32-64 px.
    `floor` is where the per-level terms are clamped: None = the dtype's eps (the refiner: their
    fractional powers keep a finite gradient when a view shares no structure with the target), 0 =
    pytorch-msssim's `relu` (pose training, as its shipped weights were trained: an unrelated view
    scores exactly 1 - 0).
    """
    if weights is None:
        win_size, weights = ms_ssim_settings(min(x.shape[-2:]), win_size)
    c1, c2 = (0.01 * data_range) ** 2, (0.03 * data_range) ** 2
    coords = torch.arange(win_size, dtype=x.dtype, device=x.device) - win_size // 2
    g = torch.exp(-(coords**2) / (2 * sigma**2))
    g = (g / g.sum()).repeat(5, 1, 1, 1)  # (5, 1, 1, win): five maps filtered in one grouped conv
    floor = torch.finfo(x.dtype).eps if floor is None else floor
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
    normalization: Normalization = "log_sigmoid",
) -> torch.Tensor:
    """`1 - MS-SSIM(norm(d), norm(d_target))` per batch item, `(B,)`, in [0, 1] (see the module doc).

    Args:
        depth, valid: (B, H, W) rendered depth (mm) and where it hit the mesh.
        target, target_valid: (B, H, W) or (1, H, W) target depth and where it is defined; any scale
            for `log_sigmoid`, mm (the same scale as `depth`) for `shared_max`.
        sigma: log-depth scale of the `log_sigmoid` squashing (unused by `shared_max`).
        normalization: `log_sigmoid` (the refiner: 7 px window, levels that fit) or `shared_max` (pose
            training: 5 levels, window <= 11 that fits).
    Computed in at least float32 with autocast off.
    """
    with torch.autocast(depth.device.type, enabled=False):
        dtype = torch.promote_types(torch.promote_types(depth.dtype, target.dtype), torch.float32)
        depth, target = depth.to(dtype), target.to(dtype)
        if normalization == "log_sigmoid":
            x, xt, common = normalized_log_depths(depth, valid, target, target_valid)
            u = depth_to_unit(x, valid, sigma)
            ut = depth_to_unit(xt, target_valid.expand_as(valid), sigma)
            return 1.0 - ms_ssim_value(u, ut)
        if normalization == "shared_max":
            zero = torch.zeros((), dtype=dtype, device=depth.device)
            u, ut = normalize_depth_pair(torch.where(valid, depth, zero),
                                         torch.where(target_valid, target, zero).expand_as(depth))
            return 1.0 - ms_ssim_value(u, ut, ms_ssim_window(min(u.shape[-2:])), list(_MS_SSIM_WEIGHTS), floor=0.0)
    raise ValueError(f"normalization must be 'log_sigmoid' or 'shared_max', got {normalization!r}")


def huber(r: torch.Tensor, delta: float) -> torch.Tensor:
    """Huber penalty `r^2 / 2` for `|r| <= delta`, `delta (|r| - delta / 2)` beyond."""
    a = r.abs()
    return torch.where(a <= delta, 0.5 * r * r, delta * (a - 0.5 * delta))


def contrast_fit(x: torch.Tensor, x_target: torch.Tensor, common: torch.Tensor, max_dev: float) -> torch.Tensor:
    """The target's log-depth contrast relative to the rendered map's, `(B,)`: the least-squares slope
    `a` of `x_target ~ a x` over C (both mean-removed), clamped to `[1 - max_dev, 1 + max_dev]`
    (1 where C is empty or `x` is flat). A monocular estimate `d_e ~ k d^a` with `a != 1` reads the
    far lumen too far (a > 1) or too near (a < 1); dividing `x_target` by `a` removes that power law
    before the residual, so that it cannot pull the pose along a tube, where the far end is what
    fixes the position. Not differentiated (`detach`): the residual's model treats it as known."""
    m = common.to(x.dtype)
    xx = (x * x * m).sum((-2, -1))
    xy = (x * x_target * m).sum((-2, -1))
    a = torch.where(xx > 1e-9, xy / xx.clamp_min(1e-9), torch.ones_like(xx))
    return a.clamp(1.0 - max_dev, 1.0 + max_dev).detach()


def logdepth_residual(
    depth: torch.Tensor, valid: torch.Tensor, target: torch.Tensor, target_valid: torch.Tensor,
    contrast: float = 0.0,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Scale-invariant log-depth residual `r = x - x_target` on C (0 elsewhere), with C and the union.

    `contrast` > 0 also removes a power law of the target up to that deviation of its exponent
    (`contrast_fit`): `r = x - x_target / a`. 0: scale invariance only.
    Returns `(r, common, union)`, each (B, H, W); `union` is where either map has a surface.
    """
    x, xt, common = normalized_log_depths(depth, valid, target, target_valid)
    if contrast > 0:
        xt = xt / contrast_fit(x, xt, common, contrast)[:, None, None]
    r = torch.where(common, x - xt, torch.zeros_like(x))
    return r, common, valid | target_valid


def logdepth_render_loss(
    depth: torch.Tensor,
    valid: torch.Tensor,
    target: torch.Tensor,
    target_valid: torch.Tensor,
    delta: float = 0.2,
    miss: float = 1.0,
    contrast: float = 0.0,
) -> torch.Tensor:
    """Robust scale-invariant log-depth loss per batch item, `(B,)`.

    Mean over the union of both maps' valid pixels of `huber(r, delta)` on pixels valid in both, and
    of the constant `huber(miss, delta)` on pixels where only one map has a surface, so that a pose
    cannot lower its loss by looking away from the surface. An empty union gives `huber(miss)`.
    """
    return logdepth_residual_loss(*logdepth_residual(depth, valid, target, target_valid, contrast), delta, miss)


def logdepth_residual_loss(r: torch.Tensor, common: torch.Tensor, union: torch.Tensor, delta: float = 0.2,
                           miss: float = 1.0) -> torch.Tensor:
    """`logdepth_render_loss` `(B,)` from its residual: `(r, common, union)` of `logdepth_residual`
    (each (B, H, W)), for a caller that needs the residual too (the refiner's Gauss-Newton model)."""
    miss_cost = float(huber(torch.tensor(miss), delta))
    per_pixel = torch.where(common, huber(r, delta), torch.full_like(r, miss_cost))
    n_union = union.to(r.dtype).sum((-2, -1))
    total = torch.where(union, per_pixel, torch.zeros_like(r)).sum((-2, -1))
    return torch.where(n_union > 0, total / n_union.clamp_min(1.0), torch.full_like(n_union, miss_cost))
