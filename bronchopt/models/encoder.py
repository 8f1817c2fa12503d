"""Broncho Encoder: a plain-torch ViT with the DINOv3 ViT-S/16 layout (DESIGN §5, paper Sec. 2.2).

One network embeds both modalities — bronchoscope RGB frames and depth maps rendered from the CT — into
a shared patch-feature map, so that the pose network can compare `F_I` and `F_d` directly:

    encoder = BronchoEncoder(EncoderConfig.preset("cpu"))
    F_I = encoder(rgb_to_input(rgb)).features          # rgb (B, 3, H, W) in [0, 1] -> (B, D, H/p, W/p)
    F_d = encoder(depth_to_input(depth)).features      # depth (B, H, W) mm        -> (B, D, H/p, W/p)

Architecture (what DINOv3's `DinoVisionTransformer` is for ViT-S/16, `dinov3/hub/backbones.py`):
- patch embedding: a `p x p` convolution with stride `p`;
- one CLS token and `n_registers` register tokens (DINOv3's "storage tokens", 4) before the patch tokens,
  no learned absolute position embedding;
- 2-D axial rotary position embedding (RoPE) on the patch tokens' queries and keys, every block; the
  CLS and register tokens are not rotated;
- pre-norm blocks `x + ls1 * attn(norm1(x))`, `x + ls2 * mlp(norm2(x))`: LayerNorm (eps 1e-5), multi-head
  attention with a qkv bias whose key third is held at zero (DINOv3's `mask_k_bias`), LayerScale,
  GELU MLP with hidden width `mlp_ratio * dim`;
- a final LayerNorm over all tokens.

RoPE as DINOv3 does it (`dinov3/layers/rope_position_encoding.py`, default `normalize_coords="separate"`):
patch `(r, c)` of an `h x w` grid has coordinates `y = 2 (r + ½)/h − 1`, `x = 2 (c + ½)/w − 1`, each axis
normalised on its own to [−1, 1], so any grid size works and positions are relative to the image extent.
Each head of width `d` has `d/4` periods `period_k = base^(4k/d)` (`base` 100) and `d/2` angles
`θ = [2π y / period_k for k] ++ [2π x / period_k for k]`; feature `j < d/2` is rotated together with
feature `j + d/2` by `θ_j` ("rotate half"): `x' = x cos θ + rotate_half(x) sin θ`, with
`rotate_half([a, b]) = [−b, a]`. The logit `q_i · k_j` then depends on the positions only through
`pos_i − pos_j`. DINOv3 pretraining also rescaled the coordinates at random (ViT-S/16: by a log-uniform
factor in [1/2, 2] per forward); `rope_rescale` enables that in training mode and is off by default.

Official DINOv3 ViT-S/16 weights load from a local file with `load_dinov3` (nothing is ever downloaded);
the name mapping is in `dinov3_keys.py`.
"""

from __future__ import annotations

import copy
import math
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import torch
import torch.nn.functional as F
from torch import nn

from bronchopt.config import from_dict
from bronchopt.errors import InputError
# The input convention lives in `images`; importable from here too (code written before issue 13 does).
from bronchopt.images import depth_to_input, rgb_to_input  # noqa: F401
from bronchopt.models.checkpoint import WEIGHTS_DIR, build_from_checkpoint, read_torch_file, save_checkpoint
from bronchopt.models.dinov3_keys import BIAS_MASK_SUFFIX, dinov3_key_map

__all__ = [
    "EncoderConfig",
    "ENCODER_PRESETS",
    "EncoderOutput",
    "BronchoEncoder",
    "RopeEmbedding",
    "rope_apply",
    "load_dinov3",
    "save_encoder",
    "load_encoder",
]


@dataclass(frozen=True)
class EncoderConfig:
    """Architecture of `BronchoEncoder`. The defaults are DINOv3 ViT-S/16 (preset "vits16").

    Attributes:
        patch_size: side of a patch in pixels; the feature map is `(H / patch_size, W / patch_size)`.
        dim: token width D (the feature channels).
        depth: number of transformer blocks.
        heads: attention heads; `dim / heads` must be a multiple of 4 (two axes x sin/cos pairs).
        mlp_ratio: MLP hidden width as a multiple of `dim`.
        n_registers: register ("storage") tokens beside the CLS token.
        rope_base: RoPE period base; the periods of a head of width d are `base^(4k/d)`, k < d/4.
        rope_rescale: if set (> 1), in training mode the RoPE coordinates are multiplied by a factor drawn
            log-uniformly from [1/rope_rescale, rope_rescale] once per forward (DINOv3 pretraining: 2).
        layerscale_init: initial LayerScale value (DINOv3: 1e-5; CaiT uses 0.1 for shallow networks).
        norm_eps: LayerNorm epsilon (DINOv3 ViT-S/16: 1e-5).
    """

    patch_size: int = 16
    dim: int = 384
    depth: int = 12
    heads: int = 6
    mlp_ratio: float = 4.0
    n_registers: int = 4
    rope_base: float = 100.0
    rope_rescale: float | None = None
    layerscale_init: float = 1e-5
    norm_eps: float = 1e-5

    def __post_init__(self) -> None:
        if min(self.patch_size, self.dim, self.depth, self.heads) < 1 or self.n_registers < 0:
            raise ValueError("EncoderConfig needs positive patch_size, dim, depth, heads and n_registers >= 0")
        if self.dim % self.heads or (self.dim // self.heads) % 4:
            raise ValueError(f"dim / heads must be a whole multiple of 4 for 2-D RoPE, got {self.dim} / {self.heads}")
        if self.mlp_ratio <= 0 or self.rope_base <= 0 or self.layerscale_init <= 0 or self.norm_eps <= 0:
            raise ValueError("mlp_ratio, rope_base, layerscale_init and norm_eps must be positive")
        if self.rope_rescale is not None and self.rope_rescale <= 1:
            raise ValueError(f"rope_rescale must be > 1 or None, got {self.rope_rescale}")

    @property
    def head_dim(self) -> int:
        return self.dim // self.heads

    @classmethod
    def preset(cls, name: str, **overrides) -> "EncoderConfig":
        """A named preset (`ENCODER_PRESETS`), with fields optionally overridden."""
        if name not in ENCODER_PRESETS:
            raise InputError(f"unknown encoder preset {name!r}; choose one of {', '.join(ENCODER_PRESETS)}.")
        return replace(ENCODER_PRESETS[name], **overrides)



ENCODER_PRESETS: dict[str, EncoderConfig] = {
    # DINOv3 ViT-S/16: 21.6 M parameters; loads `dinov3_vits16_pretrain_lvd1689m-*.pth`.
    "vits16": EncoderConfig(),
    # CPU training: a 1/8 feature map from 4 blocks of width 192 (1.8 M parameters).
    "cpu": EncoderConfig(patch_size=8, dim=192, depth=4, heads=3, layerscale_init=0.1),
}


@dataclass(frozen=True)
class EncoderOutput:
    """Result of `BronchoEncoder.forward`.

    Attributes:
        features: (B, D, H/p, W/p) normalised patch tokens as a feature map (CLS and registers dropped).
        cls_token: (B, D) normalised CLS token, a global descriptor of the view.
    """

    features: torch.Tensor
    cls_token: torch.Tensor


def rope_rotate_half(x: torch.Tensor) -> torch.Tensor:
    """[a, b] -> [−b, a] over the last dimension (halves a, b)."""
    a, b = x.chunk(2, dim=-1)
    return torch.cat([-b, a], dim=-1)


def rope_apply(x: torch.Tensor, sin: torch.Tensor, cos: torch.Tensor) -> torch.Tensor:
    """Rotate features pairwise (j, j + d/2) by the angles whose sin/cos are given.

    x: (..., N, d); sin, cos: (N, d) with columns j and j + d/2 equal -> (..., N, d), in float32 or wider.
    """
    return x * cos + rope_rotate_half(x) * sin


class RopeEmbedding(nn.Module):
    """sin/cos tables of DINOv3's axial 2-D RoPE for an `h x w` patch grid (no learned weights).

    The periods are a persistent buffer, as in DINOv3, so that a checkpoint's periods are the ones used.
    """

    def __init__(self, head_dim: int, base: float = 100.0, rescale: float | None = None) -> None:
        super().__init__()
        self.rescale = rescale
        k = torch.arange(head_dim // 4, dtype=torch.float32)
        self.register_buffer("periods", base ** (4.0 * k / head_dim), persistent=True)

    def coords(self, h: int, w: int) -> torch.Tensor:
        """(h*w, 2) patch-centre coordinates (y, x), each axis normalised to [−1, 1], row-major."""
        dev = self.periods.device
        y = (torch.arange(h, device=dev, dtype=torch.float32) + 0.5) * (2.0 / h) - 1.0
        x = (torch.arange(w, device=dev, dtype=torch.float32) + 0.5) * (2.0 / w) - 1.0
        return torch.stack(torch.meshgrid(y, x, indexing="ij"), dim=-1).reshape(h * w, 2)

    def forward(self, h: int, w: int) -> tuple[torch.Tensor, torch.Tensor]:
        """-> (sin, cos), each (h*w, head_dim) float32."""
        c = self.coords(h, w)
        if self.training and self.rescale is not None:
            log_s = math.log(self.rescale)
            c = c * torch.empty((), device=c.device).uniform_(-log_s, log_s).exp()
        angles = 2.0 * math.pi * c[:, :, None] / self.periods.float()[None, None, :]  # (hw, 2, d/4)
        angles = angles.reshape(h * w, -1)  # (hw, d/2): the y angles, then the x angles
        angles = torch.cat([angles, angles], dim=-1)
        return torch.sin(angles), torch.cos(angles)


class Attention(nn.Module):
    """Multi-head self-attention with RoPE on the last `sin.shape[0]` tokens (the patches)."""

    def __init__(self, dim: int, heads: int) -> None:
        super().__init__()
        self.heads = heads
        self.qkv = nn.Linear(dim, 3 * dim)
        self.proj = nn.Linear(dim, dim)
        # DINOv3 ViT-S/16 multiplies the key third of the qkv bias by zero (mask_k_bias); doing the same
        # keeps an official checkpoint's keys, and hence its attention, unchanged.
        mask = torch.ones(3 * dim)
        mask[dim : 2 * dim] = 0.0
        self.register_buffer("qkv_bias_mask", mask, persistent=False)

    def forward(self, x: torch.Tensor, sin: torch.Tensor, cos: torch.Tensor) -> torch.Tensor:
        """x: (B, N, C), the last M = sin.shape[0] tokens being patches; sin, cos: (M, C/heads) -> (B, N, C)."""
        B, N, C = x.shape
        bias = self.qkv.bias * self.qkv_bias_mask.to(self.qkv.bias.dtype)
        qkv = F.linear(x, self.qkv.weight, bias).reshape(B, N, 3, self.heads, C // self.heads)
        q, k, v = qkv.permute(2, 0, 3, 1, 4)  # each (B, heads, N, C/heads)
        prefix = N - sin.shape[0]
        q = torch.cat([q[..., :prefix, :], rope_apply(q[..., prefix:, :], sin, cos).to(q.dtype)], dim=-2)
        k = torch.cat([k[..., :prefix, :], rope_apply(k[..., prefix:, :], sin, cos).to(k.dtype)], dim=-2)
        out = F.scaled_dot_product_attention(q, k, v)  # softmax(q k^T / sqrt(C/heads)) v
        return self.proj(out.transpose(1, 2).reshape(B, N, C))


class LayerScale(nn.Module):
    """Per-channel residual-branch scale `gamma`."""

    def __init__(self, dim: int, init: float) -> None:
        super().__init__()
        self.gamma = nn.Parameter(torch.full((dim,), float(init)))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x * self.gamma


class Mlp(nn.Module):
    def __init__(self, dim: int, hidden: int) -> None:
        super().__init__()
        self.fc1 = nn.Linear(dim, hidden)
        self.fc2 = nn.Linear(hidden, dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.fc2(F.gelu(self.fc1(x)))


class Block(nn.Module):
    """Pre-norm transformer block with LayerScale on both residual branches."""

    def __init__(self, config: EncoderConfig) -> None:
        super().__init__()
        d = config.dim
        self.norm1 = nn.LayerNorm(d, eps=config.norm_eps)
        self.attn = Attention(d, config.heads)
        self.ls1 = LayerScale(d, config.layerscale_init)
        self.norm2 = nn.LayerNorm(d, eps=config.norm_eps)
        self.mlp = Mlp(d, int(d * config.mlp_ratio))
        self.ls2 = LayerScale(d, config.layerscale_init)

    def forward(self, x: torch.Tensor, sin: torch.Tensor, cos: torch.Tensor) -> torch.Tensor:
        x = x + self.ls1(self.attn(self.norm1(x), sin, cos))
        return x + self.ls2(self.mlp(self.norm2(x)))


class BronchoEncoder(nn.Module):
    """ViT with the DINOv3 layout, from a normalised 3-channel input to a patch-feature map.

    Inputs come from `rgb_to_input` (RGB frames) or `depth_to_input` (depth maps); both modalities share
    all weights (the paper's Siamese encoder).
    """

    def __init__(self, config: EncoderConfig = EncoderConfig()) -> None:
        super().__init__()
        self.config = config
        d, p = config.dim, config.patch_size
        self.patch_embed = nn.Conv2d(3, d, kernel_size=p, stride=p)
        self.cls_token = nn.Parameter(torch.zeros(1, 1, d))
        self.register_tokens = nn.Parameter(torch.zeros(1, config.n_registers, d))
        self.rope = RopeEmbedding(config.head_dim, config.rope_base, config.rope_rescale)
        self.blocks = nn.ModuleList(Block(config) for _ in range(config.depth))
        self.norm = nn.LayerNorm(d, eps=config.norm_eps)
        self._init_weights()

    def _init_weights(self) -> None:
        # DINOv3's from-scratch initialisation: truncated normal (std 0.02) linears with zero bias, tokens
        # N(0, 0.02); the patch convolution keeps torch's default, which equals DINOv3's U(±1/sqrt(fan_in)).
        nn.init.normal_(self.cls_token, std=0.02)
        nn.init.normal_(self.register_tokens, std=0.02)
        for m in self.blocks.modules():
            if isinstance(m, nn.Linear):
                nn.init.trunc_normal_(m.weight, std=0.02)
                nn.init.zeros_(m.bias)

    def forward(self, x: torch.Tensor) -> EncoderOutput:
        """x: (B, 3, H, W) normalised input, H and W multiples of `patch_size` -> `EncoderOutput`
        with features (B, D, H/p, W/p) and cls_token (B, D)."""
        p = self.config.patch_size
        if x.ndim != 4 or x.shape[1] != 3:
            raise ValueError(f"encoder input must be (B, 3, H, W), got shape {tuple(x.shape)}")
        if x.shape[-2] % p or x.shape[-1] % p or x.shape[-2] < p or x.shape[-1] < p:
            raise ValueError(f"encoder input size {tuple(x.shape[-2:])} must be a positive multiple of the patch size {p}")
        B = x.shape[0]
        patches = self.patch_embed(x)  # (B, D, h, w)
        h, w = patches.shape[-2:]
        tokens = torch.cat([self.cls_token.expand(B, -1, -1), self.register_tokens.expand(B, -1, -1),
                            patches.flatten(2).transpose(1, 2)], dim=1)  # (B, 1 + R + h*w, D)
        sin, cos = self.rope(h, w)
        for block in self.blocks:
            tokens = block(tokens, sin, cos)
        tokens = self.norm(tokens)
        prefix = 1 + self.config.n_registers
        features = tokens[:, prefix:].transpose(1, 2).reshape(B, -1, h, w)
        return EncoderOutput(features=features, cls_token=tokens[:, 0])


def load_dinov3(encoder: BronchoEncoder, path: str | Path) -> BronchoEncoder:
    """Load an official DINOv3 ViT checkpoint (e.g. `dinov3_vits16_pretrain_lvd1689m-08c60483.pth`)
    from a local file into `encoder`, in place; returns the encoder. Nothing is downloaded.

    Every entry is mapped by name (`dinov3_keys.dinov3_key_map`) and shape-checked; the encoder must
    have the checkpoint's architecture (preset "vits16" for ViT-S/16). `mask_token` is checked and
    dropped; each `qkv.bias_mask` must be the DINOv3 pattern (1 for q, 0 for k, 1 for v), which the
    encoder applies itself.

    Raises:
        InputError: the file is missing or unreadable, is not a flat state dict, lacks an expected
            entry, has an unexpected entry, an entry of the wrong shape, or an unexpected bias mask.
    """
    path = Path(path)
    state = read_torch_file(path, "DINOv3 checkpoint file")
    if not isinstance(state, dict) or not all(isinstance(k, str) and torch.is_tensor(v) for k, v in state.items()):
        raise InputError(f"{path}: not a DINOv3 backbone state dict (expected a flat mapping of names to tensors).")

    key_map = dinov3_key_map(encoder.config.depth)
    ours = encoder.state_dict()
    missing = [k for k in key_map if k not in state]
    if missing:
        raise InputError(f"{path}: the checkpoint lacks {len(missing)} entries the encoder needs "
                         f"({_first(missing)}); is it a DINOv3 ViT with depth {encoder.config.depth}?")
    unexpected = [k for k in state if k not in key_map]
    if unexpected:
        raise InputError(f"{path}: the checkpoint has {len(unexpected)} entries this encoder does not map "
                         f"({_first(unexpected)}); is it a DINOv3 ViT with depth {encoder.config.depth}?")

    d = encoder.config.dim
    expected_mask = torch.ones(3 * d)
    expected_mask[d : 2 * d] = 0.0
    loaded: dict[str, torch.Tensor] = {}
    for official, name in key_map.items():
        t = state[official]
        if name is not None:
            want = tuple(ours[name].shape)
        elif official.endswith(BIAS_MASK_SUFFIX):
            want = (3 * d,)
        else:
            want = (1, d)
        if tuple(t.shape) != want:
            raise InputError(f"{path}: entry {official} has shape {tuple(t.shape)} but the encoder needs {want}; "
                             "build the encoder with the checkpoint's architecture (preset 'vits16' for ViT-S/16).")
        if official.endswith(BIAS_MASK_SUFFIX) and not torch.equal(t.float(), expected_mask):
            raise InputError(f"{path}: entry {official} is not DINOv3's key-bias mask (1 for q, 0 for k, 1 for v).")
        if name is not None:
            loaded[name] = t
    encoder.load_state_dict(loaded, strict=True)
    return encoder


def _first(names: list[str], n: int = 4) -> str:
    return ", ".join(names[:n]) + (", ..." if len(names) > n else "")


ENCODER_CHECKPOINT_FORMAT = "bronchopt-encoder/1"
SHIPPED_ENCODER = WEIGHTS_DIR / "encoder.pt"


def save_encoder(encoder: BronchoEncoder, path: str | Path, meta: dict | None = None) -> None:
    """Write an inference checkpoint (`models/checkpoint.py`, format "bronchopt-encoder/1"): the
    architecture, the weights in float16, `meta`. The RoPE periods stay float32, since they are
    fixed numbers rather than learned weights and float16 would shift them by up to 5e-4."""
    export = copy.deepcopy(encoder).cpu().half()
    export.rope.periods = encoder.rope.periods.detach().float().cpu()
    save_checkpoint(export, path, ENCODER_CHECKPOINT_FORMAT, asdict(encoder.config), meta, half=False)


def load_encoder(path: str | Path | None = None) -> BronchoEncoder:
    """Load a `BronchoEncoder` written by `save_encoder` (CPU, float32, eval mode).

    Args:
        path: e.g. `RUN_DIR/encoder.pt` of `bronchopt train encoder`; None = the shipped
            `bronchopt/weights/encoder.pt`.
    Raises:
        InputError: the file is missing, unreadable, not an encoder checkpoint, or its weights do not
            fit its architecture.
    """
    if path is None:
        if not SHIPPED_ENCODER.is_file():
            raise InputError(f"{SHIPPED_ENCODER}: no encoder is shipped yet; train one with `bronchopt train "
                             f"encoder` and pass its encoder.pt.")
        path = SHIPPED_ENCODER
    encoder, _ = build_from_checkpoint(path, ENCODER_CHECKPOINT_FORMAT, "encoder", "bronchopt train encoder",
                                       lambda c: BronchoEncoder(from_dict(EncoderConfig, c)))
    return encoder
