"""The SDF barrier of the DiffRend refiner (paper Sec. 2.4), a pure function of SDF values.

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

__all__ = ["SDFLossConfig", "sdf_loss", "sdf_loss_derivatives"]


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
