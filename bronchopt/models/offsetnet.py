"""OffsetNet, the paper's baseline (DESIGN §5 "Baselines"): regress the pose offset in one shot.

Two CNN branches of the same shape but separate weights (the two inputs are different modalities) read
the bronchoscope frame and the view rendered at the initial pose, either its depth (`view="depth"`,
through `depth_to_input`) or a rendered RGB image (`view="rgb"`). Their feature maps, spatially aligned
because both cameras look roughly the same way, are concatenated along channels, fused by a 1x1
convolution, pooled and mapped by an MLP to the 6-DoF offset `delta = [v, omega]` (mm, rad), applied
as a right (camera-frame) update:

    T = T_init exp(delta),   delta = [s_t v^, s_r w^]

`s_t, s_r` are fixed scales (mm, rad) so that the raw outputs are of order 1 for the training
perturbations; the last layer starts small, so an untrained network returns about `T_init`. Each
branch stage is a stride-2 and a stride-1 3x3 convolution with GroupNorm and ReLU; the default widths
give 1.1 M parameters in all.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Literal

import torch
from torch import nn

from bronchopt.config import check_literals, from_dict
from bronchopt.errors import InputError
from bronchopt.models.checkpoint import WEIGHTS_DIR, build_from_checkpoint, save_checkpoint
from bronchopt.images import depth_to_input, rgb_to_input
from bronchopt.models.pose_net import apply_update

__all__ = ["OffsetNetConfig", "OffsetNetOutput", "OffsetNet", "DEFAULT_SIZE"]

# The side (px) OffsetNet works at unless its checkpoint says otherwise (training default, inference fallback).
DEFAULT_SIZE = 128


@dataclass(frozen=True)
class OffsetNetConfig:
    """Architecture of `OffsetNet`."""

    view: Literal["depth", "rgb"] = "depth"
    """what the second branch sees at the initial pose: the rendered depth or a rendered RGB image."""
    widths: tuple[int, ...] = (32, 64, 96, 128)
    """channels of each branch's stages; each stage halves the resolution."""
    fused: int = 256
    """channels after fusing the concatenated branches."""
    hidden: int = 256
    """width of the regression MLP."""
    groups: int = 8
    """GroupNorm groups (must divide every width)."""
    translation_scale: float = 5.0
    """s_t, mm per unit of raw output."""
    rotation_scale: float = 0.25
    """s_r, rad per unit of raw output."""
    head_init_std: float = 1e-3
    """std of the last layer's initial weights."""

    def __post_init__(self) -> None:
        check_literals(self)
        if not self.widths or any(c < 1 or c % self.groups for c in (*self.widths, self.fused)):
            raise ValueError(f"widths and fused must be positive multiples of groups={self.groups}")
        if min(self.hidden, self.translation_scale, self.rotation_scale, self.head_init_std) <= 0:
            raise ValueError("hidden, translation_scale, rotation_scale and head_init_std must be > 0")

    def to_dict(self) -> dict:
        return asdict(self)



@dataclass(frozen=True)
class OffsetNetOutput:
    """Result of `OffsetNet.forward`.

    Attributes:
        delta: (B, 6) the offset `[v, omega]` (mm, rad) for `T_init exp(delta)`.
        pose: (B, 4, 4) `T_init exp(delta)`, or None when no `T_init` was given.
    """

    delta: torch.Tensor
    pose: torch.Tensor | None


def _branch(widths: tuple[int, ...], groups: int) -> nn.Sequential:
    layers: list[nn.Module] = []
    c_in = 3
    for c in widths:
        layers += [nn.Conv2d(c_in, c, 3, stride=2, padding=1, bias=False), nn.GroupNorm(groups, c), nn.ReLU(),
                   nn.Conv2d(c, c, 3, padding=1, bias=False), nn.GroupNorm(groups, c), nn.ReLU()]
        c_in = c
    return nn.Sequential(*layers)


class OffsetNet(nn.Module):
    """Two-branch CNN regressing the 6-DoF offset from the initial pose (see the module docstring)."""

    def __init__(self, config: OffsetNetConfig = OffsetNetConfig()) -> None:
        super().__init__()
        self.config = config
        self.frame_branch = _branch(config.widths, config.groups)
        self.view_branch = _branch(config.widths, config.groups)
        self.fuse = nn.Sequential(nn.Conv2d(2 * config.widths[-1], config.fused, 1, bias=False),
                                  nn.GroupNorm(config.groups, config.fused), nn.ReLU())
        self.head = nn.Sequential(nn.Linear(config.fused, config.hidden), nn.ReLU(), nn.Linear(config.hidden, 6))
        nn.init.normal_(self.head[-1].weight, std=config.head_init_std)
        nn.init.zeros_(self.head[-1].bias)
        scale = [config.translation_scale] * 3 + [config.rotation_scale] * 3
        self.register_buffer("scale", torch.tensor(scale), persistent=False)

    def view_input(self, view: torch.Tensor) -> torch.Tensor:
        """The rendered view as branch input: depth `(B, H, W)` mm via `depth_to_input`, or RGB
        `(B, 3, H, W)` in [0, 1] via `rgb_to_input` (by `config.view`) -> (B, 3, H, W)."""
        return depth_to_input(view) if self.config.view == "depth" else rgb_to_input(view)

    def forward(self, rgb: torch.Tensor, view: torch.Tensor, T_init: torch.Tensor | None = None) -> OffsetNetOutput:
        """Offset from the initial pose.

        Args:
            rgb: (B, 3, H, W) the bronchoscope frame in [0, 1].
            view: what was rendered at `T_init`: depth (B, H, W) mm (0 = no surface) for `view="depth"`,
                RGB (B, 3, H, W) in [0, 1] for `view="rgb"`; the same H x W.
            T_init: (B, 4, 4) `T_world_cam` the view was rendered at; None returns the offset only.
        """
        x_view = self.view_input(view)
        if x_view.shape != rgb.shape:
            raise ValueError(f"the frame {tuple(rgb.shape)} and the rendered view {tuple(x_view.shape)} "
                             "must have the same size")
        f = torch.cat([self.frame_branch(rgb_to_input(rgb)), self.view_branch(x_view)], dim=1)
        g = self.fuse(f).mean((-2, -1))
        delta = self.head(g) * self.scale.to(g.dtype)
        pose = None if T_init is None else apply_update(T_init, delta)
        return OffsetNetOutput(delta=delta, pose=pose)


# --- inference checkpoints ---------------------------------------------------------------------------

__all__ += ["save_offsetnet", "load_offsetnet", "OFFSETNET_FORMAT", "SHIPPED_OFFSETNET"]

OFFSETNET_FORMAT = "bronchopt-offsetnet/1"
SHIPPED_OFFSETNET = WEIGHTS_DIR / "offsetnet.pt"


def save_offsetnet(net: OffsetNet, path: str | Path, meta: dict | None = None, half: bool = True) -> None:
    """Write an inference checkpoint (`models/checkpoint.py`, format `bronchopt-offsetnet/1`):
    architecture, weights (float16 when `half`) and `meta` (`bronchopt train offsetnet` stores `size`,
    the side the network was trained at, there)."""
    save_checkpoint(net, path, OFFSETNET_FORMAT, net.config.to_dict(), meta, half)


def load_offsetnet(path: str | Path | None = None) -> OffsetNet:
    """Load an `OffsetNet` checkpoint (CPU, eval mode, float32 weights).

    Args:
        path: a file written by `save_offsetnet` (e.g. `RUN_DIR/offsetnet.pt` of `bronchopt train
            offsetnet`); None = the shipped `bronchopt/weights/offsetnet.pt`.
    Returns:
        The network; `net.meta` holds the checkpoint's meta dict (e.g. `size`).
    Raises:
        InputError: the file is missing or is not an OffsetNet checkpoint.
    """
    if path is None and not SHIPPED_OFFSETNET.is_file():
        raise InputError(f"{SHIPPED_OFFSETNET}: no OffsetNet weights are shipped yet; train them with "
                         "`bronchopt train offsetnet` and copy RUN_DIR/offsetnet.pt there.")
    net, payload = build_from_checkpoint(SHIPPED_OFFSETNET if path is None else path, OFFSETNET_FORMAT,
                                         "OffsetNet", "bronchopt train offsetnet",
                                         lambda c: OffsetNet(from_dict(OffsetNetConfig, c)))
    net.meta = payload.get("meta", {})
    return net
