"""Broncho Encoder: shapes, RoPE, gradients, input helpers, and loading DINOv3 checkpoints by name."""

from __future__ import annotations

import math
from pathlib import Path

import pytest
import torch
import torch.nn.functional as F

from bronchopt.config import from_dict
from bronchopt.errors import InputError
from bronchopt.models.dinov3_keys import dinov3_key_map
from bronchopt.models.encoder import (
    ENCODER_PRESETS,
    BronchoEncoder,
    EncoderConfig,
    RopeEmbedding,
    depth_to_input,
    load_dinov3,
    rgb_to_input,
    rope_apply,
)

KEYS_FILE = Path(__file__).with_name("dinov3_vits16_keys.txt")


@pytest.fixture(scope="module")
def vits16() -> BronchoEncoder:
    torch.manual_seed(0)
    return BronchoEncoder(EncoderConfig.preset("vits16")).eval()


@pytest.fixture(scope="module")
def cpu_net() -> BronchoEncoder:
    torch.manual_seed(0)
    return BronchoEncoder(EncoderConfig.preset("cpu")).eval()


def official_reference() -> list[tuple[str, tuple[int, ...]]]:
    rows = []
    for line in KEYS_FILE.read_text().splitlines():
        if line.strip() and not line.startswith("#"):
            name, shape = line.split()
            rows.append((name, tuple(int(s) for s in shape.split("x"))))
    return rows


def bias_mask(dim: int) -> torch.Tensor:
    m = torch.ones(3 * dim)
    m[dim : 2 * dim] = 0.0
    return m


def official_state(fill=None, seed: int = 0) -> dict[str, torch.Tensor]:
    """A state dict with exactly the official ViT-S/16 names and shapes: random values (small weights,
    unit-ish norms and LayerScale so that every block matters), or `fill(i)` for the i-th entry."""
    g = torch.Generator().manual_seed(seed)
    out = {}
    for i, (name, shape) in enumerate(official_reference()):
        if name.endswith("bias_mask"):
            t = bias_mask(shape[0] // 3)
        elif name == "rope_embed.periods":
            t = 100.0 ** (4 * torch.arange(shape[0]) / (4 * shape[0]))
        elif fill is not None:
            t = torch.full(shape, float(fill(i)))
        elif name.endswith(("norm1.weight", "norm2.weight", "norm.weight")):
            t = 1.0 + 0.1 * torch.randn(shape, generator=g)
        elif ".ls" in name:
            t = 0.5 + 0.1 * torch.randn(shape, generator=g)
        else:
            t = 0.05 * torch.randn(shape, generator=g)
        out[name] = t
    return out


def save(state: dict, tmp_path: Path, name: str = "dinov3_vits16_pretrain_lvd1689m-test.pth") -> Path:
    path = tmp_path / name
    torch.save(state, path)
    return path


# ---------------------------------------------------------------- shapes and parameter counts


@pytest.mark.parametrize("preset, size", [("vits16", (224, 224)), ("vits16", (128, 128)), ("vits16", (96, 160)),
                                          ("cpu", (224, 224)), ("cpu", (128, 128)), ("cpu", (96, 160))])
def test_output_shape(preset, size, vits16, cpu_net):
    net = vits16 if preset == "vits16" else cpu_net
    p, d = net.config.patch_size, net.config.dim
    with torch.no_grad():
        out = net(torch.randn(2, 3, *size))
    assert out.features.shape == (2, d, size[0] // p, size[1] // p)
    assert out.cls_token.shape == (2, d)
    assert torch.isfinite(out.features).all()


def test_presets_and_parameter_counts(vits16, cpu_net):
    assert ENCODER_PRESETS["vits16"].patch_size == 16 and vits16.config.n_registers == 4
    assert (cpu_net.config.patch_size, cpu_net.config.dim, cpu_net.config.depth, cpu_net.config.heads) == (8, 192, 4, 3)
    # DINOv3 ViT-S/16 has 21,601,152 parameters; we drop its mask_token (384), used only in pretraining.
    assert sum(p.numel() for p in vits16.parameters()) == 21_601_152 - 384
    assert sum(p.numel() for p in cpu_net.parameters()) == 1_819_392


def test_bad_inputs_are_errors(cpu_net):
    with pytest.raises(ValueError, match="multiple of the patch size"):
        cpu_net(torch.randn(1, 3, 60, 64))
    with pytest.raises(ValueError, match=r"\(B, 3, H, W\)"):
        cpu_net(torch.randn(1, 1, 64, 64))
    with pytest.raises(ValueError, match="multiple of 4"):
        EncoderConfig(dim=200, heads=4)  # head width 50
    with pytest.raises(InputError, match="unknown encoder preset"):
        EncoderConfig.preset("vitb16")
    with pytest.raises(ValueError, match="unknown EncoderConfig key"):
        from_dict(EncoderConfig, {"dim": 192, "width": 3})


# ---------------------------------------------------------------- RoPE


def test_rope_periods_and_coordinates():
    rope = RopeEmbedding(head_dim=64, base=100.0)
    assert torch.allclose(rope.periods, 100.0 ** (torch.arange(16) / 16.0))
    c = rope.coords(2, 4).reshape(2, 4, 2)
    assert torch.allclose(c[:, 0, 0], torch.tensor([-0.5, 0.5]))  # y = 2 (r + 1/2) / h - 1
    assert torch.allclose(c[0, :, 1], torch.tensor([-0.75, -0.25, 0.25, 0.75]))


def test_rope_logits_depend_only_on_relative_position():
    h, w, d = 5, 7, 64
    sin, cos = RopeEmbedding(d)(h, w)
    g = torch.Generator().manual_seed(1)
    q, k = torch.randn(d, generator=g), torch.randn(d, generator=g)
    # The same query and key vector at every patch: any variation of the logits is positional.
    logits = (rope_apply(q.expand(h * w, d), sin, cos) @ rope_apply(k.expand(h * w, d), sin, cos).T).reshape(h, w, h, w)
    assert torch.allclose(logits[1:, :, 1:, :], logits[:-1, :, :-1, :], atol=1e-4)  # shift both by one row
    assert torch.allclose(logits[:, 1:, :, 1:], logits[:, :-1, :, :-1], atol=1e-4)  # ... by one column
    assert (logits[2, 3, 2, 3] - logits[2, 3, 3, 3]).abs() > 1e-3  # but they do depend on the offset
    assert (logits[2, 3, 2, 3] - logits[2, 3, 2, 4]).abs() > 1e-3
    assert torch.allclose(logits[2, 3, 2, 3], q @ k, atol=1e-4)  # zero offset: a pure rotation cancels


def test_rope_rescale_only_in_training():
    rope = RopeEmbedding(64, rescale=2.0)
    rope.eval()
    assert torch.equal(rope(3, 3)[0], rope(3, 3)[0])
    rope.train()
    torch.manual_seed(0)
    assert not torch.allclose(rope(3, 3)[0], rope(3, 3)[0])


# ---------------------------------------------------------------- gradients and input helpers


def test_gradients_flow_to_every_parameter_and_the_input():
    torch.manual_seed(0)
    net = BronchoEncoder(EncoderConfig.preset("cpu", depth=2)).train()
    x = torch.randn(2, 3, 32, 48, requires_grad=True)
    out = net(x)
    (out.features.square().mean() + out.cls_token.square().mean()).backward()
    for name, p in net.named_parameters():
        assert p.grad is not None and torch.isfinite(p.grad).all(), name
        if name.endswith("qkv.bias"):
            d = net.config.dim
            assert p.grad[d : 2 * d].abs().max() == 0  # the key bias is masked, as in DINOv3
            assert p.grad[:d].abs().max() > 0
        else:
            assert p.grad.abs().max() > 0, name
    assert x.grad.abs().max() > 0


def test_depth_to_input_is_scale_invariant():
    g = torch.Generator().manual_seed(2)
    depth = 5.0 + 40.0 * torch.rand(2, 32, 40, generator=g)
    depth[:, :4, :6] = 0.0  # no surface
    x = depth_to_input(depth)
    assert x.shape == (2, 3, 32, 40)
    assert torch.allclose(depth_to_input(depth * 17.3), x, atol=1e-5)
    assert torch.allclose(depth_to_input(depth[:, None] * 0.01), x, atol=1e-5)
    assert torch.isfinite(x).all()
    black = rgb_to_input(torch.zeros(1, 3, 1, 1))[0, :, 0, 0]
    assert torch.allclose(x[:, :, 0, 0], black.expand(2, 3))  # no surface = far = black
    near = depth[0] == depth[0][depth[0] > 0].min()
    white = rgb_to_input(torch.ones(1, 3, 1, 1))[0, :, 0, 0]
    assert torch.allclose(x[0][:, near].T, white.expand(int(near.sum()), 3))  # nearest wall = white
    assert torch.isfinite(depth_to_input(torch.zeros(1, 8, 8))).all()


def test_rgb_to_input_is_imagenet_normalisation():
    rgb = torch.rand(1, 3, 4, 4)
    before = rgb.clone()
    x = rgb_to_input(rgb)
    assert torch.allclose(x[0, 1], (rgb[0, 1] - 0.456) / 0.224)
    assert torch.equal(rgb, before)  # not edited


# ---------------------------------------------------------------- DINOv3 checkpoint loading


def test_reference_keys_are_the_official_vits16_layout():
    rows = official_reference()
    assert len(rows) == 6 + 15 * 12 + 2
    n_params = sum(math.prod(s) for n, s in rows if not n.endswith(("periods", "bias_mask")))
    assert n_params == 21_601_152
    assert set(dinov3_key_map(12)) == {n for n, _ in rows}


def test_official_state_dict_loads(tmp_path):
    net = BronchoEncoder(EncoderConfig.preset("vits16"))
    assert load_dinov3(net, save(official_state(), tmp_path)) is net


def test_each_official_tensor_lands_in_its_parameter(tmp_path):
    net = BronchoEncoder(EncoderConfig.preset("vits16"))
    state = official_state(fill=lambda i: i + 1.0)
    load_dinov3(net, save(state, tmp_path))
    ours = net.state_dict()
    mapped = {k: v for k, v in dinov3_key_map(12).items() if v is not None}
    assert set(mapped.values()) == set(ours)  # every entry of ours is loaded from exactly one official one
    for official, name in mapped.items():
        assert torch.equal(ours[name], state[official]), (official, name)


def test_forward_matches_the_dinov3_formulas(tmp_path):
    """Our forward on a loaded checkpoint equals DINOv3's computation written out from the official names
    (rotary embedding in the complex form: feature j + i * feature j + d/2 times exp(i theta_j))."""
    state = official_state(seed=3)
    net = load_dinov3(BronchoEncoder(EncoderConfig.preset("vits16")), save(state, tmp_path)).eval()
    x = torch.randn(1, 3, 48, 80)
    with torch.no_grad():
        out = net(x)
        ref_features, ref_cls = dinov3_reference_forward(state, x)
    assert torch.allclose(out.features, ref_features, atol=2e-4, rtol=1e-4)
    assert torch.allclose(out.cls_token, ref_cls, atol=2e-4, rtol=1e-4)


def dinov3_reference_forward(s: dict[str, torch.Tensor], x: torch.Tensor, heads: int = 6, eps: float = 1e-5):
    B, _, H, W = x.shape
    h, w = H // 16, W // 16
    t = F.conv2d(x, s["patch_embed.proj.weight"], s["patch_embed.proj.bias"], stride=16).flatten(2).transpose(1, 2)
    t = torch.cat([s["cls_token"].expand(B, -1, -1), s["storage_tokens"].expand(B, -1, -1), t], dim=1)
    D = t.shape[-1]
    hd, n_pre = D // heads, 5
    ys = torch.tensor([2 * (r + 0.5) / h - 1 for r in range(h) for c in range(w)])
    xs = torch.tensor([2 * (c + 0.5) / w - 1 for r in range(h) for c in range(w)])
    periods = s["rope_embed.periods"]
    theta = torch.cat([2 * math.pi * ys[:, None] / periods, 2 * math.pi * xs[:, None] / periods], dim=1)
    rot = torch.polar(torch.ones_like(theta), theta)  # (hw, hd/2)

    def rotary(z):  # (B, heads, hw, hd)
        zc = torch.complex(z[..., : hd // 2], z[..., hd // 2 :]) * rot
        return torch.cat([zc.real, zc.imag], dim=-1)

    for i in range(12):
        b = f"blocks.{i}."
        y = F.layer_norm(t, (D,), s[b + "norm1.weight"], s[b + "norm1.bias"], eps)
        qkv = y @ s[b + "attn.qkv.weight"].T + s[b + "attn.qkv.bias"] * s[b + "attn.qkv.bias_mask"]
        q, k, v = (qkv[..., j * D : (j + 1) * D].reshape(B, -1, heads, hd).transpose(1, 2) for j in range(3))
        q = torch.cat([q[:, :, :n_pre], rotary(q[:, :, n_pre:])], dim=2)
        k = torch.cat([k[:, :, :n_pre], rotary(k[:, :, n_pre:])], dim=2)
        a = torch.softmax(q @ k.transpose(-1, -2) / math.sqrt(hd), dim=-1) @ v
        a = a.transpose(1, 2).reshape(B, -1, D) @ s[b + "attn.proj.weight"].T + s[b + "attn.proj.bias"]
        t = t + s[b + "ls1.gamma"] * a
        y = F.layer_norm(t, (D,), s[b + "norm2.weight"], s[b + "norm2.bias"], eps)
        y = F.gelu(y @ s[b + "mlp.fc1.weight"].T + s[b + "mlp.fc1.bias"]) @ s[b + "mlp.fc2.weight"].T + s[b + "mlp.fc2.bias"]
        t = t + s[b + "ls2.gamma"] * y
    t = F.layer_norm(t, (D,), s["norm.weight"], s["norm.bias"], eps)
    return t[:, n_pre:].transpose(1, 2).reshape(B, D, h, w), t[:, 0]


def test_missing_key_is_an_error(tmp_path):
    state = official_state()
    del state["blocks.3.ls1.gamma"]
    with pytest.raises(InputError, match=r"lacks 1 entries.*blocks\.3\.ls1\.gamma"):
        load_dinov3(BronchoEncoder(EncoderConfig.preset("vits16")), save(state, tmp_path))


def test_unexpected_key_is_an_error(tmp_path):
    state = official_state()
    state["head.weight"] = torch.zeros(1000, 384)
    with pytest.raises(InputError, match=r"1 entries this encoder does not map.*head\.weight"):
        load_dinov3(BronchoEncoder(EncoderConfig.preset("vits16")), save(state, tmp_path))


def test_wrong_shape_is_an_error(tmp_path):
    state = official_state()
    state["blocks.0.mlp.fc1.weight"] = torch.zeros(1152, 384)
    with pytest.raises(InputError, match=r"blocks\.0\.mlp\.fc1\.weight has shape \(1152, 384\)"):
        load_dinov3(BronchoEncoder(EncoderConfig.preset("vits16")), save(state, tmp_path))


def test_other_architectures_and_bad_files_are_errors(tmp_path):
    path = save(official_state(), tmp_path)
    with pytest.raises(InputError, match="lacks|does not map"):  # a depth-4 encoder sees blocks.4-11 as extra
        load_dinov3(BronchoEncoder(EncoderConfig.preset("vits16", depth=4)), path)
    with pytest.raises(InputError, match="shape"):
        load_dinov3(BronchoEncoder(EncoderConfig.preset("cpu", depth=12)), path)
    state = official_state()
    state["blocks.5.attn.qkv.bias_mask"] = torch.ones(1152)
    with pytest.raises(InputError, match="key-bias mask"):
        load_dinov3(BronchoEncoder(EncoderConfig.preset("vits16")), save(state, tmp_path, "mask.pth"))
    with pytest.raises(InputError, match="no such"):
        load_dinov3(BronchoEncoder(EncoderConfig.preset("cpu")), tmp_path / "absent.pth")
    (tmp_path / "junk.pth").write_bytes(b"not a checkpoint")
    with pytest.raises(InputError, match="cannot read"):
        load_dinov3(BronchoEncoder(EncoderConfig.preset("cpu")), tmp_path / "junk.pth")
    torch.save({"model": official_state()}, tmp_path / "nested.pth")
    with pytest.raises(InputError, match="flat mapping"):
        load_dinov3(BronchoEncoder(EncoderConfig.preset("cpu")), tmp_path / "nested.pth")
