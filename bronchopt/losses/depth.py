"""The depth network's training loss (`bronchopt train depth`), as pure functions of a predicted
log-depth and a true depth map.

On `g = z - log d` over the pixels with a surface (`z`: predicted log-depth, `d`: true depth):

    L = SI + w_grad * GM
    SI = mean(g^2) - mean(g)^2                          per image (Eigen et al. 2014, lambda = 1)
    GM = 1/S sum_s mean(|dg/dx| + |dg/dy|)  at scales s = 1, 2, 4, ... (MiDaS's gradient matching)

Both terms are unchanged when the prediction or the target is multiplied by a positive factor (a
shift of `z` or of `log d`), so the network learns depth up to scale, which is all the refiner needs.
"""

from __future__ import annotations

import torch

__all__ = ["si_log_loss", "gradient_matching_loss"]


def _log_residual(log_pred: torch.Tensor, depth: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """g = log_pred - log depth (0 where invalid) and the valid mask, (B, H, W), float32 or wider."""
    if log_pred.shape != depth.shape or log_pred.ndim != 3:
        raise ValueError(f"log_pred and depth must both be (B, H, W), got {tuple(log_pred.shape)} "
                         f"and {tuple(depth.shape)}")
    dtype = torch.promote_types(torch.promote_types(log_pred.dtype, depth.dtype), torch.float32)
    valid = (depth > 0) & torch.isfinite(depth)
    g = torch.where(valid, log_pred.to(dtype) - torch.log(torch.where(valid, depth, 1.0).to(dtype)), 0.0)
    return g, valid.to(dtype)


def si_log_loss(log_pred: torch.Tensor, depth: torch.Tensor) -> torch.Tensor:
    """Scale-invariant log loss (Eigen 2014, lambda = 1), mean over the batch.

    Args:
        log_pred: (B, H, W) predicted log-depth (any additive constant).
        depth: (B, H, W) true depth mm (or any positive scale), 0 where there is no surface.
    Returns:
        Scalar: per image `mean(g^2) - mean(g)^2` over its valid pixels, `g = log_pred - log depth`,
        averaged over the images that have a valid pixel (0 if none has).
    """
    g, v = _log_residual(log_pred, depth)
    n = v.sum(dim=(1, 2))
    has = n > 0
    n = n.clamp_min(1.0)
    mean = (g * v).sum(dim=(1, 2)) / n
    var = (((g - mean[:, None, None]) ** 2) * v).sum(dim=(1, 2)) / n
    return (var * has).sum() / has.sum().clamp_min(1)


def gradient_matching_loss(log_pred: torch.Tensor, depth: torch.Tensor, scales: int = 4) -> torch.Tensor:
    """Multi-scale gradient matching on the log residual (Ranftl et al., MiDaS), mean over the batch.

    At scale `s` (every 2^s-th pixel) the mean of `|g(x+1) - g(x)|` over horizontally adjacent pairs of
    valid pixels plus the same vertically; averaged over the scales. Invariant to a positive scale of
    either map, since a constant in `g` cancels in its differences.

    Args:
        log_pred, depth: as in `si_log_loss`.
        scales: number of scales (>= 1).
    """
    g, v = _log_residual(log_pred, depth)
    total = g.new_zeros(())
    for s in range(scales):
        step = 2 ** s
        gs, vs = g[:, ::step, ::step], v[:, ::step, ::step]
        dx = (gs[:, :, 1:] - gs[:, :, :-1]).abs() * vs[:, :, 1:] * vs[:, :, :-1]
        dy = (gs[:, 1:, :] - gs[:, :-1, :]).abs() * vs[:, 1:, :] * vs[:, :-1, :]
        n = (vs[:, :, 1:] * vs[:, :, :-1]).sum() + (vs[:, 1:, :] * vs[:, :-1, :]).sum()
        total = total + (dx.sum() + dy.sum()) / n.clamp_min(1.0)
    return total / scales
