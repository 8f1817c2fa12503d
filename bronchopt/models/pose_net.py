"""Pose optimisation network, PoseOpt (DESIGN §5 "Pose network", paper Sec. 2.3 and Fig. 1a).

One step compares the RGB frame's encoder features `F_I` with the features `F_d` of a depth map rendered
from the CT, warped into the view the network currently believes the frame was taken from, and predicts
a camera-frame update `Delta xi = [v, omega]` (mm, rad):

    tokens   = Linear(F) + PE                      both maps, shared projection, 2-D sine positions
    fuser    = [self(I), self(d), cross(I <- d), cross(d <- I)] x fuser_layers     (LoFTR layers)
    desc     = Linear([f_I, f_d])                  per-cell pose descriptors
    desc     = self-attention x head_layers        (paper: 2)
    g        = LayerNorm(mean over cells)
    [v^, w^] = Linear(g),  c = sigmoid(Linear(g))  raw update and per-sample confidences in (0, 1)
    Delta xi = [s_t c_t v^, s_r c_r w^]            s_t (mm), s_r (rad): learnable scales

`iterate` runs the paper's loop `T_{i+1} = T_i exp(Delta xi_i)`, detaching the pose between steps as
RAFT does (each step is supervised on its own; no gradient flows through the chain of poses):

    F_I = E(rgb);  d = render(T_0);  F_d = E(d)
    for i in range(steps):
        F_d^w = warp(F_d, d, T_0^-1 T_i)     # into the view at T_i (identity at i = 0)
        T_{i+1} = T_i exp(PoseNet(F_I, F_d^w))

That is `depth_source="warp"`, the paper's: the depth is rendered once per call, at the pose the call
starts from (in the nested loop the refiner's pose re-renders it, DESIGN §5), and each later step
moves `F_d` to the current estimate by the depth-based warp (`models.warp`). With
`depth_source="render"` the depth is instead rendered again at every step's pose; the relative pose
is then the identity, the warp leaves the features as they are and only supplies the validity mask.
That costs one render and one encoder pass per step and gives the network exact, hole-free views.

Initialisation: the raw head starts at std `head_init_std`, so the first updates are a few hundredths
of a millimetre and milliradian, and a zero raw head returns the input pose exactly (`exp(0) = I`).
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field, replace
from typing import Callable, Literal, Protocol, Union

import torch
import torch.nn.functional as F
from torch import nn

from bronchopt.config import check_literals
from bronchopt.errors import InputError
from bronchopt.geometry.camera import Camera
from bronchopt.geometry.se3 import se3_exp
from bronchopt.images import depth_to_input, rgb_to_input
from bronchopt.models.encoder import BronchoEncoder
from bronchopt.models.warp import WarpConfig, relative_pose, warp_features

__all__ = [
    "PoseNetConfig",
    "POSE_NET_PRESETS",
    "PoseNetOutput",
    "FrameTokens",
    "PoseIterations",
    "PoseNet",
    "LoFTRLayer",
    "sine_position_encoding",
    "apply_update",
    "iterate",
    "iterate_features",
    "StepHead",
    "IterativeHead",
    "RenderDepthFn",
    "FeatureLoop",
]

RenderDepthFn = Callable[[torch.Tensor, Camera], Union[torch.Tensor, object]]
"""`render(T_world_cam (B, 4, 4), camera) -> depth (B, H, W) mm` (0 = no surface), or an object with a
`.depth` of that shape (`render.diff.DepthRenderer` qualifies)."""


@dataclass(frozen=True)
class PoseNetConfig:
    """Architecture and loop of `PoseNet`. The defaults are the paper preset."""

    feature_dim: int = 384
    """channels D of the encoder's feature maps (ViT-S/16: 384; encoder preset "cpu": 192)."""
    dim: int = 256
    """token width inside the network; a multiple of 4 (sine encoding) and of `heads`."""
    heads: int = 8
    """attention heads of every layer."""
    fuser_layers: int = 4
    """(self, cross) layer pairs of the Cross-Patch Fuser (LoFTR coarse: 4)."""
    head_layers: int = 2
    """self-attention layers on the fused descriptors (paper: 2)."""
    steps: int = 3
    """refinement steps `i` of `iterate` (paper: 3)."""
    translation_scale: float = 5.0
    """initial s_t, mm: a confident raw output of 1 moves the camera this far along an axis."""
    rotation_scale: float = 0.25
    """initial s_r, rad."""
    head_init_std: float = 1e-3
    """std of the raw head's initial weights (small first updates)."""
    pe_max_frequency: float = 32.0
    """highest frequency of the sine position encoding, cycles per image width (over [-1, 1]: x 1/2)."""
    depth_source: Literal["warp", "render"] = "warp"
    """"warp": render once per `iterate` call and warp F_d to each step's pose (paper);
    "render": render the depth again at every step's pose."""
    warp: WarpConfig = field(default_factory=WarpConfig)
    """settings of the feature warp."""

    def __post_init__(self) -> None:
        if min(self.feature_dim, self.dim, self.heads, self.fuser_layers, self.steps) < 1 or self.head_layers < 0:
            raise ValueError("PoseNetConfig needs positive feature_dim, dim, heads, fuser_layers, steps "
                             "and head_layers >= 0")
        if self.dim % 4 or self.dim % self.heads:
            raise ValueError(f"dim must be a multiple of 4 and of heads, got dim={self.dim} heads={self.heads}")
        if min(self.translation_scale, self.rotation_scale, self.head_init_std, self.pe_max_frequency) <= 0:
            raise ValueError("translation_scale, rotation_scale, head_init_std and pe_max_frequency must be > 0")
        check_literals(self)

    @classmethod
    def preset(cls, name: str, **overrides) -> "PoseNetConfig":
        """A named preset (`POSE_NET_PRESETS`), with fields optionally overridden."""
        if name not in POSE_NET_PRESETS:
            raise InputError(f"unknown pose network preset {name!r}; choose one of {', '.join(POSE_NET_PRESETS)}.")
        return replace(POSE_NET_PRESETS[name], **overrides)

    def to_dict(self) -> dict:
        return asdict(self)



POSE_NET_PRESETS: dict[str, PoseNetConfig] = {
    # Paper: on DINOv3 ViT-S/16 features (384), LoFTR-coarse width and depth (256, 8 heads, 4 pairs).
    "paper": PoseNetConfig(),
    # CPU: on the "cpu" encoder's features (192), a narrow fuser of 2 pairs.
    "cpu": PoseNetConfig(feature_dim=192, dim=96, heads=4, fuser_layers=2),
}


@dataclass(frozen=True)
class PoseNetOutput:
    """Result of `PoseNet.forward`.

    Attributes:
        delta: (B, 6) `Delta xi = [v, omega]`, mm and rad, a right (camera-frame) update.
        confidence: (B, 2) the confidences (c_t, c_r) in (0, 1) that scaled it.
    """

    delta: torch.Tensor
    confidence: torch.Tensor


@dataclass(frozen=True)
class FrameTokens:
    """What `PoseNet.frame_tokens` computes once per frame for every step of a loop.

    Attributes:
        pe: (h*w, dim) the sine position encoding of the feature grid.
        x_I: (B, h*w, dim) the frame's tokens after the input projection, `pe` and the first fuser
            layer's self-attention.
        shape: the `(B, D, h, w)` shape of the `F_I` they came from.
    """

    pe: torch.Tensor
    x_I: torch.Tensor
    shape: tuple[int, ...]


@dataclass(frozen=True)
class PoseIterations:
    """Result of `PoseNet.iterate`.

    Attributes:
        poses: (N, B, 4, 4) `T_world_cam` after each step; step i carries the gradient of its own
            update only (the input pose of each step is detached).
        deltas: (N, B, 6) the updates `[v, omega]` (mm, rad).
        confidences: (N, B, 2) the confidences (c_t, c_r).
        valid_fraction: (N, B) share of feature cells the warped depth features covered.
    """

    poses: torch.Tensor
    deltas: torch.Tensor
    confidences: torch.Tensor
    valid_fraction: torch.Tensor

    @property
    def pose(self) -> torch.Tensor:
        """(B, 4, 4) the final estimate."""
        return self.poses[-1]


def apply_update(T_world_cam: torch.Tensor, delta: torch.Tensor) -> torch.Tensor:
    """`T exp(Delta xi)` for poses `(B, 4, 4)` and updates `[v, omega] (B, 6)` (mm, rad), in the pose's
    dtype even under autocast (a bf16 pose would be off by a millimetre at CT coordinates)."""
    with torch.autocast(T_world_cam.device.type, enabled=False):
        return T_world_cam @ se3_exp(delta.to(T_world_cam.dtype))


def sine_position_encoding(h: int, w: int, dim: int, max_frequency: float = 32.0,
                           dtype=torch.float32, device=None) -> torch.Tensor:
    """2-D sine position encoding `(h*w, dim)` of an `h x w` grid, row-major (LoFTR's layout).

    Cell centres get coordinates `x, y` in [-1, 1] (so any grid size maps onto the same image extent);
    channels `4k .. 4k+3` are `sin(f_k x), cos(f_k x), sin(f_k y), cos(f_k y)` with `dim / 4`
    frequencies `f_k` geometric from `pi / 2` to `pi * max_frequency / 2`.
    """
    if dim % 4:
        raise ValueError(f"dim must be a multiple of 4, got {dim}")
    n = dim // 4
    y = (torch.arange(h, dtype=dtype, device=device) + 0.5) * (2.0 / h) - 1.0
    x = (torch.arange(w, dtype=dtype, device=device) + 0.5) * (2.0 / w) - 1.0
    yy, xx = torch.meshgrid(y, x, indexing="ij")
    expo = torch.arange(n, dtype=dtype, device=device) / max(n - 1, 1)
    freqs = 0.5 * math.pi * max_frequency ** expo  # (n,)
    ax, ay = xx.reshape(-1, 1) * freqs, yy.reshape(-1, 1) * freqs  # (hw, n)
    return torch.stack([ax.sin(), ax.cos(), ay.sin(), ay.cos()], dim=-1).reshape(h * w, dim)


class LoFTRLayer(nn.Module):
    """LoFTR's encoder layer (zju3dv/LoFTR `LoFTREncoderLayer`) with full softmax attention.

    `x + norm2(mlp([x, norm1(merge(attn(q(x), k(src), v(src))))]))`: self-attention when `src` is `x`,
    cross-attention otherwise.
    """

    def __init__(self, dim: int, heads: int) -> None:
        super().__init__()
        self.heads = heads
        self.q_proj = nn.Linear(dim, dim, bias=False)
        self.k_proj = nn.Linear(dim, dim, bias=False)
        self.v_proj = nn.Linear(dim, dim, bias=False)
        self.merge = nn.Linear(dim, dim, bias=False)
        self.mlp = nn.Sequential(nn.Linear(2 * dim, 2 * dim, bias=False), nn.ReLU(),
                                 nn.Linear(2 * dim, dim, bias=False))
        self.norm1 = nn.LayerNorm(dim)
        self.norm2 = nn.LayerNorm(dim)

    def forward(self, x: torch.Tensor, source: torch.Tensor) -> torch.Tensor:
        """x: (B, N, C) queries, source: (B, M, C) keys/values -> (B, N, C)."""
        B, N, C = x.shape
        split = lambda t: t.reshape(B, -1, self.heads, C // self.heads).transpose(1, 2)  # noqa: E731
        msg = F.scaled_dot_product_attention(split(self.q_proj(x)), split(self.k_proj(source)),
                                             split(self.v_proj(source)))
        msg = self.norm1(self.merge(msg.transpose(1, 2).reshape(B, N, C)))
        return x + self.norm2(self.mlp(torch.cat([x, msg], dim=-1)))


class IterativeHead:
    """The loop methods of a step network (`PoseNet`, `PoseMLP`): `iterate` and `iterate_features`
    run the module-level functions with `self` as the head."""

    def iterate(self, encoder: BronchoEncoder, rgb: torch.Tensor, T_init: torch.Tensor,
                render_depth_fn: RenderDepthFn, camera: Camera, steps: int | None = None) -> PoseIterations:
        """The refinement loop with this network (module-level `iterate`)."""
        return iterate(self, encoder, rgb, T_init, render_depth_fn, camera, steps)

    def iterate_features(self, F_I: torch.Tensor, F_d: torch.Tensor, depth: torch.Tensor, T_init: torch.Tensor,
                         camera: Camera, steps: int | None = None) -> PoseIterations:
        """The loop from precomputed features (module-level `iterate_features`)."""
        return iterate_features(self, F_I, F_d, depth, T_init, camera, steps)


class FeatureLoop(nn.Module):
    """A pose head's loop from precomputed features as one module call: `forward` is
    `head.iterate_features`. DistributedDataParallel forwards only `forward`, so training wraps the
    head in this (`train/pose.py`); its state dict is the head's under the prefix `head.`."""

    def __init__(self, head: nn.Module) -> None:
        super().__init__()
        self.head = head

    def forward(self, F_I: torch.Tensor, F_d: torch.Tensor, depth: torch.Tensor, T_init: torch.Tensor,
                camera: Camera, steps: int | None = None) -> PoseIterations:
        """Shapes as in `iterate_features`."""
        return self.head.iterate_features(F_I, F_d, depth, T_init, camera, steps)


class PoseNet(IterativeHead, nn.Module):
    """PoseOpt: one refinement step from feature maps (`forward`) and the loop over steps (`iterate`)."""

    def __init__(self, config: PoseNetConfig = PoseNetConfig()) -> None:
        super().__init__()
        self.config = config
        d = config.dim
        self.input_proj = nn.Linear(config.feature_dim, d)
        # Cells the warped depth features do not cover get this token instead of zeros.
        self.empty_token = nn.Parameter(torch.zeros(d))
        self.fuser = nn.ModuleList(
            nn.ModuleList([LoFTRLayer(d, config.heads), LoFTRLayer(d, config.heads)])
            for _ in range(config.fuser_layers)
        )
        self.descriptor = nn.Linear(2 * d, d)
        self.head_layers = nn.ModuleList(LoFTRLayer(d, config.heads) for _ in range(config.head_layers))
        self.pool_norm = nn.LayerNorm(d)
        self.delta_head = nn.Linear(d, 6)
        self.confidence_head = nn.Linear(d, 2)
        # Learnable per-group scales, as logs so that they stay positive.
        self.log_scale = nn.Parameter(torch.tensor([math.log(config.translation_scale),
                                                    math.log(config.rotation_scale)]))
        self._init_weights()

    def _init_weights(self) -> None:
        for m in self.modules():
            if isinstance(m, nn.Linear):
                nn.init.xavier_uniform_(m.weight)
                if m.bias is not None:
                    nn.init.zeros_(m.bias)
        nn.init.normal_(self.empty_token, std=0.02)
        nn.init.normal_(self.delta_head.weight, std=self.config.head_init_std)
        nn.init.zeros_(self.delta_head.bias)
        nn.init.zeros_(self.confidence_head.weight)
        nn.init.zeros_(self.confidence_head.bias)  # c = 0.5 at the start

    @property
    def scales(self) -> torch.Tensor:
        """(2,) the current (s_t mm, s_r rad)."""
        return self.log_scale.exp()

    def frame_tokens(self, F_I: torch.Tensor) -> FrameTokens:
        """The part of a step that depends on the frame alone, `F_I (B, D, h, w)`: the position
        encoding and the frame's tokens after the first fuser layer's self-attention. A loop computes
        it once and passes it to every step (`forward(..., frame=...)`), which then gives the same
        update as without it, to the bit."""
        if F_I.ndim != 4 or F_I.shape[1] != self.config.feature_dim:
            raise ValueError(f"F_I must be (B, {self.config.feature_dim}, h, w), got {tuple(F_I.shape)}")
        _, _, h, w = F_I.shape
        pe = sine_position_encoding(h, w, self.config.dim, self.config.pe_max_frequency, F_I.dtype, F_I.device)
        x_I = self.input_proj(F_I.flatten(2).transpose(1, 2)) + pe  # (B, hw, d)
        first_self = self.fuser[0][0]
        return FrameTokens(pe=pe, x_I=first_self(x_I, x_I), shape=tuple(F_I.shape))

    def forward(self, F_I: torch.Tensor, F_d: torch.Tensor, valid: torch.Tensor | None = None,
                frame: FrameTokens | None = None) -> PoseNetOutput:
        """One step's update from aligned feature maps.

        Args:
            F_I: (B, D, h, w) features of the RGB frame.
            F_d: (B, D, h, w) features of the rendered depth, warped into the current view.
            valid: (B, 1, h, w) bool where `F_d` is defined (`WarpResult.valid`); None: everywhere.
            frame: `frame_tokens(F_I)` computed beforehand (a loop's steps share it); None: computed here.
        Returns:
            `PoseNetOutput` with delta (B, 6) `[v, omega]` (mm, rad) and confidence (B, 2).
        """
        if F_I.shape != F_d.shape or F_I.ndim != 4 or F_I.shape[1] != self.config.feature_dim:
            raise ValueError(f"F_I and F_d must both be (B, {self.config.feature_dim}, h, w), got "
                             f"{tuple(F_I.shape)} and {tuple(F_d.shape)}")
        if frame is None:
            frame = self.frame_tokens(F_I)
        elif frame.shape != tuple(F_I.shape):
            raise ValueError(f"frame tokens of a {frame.shape} feature map given with F_I {tuple(F_I.shape)}")
        B, _, h, w = F_I.shape
        pe = frame.pe
        x_d = self.input_proj(F_d.flatten(2).transpose(1, 2))  # (B, hw, d)
        if valid is not None:
            x_d = torch.where(valid.reshape(B, h * w, 1), x_d, self.empty_token.to(x_d.dtype))
        x_d = x_d + pe
        for li, (self_layer, cross_layer) in enumerate(self.fuser):
            # the first layer's self-attention of the frame's tokens is in `frame` (the same each step)
            x_I, x_d = (frame.x_I if li == 0 else self_layer(x_I, x_I)), self_layer(x_d, x_d)
            x_I = cross_layer(x_I, x_d)
            x_d = cross_layer(x_d, x_I)
        desc = self.descriptor(torch.cat([x_I, x_d], dim=-1)) + pe
        for layer in self.head_layers:
            desc = layer(desc, desc)
        g = self.pool_norm(desc.mean(1))
        raw = self.delta_head(g)  # (B, 6)
        conf = torch.sigmoid(self.confidence_head(g))  # (B, 2)
        gain = (self.scales * conf).repeat_interleave(3, dim=-1)  # (B, 6): [t, t, t, r, r, r]
        return PoseNetOutput(delta=gain * raw, confidence=conf)


class StepHead(Protocol):
    """A network that predicts one step's update from aligned feature maps (`PoseNet`, `PoseMLP`):
    `head(F_I, F_d_warped, valid) -> PoseNetOutput`, with `config.steps`, `config.depth_source` and
    `config.warp` for the loop."""

    config: object

    def __call__(self, F_I: torch.Tensor, F_d: torch.Tensor, valid: torch.Tensor | None = None
                 ) -> PoseNetOutput: ...


def iterate(head: StepHead, encoder: BronchoEncoder, rgb: torch.Tensor, T_init: torch.Tensor,
            render_depth_fn: RenderDepthFn, camera: Camera, steps: int | None = None) -> PoseIterations:
    """Refine `T_init` for `steps` steps (default `head.config.steps`); see the module docstring.

    Args:
        head: the step network (`PoseNet` or `PoseMLP`).
        encoder: the Broncho Encoder (its gradients flow if it is in training; freeze it to fine-tune
            the head alone).
        rgb: (B, 3, H, W) frames in [0, 1].
        T_init: (B, 4, 4) `T_world_cam` to start from, mm.
        render_depth_fn: `render(T_world_cam (B, 4, 4), camera) -> depth (B, H, W) mm` or an object with
            `.depth` (e.g. a `DepthRenderer`); called without gradient on detached poses.
        camera: intrinsics of the `H x W` frames.
    Returns:
        `PoseIterations` with every step's pose (N, B, 4, 4).
    """
    if rgb.ndim != 4 or rgb.shape[1] != 3 or rgb.shape[-2:] != (camera.height, camera.width):
        raise ValueError(f"rgb must be (B, 3, {camera.height}, {camera.width}) for the camera, got "
                         f"{tuple(rgb.shape)}")
    if T_init.shape != (rgb.shape[0], 4, 4):
        raise ValueError(f"T_init must be ({rgb.shape[0]}, 4, 4), got {tuple(T_init.shape)}")
    F_I = encoder(rgb_to_input(rgb)).features

    def render_features(T: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        depth = _render(render_depth_fn, T, camera)
        return encoder(depth_to_input(depth)).features, depth

    return _loop(head, F_I, T_init, camera, steps, render_features)


def iterate_features(head: StepHead, F_I: torch.Tensor, F_d: torch.Tensor, depth: torch.Tensor,
                     T_init: torch.Tensor, camera: Camera, steps: int | None = None) -> PoseIterations:
    """`iterate` from encoder features computed beforehand (`depth_source="warp"` only): `F_I`, `F_d`
    (B, D, h, w) of the frame and of `depth` (B, H, W) mm rendered at `T_init` (B, 4, 4). Training
    with a frozen encoder uses it on cached features."""
    if getattr(head.config, "depth_source", "warp") != "warp":
        raise ValueError("iterate_features needs depth_source='warp' (the depth is given once, at T_init)")
    if depth.shape != (T_init.shape[0], camera.height, camera.width):
        raise ValueError(f"depth must be ({T_init.shape[0]}, {camera.height}, {camera.width}), got "
                         f"{tuple(depth.shape)}")
    return _loop(head, F_I, T_init, camera, steps, None, first=(F_d, depth.to(T_init.dtype)))


def _loop(head: StepHead, F_I: torch.Tensor, T_init: torch.Tensor, camera: Camera, steps: int | None,
          render_features, first: tuple[torch.Tensor, torch.Tensor] | None = None) -> PoseIterations:
    """The update loop shared by `iterate` and `iterate_features`."""
    cfg = head.config
    steps = cfg.steps if steps is None else steps
    T = T_init.detach()
    poses, deltas, confs, fractions = [], [], [], []
    T_ref = depth = F_d = None
    eye = torch.eye(4, dtype=T.dtype, device=T.device)
    # a head whose steps share work on the frame alone (`PoseNet.frame_tokens`) does it once
    prepare = getattr(head, "frame_tokens", None)
    shared = {"frame": prepare(F_I)} if prepare is not None and steps > 0 else {}
    for i in range(steps):
        T_cur = T.detach()
        if F_d is None or cfg.depth_source == "render":
            T_ref = T_cur
            F_d, depth = first if (first is not None and i == 0) else render_features(T_ref)
        # Exactly the identity where the depth was just rendered at the current pose.
        T_ref_cur = eye if T_ref is T_cur else relative_pose(T_ref, T_cur)
        warp = warp_features(F_d, depth, T_ref_cur, camera, cfg.warp)
        F_w, valid = warp.features, warp.valid
        out = head(F_I, F_w, valid, **shared)
        T = apply_update(T.detach(), out.delta)
        poses.append(T)
        deltas.append(out.delta)
        confs.append(out.confidence)
        fractions.append(valid.flatten(1).float().mean(1))
    return PoseIterations(poses=torch.stack(poses), deltas=torch.stack(deltas),
                          confidences=torch.stack(confs), valid_fraction=torch.stack(fractions))


def _render(fn: RenderDepthFn, T_world_cam: torch.Tensor, camera: Camera) -> torch.Tensor:
    with torch.no_grad():
        out = fn(T_world_cam, camera)
    depth = getattr(out, "depth", out)
    if not isinstance(depth, torch.Tensor) or depth.shape != (T_world_cam.shape[0], camera.height, camera.width):
        raise ValueError(f"render_depth_fn must return depth ({T_world_cam.shape[0]}, {camera.height}, "
                         f"{camera.width}), got {getattr(depth, 'shape', type(depth).__name__)}")
    return depth.detach().to(T_world_cam.dtype)
