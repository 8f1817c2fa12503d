"""The "MLP" ablation of PoseOpt (paper Table 3): the same loop and inputs, a plain MLP instead of the
Cross-Patch Fuser and the attention head.

One step reads the frame's features `F_I` and the depth features `F_d` warped into the current view
(both `(B, D, h, w)`, as PoseOpt gets them), squeezes each to a few channels with a shared 1x1
convolution (cells the warp did not cover are zeroed), flattens the two maps — so the layout of the
airway openings, which is what gives the pose, survives — and regresses the update with an MLP:

    z        = [Conv1x1(F_I), Conv1x1(F_d) * valid]       (B, 2c, h, w)
    [v^, w^] = MLP(flatten(z))
    Delta xi = [s_t v^, s_r w^]                            s_t (mm), s_r (rad): learnable scales

`T_{i+1} = T_i exp(Delta xi_i)` through `pose_net.iterate`, as PoseOpt, by default for one step (the
paper's single-shot regression). The
flattened input fixes the feature grid: `grid` cells a side, i.e. the input size / the patch size.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field, replace
from typing import Literal

import torch
from torch import nn

from bronchopt.config import check_literals
from bronchopt.errors import InputError
from bronchopt.models.pose_net import IterativeHead, PoseNetOutput
from bronchopt.models.warp import WarpConfig

__all__ = ["PoseMLPConfig", "POSE_MLP_PRESETS", "PoseMLP"]


@dataclass(frozen=True)
class PoseMLPConfig:
    """Architecture and loop of `PoseMLP`."""

    feature_dim: int = 384
    """channels D of the encoder's feature maps."""
    grid: int = 14
    """feature cells per side (input side / patch size: 224 / 16 = 14)."""
    squeeze: int = 16
    """channels per map after the 1x1 convolution."""
    hidden: int = 256
    """width of the MLP's hidden layers."""
    layers: int = 2
    """hidden layers of the MLP."""
    steps: int = 1
    """steps of `iterate`; 1 = the paper's single-shot regression (the pipeline's outer loop may still
    call it again from the refined pose)."""
    translation_scale: float = 5.0
    """initial s_t, mm."""
    rotation_scale: float = 0.25
    """initial s_r, rad."""
    head_init_std: float = 1e-3
    """std of the last layer's initial weights (small first updates)."""
    depth_source: Literal["warp", "render"] = "warp"
    """as `PoseNetConfig.depth_source`."""
    warp: WarpConfig = field(default_factory=WarpConfig)

    def __post_init__(self) -> None:
        if min(self.feature_dim, self.grid, self.squeeze, self.hidden, self.layers, self.steps) < 1:
            raise ValueError("PoseMLPConfig needs positive feature_dim, grid, squeeze, hidden, layers and steps")
        if min(self.translation_scale, self.rotation_scale, self.head_init_std) <= 0:
            raise ValueError("translation_scale, rotation_scale and head_init_std must be > 0")
        check_literals(self)

    @classmethod
    def preset(cls, name: str, **overrides) -> "PoseMLPConfig":
        if name not in POSE_MLP_PRESETS:
            raise InputError(f"unknown pose MLP preset {name!r}; choose one of {', '.join(POSE_MLP_PRESETS)}.")
        return replace(POSE_MLP_PRESETS[name], **overrides)

    def to_dict(self) -> dict:
        return asdict(self)



POSE_MLP_PRESETS: dict[str, PoseMLPConfig] = {
    "paper": PoseMLPConfig(),
    # on the "cpu" encoder (192 channels, patch 8) at 128 px: a 16 x 16 grid (1.1 M parameters)
    "cpu": PoseMLPConfig(feature_dim=192, grid=16, squeeze=8),
}


class PoseMLP(IterativeHead, nn.Module):
    """The MLP step network (see the module docstring); same interface as `PoseNet`."""

    def __init__(self, config: PoseMLPConfig = PoseMLPConfig()) -> None:
        super().__init__()
        self.config = config
        self.squeeze = nn.Conv2d(config.feature_dim, config.squeeze, 1)
        widths = [2 * config.squeeze * config.grid ** 2] + [config.hidden] * config.layers
        mlp: list[nn.Module] = []
        for a, b in zip(widths[:-1], widths[1:]):
            mlp += [nn.Linear(a, b), nn.GELU()]
        self.mlp = nn.Sequential(*mlp)
        self.delta_head = nn.Linear(config.hidden, 6)
        nn.init.normal_(self.delta_head.weight, std=config.head_init_std)
        nn.init.zeros_(self.delta_head.bias)
        self.log_scale = nn.Parameter(torch.tensor([math.log(config.translation_scale),
                                                    math.log(config.rotation_scale)]))

    @property
    def scales(self) -> torch.Tensor:
        """(2,) the current (s_t mm, s_r rad)."""
        return self.log_scale.exp()

    def forward(self, F_I: torch.Tensor, F_d: torch.Tensor, valid: torch.Tensor | None = None) -> PoseNetOutput:
        """F_I, F_d: (B, D, grid, grid); valid: (B, 1, grid, grid) bool or None -> `PoseNetOutput`
        (confidence is 1: the MLP has none)."""
        g = self.config.grid
        if F_I.shape != F_d.shape or F_I.shape[1:] != (self.config.feature_dim, g, g):
            raise ValueError(f"F_I and F_d must both be (B, {self.config.feature_dim}, {g}, {g}), got "
                             f"{tuple(F_I.shape)} and {tuple(F_d.shape)}")
        z_d = self.squeeze(F_d)
        if valid is not None:
            z_d = z_d * valid.to(z_d.dtype)
        z = torch.cat([self.squeeze(F_I), z_d], dim=1).flatten(1)
        raw = self.delta_head(self.mlp(z))
        gain = self.scales.repeat_interleave(3).to(raw.dtype)
        conf = torch.ones(raw.shape[0], 2, dtype=raw.dtype, device=raw.device)
        return PoseNetOutput(delta=gain * raw, confidence=conf)
