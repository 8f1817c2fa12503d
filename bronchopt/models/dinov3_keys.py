"""Where each entry of an official DINOv3 ViT checkpoint lands in `BronchoEncoder`.

The official state dict (`dinov3_vits16_pretrain_lvd1689m-*.pth`, a flat `{name: tensor}` file) uses the
module names of facebookresearch/dinov3 (`dinov3/models/vision_transformer.py`, `dinov3/layers/`). The
encoder keeps most of them; the differences are spelled out here so that a change on either side shows
up as a loading error rather than as silently misplaced weights:

    official                         ours                        note
    cls_token          (1, 1, D)     cls_token
    storage_tokens     (1, R, D)     register_tokens             DINOv3 calls the registers "storage"
    mask_token         (1, D)        -                           masked-image pretraining only; dropped
    patch_embed.proj.{weight,bias}   patch_embed.{weight,bias}   the Conv2d itself (its norm is Identity)
    rope_embed.periods (D_head/4,)   rope.periods                buffer, loaded so the periods match
    blocks.N.norm1 / norm2           blocks.N.norm1 / norm2
    blocks.N.attn.qkv.{weight,bias}  blocks.N.attn.qkv.{weight,bias}
    blocks.N.attn.qkv.bias_mask      -                           must be 1 (q), 0 (k), 1 (v); the encoder
                                                                 applies this mask itself
    blocks.N.attn.proj               blocks.N.attn.proj
    blocks.N.ls1.gamma / ls2.gamma   blocks.N.ls1.gamma / ls2.gamma
    blocks.N.mlp.fc1 / fc2           blocks.N.mlp.fc1 / fc2
    norm.{weight,bias}               norm.{weight,bias}

The reference list of the ViT-S/16 names and shapes is `tests/models/dinov3_vits16_keys.txt`.
"""

from __future__ import annotations

__all__ = ["dinov3_key_map", "DROPPED_KEYS", "BIAS_MASK_SUFFIX"]

# Official entries that are required and shape-checked but not stored in the encoder.
DROPPED_KEYS = ("mask_token",)
BIAS_MASK_SUFFIX = ".attn.qkv.bias_mask"

_TOP = {
    "cls_token": "cls_token",
    "storage_tokens": "register_tokens",
    "patch_embed.proj.weight": "patch_embed.weight",
    "patch_embed.proj.bias": "patch_embed.bias",
    "rope_embed.periods": "rope.periods",
    "norm.weight": "norm.weight",
    "norm.bias": "norm.bias",
}

# Per block, official suffix -> our suffix; None = checked and consumed, not stored.
_BLOCK = {
    "norm1.weight": "norm1.weight",
    "norm1.bias": "norm1.bias",
    "attn.qkv.weight": "attn.qkv.weight",
    "attn.qkv.bias": "attn.qkv.bias",
    "attn.qkv.bias_mask": None,
    "attn.proj.weight": "attn.proj.weight",
    "attn.proj.bias": "attn.proj.bias",
    "ls1.gamma": "ls1.gamma",
    "norm2.weight": "norm2.weight",
    "norm2.bias": "norm2.bias",
    "mlp.fc1.weight": "mlp.fc1.weight",
    "mlp.fc1.bias": "mlp.fc1.bias",
    "mlp.fc2.weight": "mlp.fc2.weight",
    "mlp.fc2.bias": "mlp.fc2.bias",
    "ls2.gamma": "ls2.gamma",
}


def dinov3_key_map(depth: int) -> dict[str, str | None]:
    """Official DINOv3 state-dict name -> `BronchoEncoder` state-dict name, for a `depth`-block ViT.

    A value of None marks an entry the file must contain but the encoder does not store
    (`mask_token`, `blocks.N.attn.qkv.bias_mask`). Every persistent entry of the encoder's state dict
    is the image of exactly one official name.
    """
    out: dict[str, str | None] = dict(_TOP)
    out.update({k: None for k in DROPPED_KEYS})
    for i in range(depth):
        out.update({f"blocks.{i}.{k}": (None if v is None else f"blocks.{i}.{v}") for k, v in _BLOCK.items()})
    return out
